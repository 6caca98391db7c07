# Door at the learn-cpu budget with both Door levers: env.actions=position_yaw (5 actions, the hand held
# pointing at the door) and env.hand_box_penalty=0.02; one seed.
name: door-position-yaw-penalty
presets: [door-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, env.actions=position_yaw,
            env.hand_box_penalty=0.02]
