# Issue 41, a change of the maths: the learn-cpu Lift run with a cheaper update, imagining from every fourth
# replayed step (agent.behavior.start_stride=4) and reconstructing every fourth step's image
# (agent.model.decode_stride=4), as the -cpu presets now do; three seeds, against grid cheap-update-lift-stride1
# (docs/agent.md, "Cheaper updates").
name: cheap-update-lift-stride4
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.start_stride=4, agent.model.decode_stride=4]
