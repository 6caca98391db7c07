# Figure 1 on Lift at the learn-cpu budget, pixels only (issue 42; make fig1-lift-cpu): single-front, the fixed
# multi-view front + side, vi-learn-22 imagining with the oracle (the simulator's render: an upper bound), and
# vi-random-22 and vi-learn-22 imagining with the paper's-encoder NeRF of models/nerf-lift (the oracle arm
# ignores the checkpoint); then vi-learn-3 (NeRF) and the paper's left panel, one real view each (side, bird).
# Arms are added at the end only: a sweep directory keeps its order.
# vi-learn-3's candidates are the three of the 22 nearest (5.9, 11.3, 10.3 degrees) the 3-set (v3_00..02): the NeRF
# was trained on the 22, and on the 3-set's own views it renders the static scene worse than the mean image
# (docs/view-synthesis.md), so vi-learn-22 vs vi-learn-3 changes the number of candidates and nothing else.
name: fig1-lift-cpu
presets: [lift-single-front-cpu, lift-multi-front-side-cpu, lift-vi-learn-22-oracle-cpu, lift-vi-random-22-cpu,
          lift-vi-learn-22-cpu, lift-single-side-cpu, lift-single-bird-cpu, lift-vi-learn-3-cpu]
budget: learn-cpu
overrides: [synthesis.checkpoint=models/nerf-lift/nerf.pt]
preset_overrides:
  lift-vi-learn-3-cpu: ["agent.viewpoint.candidates=v22_00,v22_14,v22_15"]
panels:
  "Lift: the paper's claims": [lift-single-front-cpu, lift-multi-front-side-cpu, lift-vi-random-22-cpu,
                               lift-vi-learn-22-cpu, lift-vi-learn-3-cpu, lift-vi-learn-22-oracle-cpu]
  "Lift: one real view each (the paper's left panel)": [lift-single-front-cpu, lift-single-side-cpu,
                                                        lift-single-bird-cpu]
