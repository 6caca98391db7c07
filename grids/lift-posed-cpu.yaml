# Issue 64, the returns goal: the posed world model (agent.model.pose_film=decoder, prior_pose=true, view_dropout=0.5;
# docs/view-imagination.md, "The posed world model") at 30,000 steps on Lift against the baselines it is to beat,
# every arm at one commit with today's -cpu presets (strides 4/4) and the learn-cpu budget, pixels only, eager.
# The oracle arm against multi-front-side (goal >= 1.0x); the NeRF arm against single-front (>= 1.3x) and vi-learn-3.
# Arms are added at the end only: a sweep directory keeps its order.
# vi-learn-3's candidates are the three of the 22 nearest the 3-set, as in grids/fig1-lift-cpu.yaml.
name: lift-posed-cpu
presets: [lift-vi-learn-22-oracle-posed-cpu, lift-multi-front-side-cpu, lift-single-front-cpu,
          lift-vi-learn-22-posed-cpu, lift-vi-learn-3-cpu]
budget: learn-cpu
overrides: [synthesis.checkpoint=models/nerf-lift/nerf.pt, agent.compile=false]
preset_overrides:
  lift-vi-learn-3-cpu: ["agent.viewpoint.candidates=v22_00,v22_14,v22_15"]
panels:
  "Lift, the posed world model: oracle": [lift-single-front-cpu, lift-multi-front-side-cpu,
                                          lift-vi-learn-22-oracle-posed-cpu]
  "Lift, the posed world model: NeRF": [lift-single-front-cpu, lift-vi-learn-3-cpu, lift-vi-learn-22-posed-cpu]
