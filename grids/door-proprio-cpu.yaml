# Door's -proprio-cpu presets at the learn-cpu budget (issue 65; make door-proprio-cpu): the single front view and
# the fixed front + side pair, each with the robot's proprioception and position-and-yaw actions (every arm alike);
# snapshots of the agent at every test, for the diagnosis of a lost policy. Single-front seed 0 is
# results/door-levers/runs/proprio (the same resolved config, commit 382c40b).
name: door-proprio-cpu
presets: [door-single-front-proprio-cpu, door-multi-front-side-proprio-cpu]
budget: learn-cpu
overrides: [snapshots=true, agent.compile=false]
