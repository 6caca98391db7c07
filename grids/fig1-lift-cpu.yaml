# Figure 1 on Lift at the learn-cpu budget, the arms with real views only (issue 42): single-front and the
# fixed multi-view front + side. The imagined-view arms are grids/fig1-lift-nerf-cpu.yaml (the NeRF) and
# grids/fig1-lift-oracle-cpu.yaml (the simulator's render, an upper bound); make fig1-lift-cpu runs all three.
name: fig1-lift-cpu
presets: [lift-single-front-cpu, lift-multi-front-side-cpu]
overrides: [steps=30000, test_episodes=8]
