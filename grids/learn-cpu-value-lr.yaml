# The learn-cpu grid with the critic's learning rate 8e-5 -> 3e-4: the two-hot critic trailed its
# lambda-returns by 30% after 1,500 updates at 8e-5 (scripts/critic_lr_probe.py, docs/agent.md).
name: learn-cpu-value-lr
presets: [lift-single-front-cpu, door-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003]
