# Ablation row: the learn-cpu Lift run (critic lr 3e-4) with DreamerV1's actor distribution (tanh of a
# Gaussian, init std 5, mean scale 5, min std 1e-4) instead of the bounded-std Normal; one seed.
name: ablate-lift-tanh-normal
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, agent.behavior.actor_dist=tanh_normal,
            agent.behavior.min_std=0.0001]
