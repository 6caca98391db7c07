# The LiftOccluded protocol, the NeRF variant of vi-learn-22: the same preset as in grid
# cpu-occluded, imagining with a NeRF trained on mixed LiftOccluded data (make cpu-occluded).
name: cpu-occluded-nerf
presets: [liftoccluded-vi-learn-22-cpu]
overrides: [synthesis.name=nerf, synthesis.checkpoint=runs/nerf-liftoccluded/nerf.pt]
