# Ablation row: the learn-cpu Lift run (critic lr 3e-4) with DreamerV1's actor and critic MLPs (ELU, no
# LayerNorm) instead of LayerNorm + SiLU; one seed.
name: ablate-lift-no-norm
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, agent.behavior.norm=false,
            agent.behavior.act=elu]
