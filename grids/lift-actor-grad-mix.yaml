# Lever: the learn-cpu Lift run with a tenth of the actor's gradient from REINFORCE (log π times the
# advantage) and the rest from dynamics backpropagation (DreamerV1: all backpropagation); one seed.
name: lift-actor-grad-mix
presets: [lift-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, agent.behavior.actor_grad_mix=0.1]
