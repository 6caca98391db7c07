# Ablation row: the learn-cpu Lift run (critic lr 3e-4) with DreamerV1's mean-squared-error critic and
# reward head instead of DreamerV3's symlog two-hot ones; one seed.
name: ablate-lift-mse-critic
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, agent.behavior.critic=mse,
            agent.model.reward_head=mse]
