# Ablation row: the learn-cpu Lift run (critic lr 3e-4) with DreamerV2's target critic (a hard copy every
# 100 updates, no regulariser) instead of DreamerV3's EMA target and regulariser; one seed.
name: ablate-lift-hard-target
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, agent.behavior.target_ema=0,
            agent.behavior.value_reg=0, agent.behavior.target_every=100]
