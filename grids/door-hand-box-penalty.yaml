# Door at the learn-cpu budget (critic lr 3e-4) with a penalty for pushing the hand into the faces of its
# box (env.hand_box_penalty: -0.02 x the shortened step; the task reward is kept as task_reward); one seed.
name: door-hand-box-penalty
presets: [door-single-front-cpu]
budget: learn-cpu
overrides: [agent.behavior.value_lr=0.0003, env.hand_box_penalty=0.02]
