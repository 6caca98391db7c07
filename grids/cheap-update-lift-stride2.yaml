# Issue 41, a change of the maths: the learn-cpu Lift run imagining from every second replayed step
# (agent.behavior.start_stride=2) and reconstructing every second step's image (agent.model.decode_stride=2);
# three seeds. Its update is 1.6x the issue's, short of the 2x goal, so its runs were stopped in the world-model
# warm-up (2026-12-24) for grid cheap-update-lift-stride4 (docs/agent.md, "Cheaper updates").
name: cheap-update-lift-stride2
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.start_stride=2, agent.model.decode_stride=2]
