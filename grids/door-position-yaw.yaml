# Door at the learn-cpu budget with env.actions=position_yaw: the agent drives hand position, yaw and
# gripper (5 actions), the environment holds the hand pointing at the door; one seed.
name: door-position-yaw
presets: [door-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, env.actions=position_yaw]
