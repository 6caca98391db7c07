# Figure 1 on Lift, vi-learn-22 imagining with the oracle: the simulator renders the chosen viewpoint, a real
# second camera. An upper bound, reported beside the NeRF arms and never as the paper's ratios.
name: fig1-lift-oracle-cpu
presets: [lift-vi-learn-22-cpu]
overrides: [steps=30000, test_episodes=8, synthesis.name=oracle]
