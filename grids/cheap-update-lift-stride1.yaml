# Issue 41, the baseline of grid cheap-update-lift-stride4 on the same machine and precision: the learn-cpu Lift
# run with the preset's own update (start_stride=1, decode_stride=1), run as that grid was (three runs on two
# cores, fp32), so that the two grids differ by the strides alone (docs/agent.md, "Cheaper updates").
# Decided before these runs finished: the -cpu presets take strides 4/4 if the strided arm's final test return over
# this arm's has a 95% Fieller interval that holds 1 and a point estimate of at least 0.8.
name: cheap-update-lift-stride1
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.start_stride=1, agent.model.decode_stride=1]
