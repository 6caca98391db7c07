# Issue 41, a change of the maths: the learn-cpu Lift run with a cheaper update, imagining from every second
# replayed step (agent.behavior.start_stride=2) and reconstructing every second step's image
# (agent.model.decode_stride=2); three seeds, against grid fig1-lift-cpu's single-front seeds (docs/agent.md,
# "Cheaper updates").
name: cheap-update-lift
presets: [lift-single-front-cpu]
overrides: [steps=30000, test_episodes=8, agent.behavior.start_stride=2, agent.model.decode_stride=2]
