# make demo: set up a fresh machine, then run the main job at a small built-in default.
# make test: set up, then lint and run the test suite (what CI runs).
VENV := .venv/bin
DEMO := demo

.PHONY: setup demo test test-all bench cuda-smoke learn-cpu lint clean cpu-occluded fig1-door-cpu nerf-door-cpu nerf-door door-levers screen-lift door-proprio-cpu \
	nerf-lift fig1-lift-cpu

setup: .venv/.setup-done

.venv/.setup-done: scripts/setup.sh pyproject.toml constraints.txt
	bash scripts/setup.sh

# The main job at a small built-in default on Lift (minutes on two cores): collect a multi-view dataset, train a
# token NeRF on it (the stage, 10 iterations: far too few to imagine), then a tiny vi-learn-3 run that imagines
# with the NeRF that comes with the project (models/nerf-lift: the paper's pixels-only encoder, what every
# experiment runs), and draw what it imagines and chooses; beside them, the trained single-view agent that comes
# with the project (models/) plays two test episodes.
DEMO_VIEWS := front,v22_00,v22_14,v22_15
DEMO_ENV := --task Lift --views $(DEMO_VIEWS) --horizon 100
DEMO_MODEL := models/lift-single-front-cpu
DEMO_NERF := models/nerf-lift/nerf.pt
demo: setup $(DEMO)/vi/returns.png $(DEMO)/nerf/nerf.pt
	$(VENV)/viewimag nerf-figure --checkpoint $(DEMO_NERF) --data $(DEMO)/lift_eval.h5 --out $(DEMO)/real_vs_imagined.png
	$(VENV)/viewimag viewpoints --run $(DEMO)/vi --out $(DEMO)/viewpoints.png
	cp $(DEMO)/vi/returns.png $(DEMO)/returns.png
	$(VENV)/viewimag eval --run $(DEMO_MODEL) --episodes 2 --out $(DEMO)/trained_agent.json --video $(DEMO)/trained_agent.gif
	@echo "demo: in $(DEMO)/: real_vs_imagined.png ($(DEMO_NERF)), the tiny run's viewpoints.png and returns.png"
	@echo "      (run in $(DEMO)/vi), the token NeRF stage in $(DEMO)/nerf; trained_agent.png/.gif: $(DEMO_MODEL)"
	@echo "      (30,000 env steps, see models/README.md) lifting the cube"

$(DEMO)/lift.h5: | setup
	$(VENV)/viewimag collect $(DEMO_ENV) --episodes 4 --out $@ --resume

$(DEMO)/lift_eval.h5: | setup
	$(VENV)/viewimag collect $(DEMO_ENV) --episodes 2 --seed 1000 --out $@ --resume

$(DEMO)/nerf/nerf.pt: $(DEMO)/lift.h5 $(DEMO)/lift_eval.h5
	$(VENV)/viewimag train-nerf --data $< --eval-data $(DEMO)/lift_eval.h5 --out $(DEMO)/nerf --resume iterations=10 \
		eval_every=10 checkpoint_every=10 log_every=5

# The tiny budget (viewimag presets): 240 env steps of 40-step episodes, the pipeline end to end, not an agent
# that learns (that takes the learn-cpu budget); the candidates are three of the shipped NeRF's 22.
$(DEMO)/vi/returns.png: | setup
	$(VENV)/viewimag train --preset lift-vi-learn-3-cpu --budget tiny --run $(DEMO)/vi synthesis.checkpoint=$(DEMO_NERF) \
		agent.viewpoint.candidates=v22_00,v22_14,v22_15 steps=240

# The CPU-scale protocol on LiftOccluded, at the learn-cpu budget (30,000 steps a run; what a run costs:
# docs/experiments.md, "What a run costs"), every step resuming or skipped when done): the visibility table,
# the oracle grid and a random policy's return, a NeRF trained on mixed LiftOccluded data with its held-out evaluation
# and pictures, vi-learn-22 with that NeRF, then Figure 1, the table and every run's metrics and config
# under results/cpu-occluded/.
OCC_ENV := --task LiftOccluded --controller OSC_POSITION --hand-box true --horizon 200 --views front,22 --policy mixed
OCC := results/cpu-occluded
cpu-occluded: setup $(OCC)/visibility.json
	$(VENV)/viewimag sweep --grid cpu-occluded --seeds 2 --workers 2 --threads 1
	$(MAKE) $(OCC)/random_policy.json $(OCC)/nerf/eval.json $(OCC)/nerf/real_vs_imagined.png
	$(VENV)/viewimag sweep --grid grids/cpu-occluded-nerf.yaml --seeds 2 --workers 2 --threads 1
	for run in runs/cpu-occluded/*-vi-*/seed? runs/cpu-occluded-nerf/*/seed?; do \
	  test -e $$run/choice_visibility.json || $(VENV)/viewimag visibility --run $$run --episodes 4 || exit 1; done
	$(VENV)/viewimag plot --runs runs/cpu-occluded runs/cpu-occluded-nerf --out results/cpu-occluded/figure1
	scripts/keep-results.sh results/cpu-occluded runs/cpu-occluded runs/cpu-occluded-nerf

# Figure 1 middle and right at the learn-cpu budget (14 runs of 30,000 steps: most of a day on 2 cores),
# the saliency of single-front and vi-learn-22, and the HTML report ($(FIG1)/report.html).
FIG1 := runs/fig1-door-cpu
fig1-door-cpu: setup
	$(VENV)/viewimag sweep --grid fig1-door-cpu --seeds 2 --workers 2 --threads 1
	$(VENV)/viewimag plot --runs $(FIG1) --out results/fig1-door-cpu/figure1
	$(VENV)/viewimag saliency --run $(FIG1)/door-vi-learn-22-cpu/seed0 --baseline $(FIG1)/door-single-front-cpu/seed0
	cp $(FIG1)/door-vi-learn-22-cpu/seed0/saliency.png results/fig1-door-cpu/saliency_vi-learn-22_vs_single-front_seed0.png
	$(VENV)/viewimag report --runs $(FIG1)
	scripts/keep-results.sh results/fig1-door-cpu $(FIG1)

# Figure 1 on Lift at the learn-cpu budget, pixels only (docs/experiments.md): the eight arms of
# grids/fig1-lift-cpu.yaml (the claims' six and the paper's left panel; two panels of Figure 1), three seeds
# each, seed 0 of every arm first (30,000 steps a run, two at a time; the wall times of each run:
# docs/experiments.md), every run resuming or skipped when done (on a fresh clone, the finished runs kept in
# results/ are put back first, and skipped); then the random policy's return, the chosen viewpoints'
# visibility, the per-seed learning table, Figure 1, the results and claims tables, the saliency of
# vi-learn-22 seed 0 beside single-front (beside the shipped single-front agent where seed 0 has no
# checkpoint, as after restoring finished runs from results/; the file names the baseline), π's choices over
# training, the HTML report, and every run's small files under results/fig1-lift-cpu/.
# Imagines with the NeRF of models/nerf-lift (make nerf-lift).
FIG1_LIFT := runs/fig1-lift-cpu
FIG1_LIFT_OUT := results/fig1-lift-cpu
fig1-lift-cpu: setup models/nerf-lift/nerf.pt
	scripts/restore-results.sh $(FIG1_LIFT_OUT) $(FIG1_LIFT)
	$(VENV)/viewimag sweep --grid grids/fig1-lift-cpu.yaml --seeds 3 --workers 2 --threads 1 --out $(FIG1_LIFT)
	test -e $(FIG1_LIFT)/lift-single-front-cpu/seed0/eval-random.json || \
	  $(VENV)/viewimag eval --run $(FIG1_LIFT)/lift-single-front-cpu/seed0 --policy random --episodes 20
	for run in $(FIG1_LIFT)/*-vi-*/seed?; do \
	  if test -e $$run/choice_visibility.json; then :; \
	  elif test -e $$run/checkpoint.pt; then $(VENV)/viewimag visibility --run $$run --episodes 4 || exit 1; \
	  else echo "visibility: $$run has no checkpoint (restored from results/): not measured"; fi; done
	$(VENV)/viewimag learning --runs $(FIG1_LIFT) --out $(FIG1_LIFT_OUT)
	$(VENV)/viewimag plot --runs $(FIG1_LIFT) --out $(FIG1_LIFT_OUT)/figure1
	vi=$(FIG1_LIFT)/lift-vi-learn-22-cpu/seed0; base=$(FIG1_LIFT)/lift-single-front-cpu/seed0; \
	  test -e $$base/checkpoint.pt || base=$(DEMO_MODEL); \
	  if test -e $$vi/checkpoint.pt; then $(VENV)/viewimag saliency --run $$vi --baseline $$base && \
	    cp $$vi/saliency.png $(FIG1_LIFT_OUT)/saliency_vi-learn-22_seed0_vs_$$(basename $$(dirname $$base))-$$(basename $$base).png; \
	  else echo "saliency: $$vi has no checkpoint (restored from results/): the figure in results/ stays"; fi
	$(VENV)/viewimag viewpoints --run $(FIG1_LIFT)/lift-vi-learn-22-cpu/seed0 --choices \
	  --out $(FIG1_LIFT_OUT)/choices_vi-learn-22_seed0.png
	$(VENV)/viewimag report --runs $(FIG1_LIFT) --out $(FIG1_LIFT_OUT)/report.html
	scripts/keep-results.sh $(FIG1_LIFT_OUT) $(FIG1_LIFT)

# The paper's-encoder NeRF for Lift (model.proprio=false: the agents see pixels only): 120 mixed expert/random episodes
# recorded every 5th step from the front view, the 22 candidates and the side, the cpu training preset, its held-out
# evaluation and Figure 2 (left) under results/nerf-lift/, and the checkpoint with fp16 weights as
# models/nerf-lift/nerf.pt (times: docs/view-synthesis.md). The checkpoint and the results come with the project:
# with them there, this target does nothing and fig1-lift-cpu trains no NeRF (delete results/nerf-lift/ to
# evaluate again, models/nerf-lift/ to train again).
LIFT_TASK := --task Lift --controller OSC_POSITION --hand-box true --horizon 200 --policy mixed
LIFT_ENV := $(LIFT_TASK) --views front,22,side
nerf-lift: setup models/nerf-lift/nerf.pt results/nerf-lift/eval.json results/nerf-lift/fig2_left.png \
	results/nerf-lift/eval_v3.json

models/nerf-lift/nerf.pt:
	$(MAKE) runs/nerf-lift/nerf.pt
	$(VENV)/viewimag export --nerf runs/nerf-lift/nerf.pt --out $@

data/lift_train120e5.h5: | setup
	$(VENV)/viewimag collect $(LIFT_ENV) --episodes 120 --every 5 --out $@ --resume

data/lift_eval.h5: | setup
	$(VENV)/viewimag collect $(LIFT_ENV) --episodes 4 --seed 1000 --out $@ --resume

runs/nerf-lift/nerf.pt: data/lift_train120e5.h5 data/lift_eval.h5
	$(VENV)/viewimag train-nerf --data $< --eval-data data/lift_eval.h5 --out runs/nerf-lift --preset cpu --resume \
		model.proprio=false eval_every=1000 eval_states=24

results/nerf-lift/eval.json: | models/nerf-lift/nerf.pt data/lift_eval.h5
	mkdir -p $(@D)
	$(VENV)/viewimag eval-nerf --checkpoint models/nerf-lift/nerf.pt --data data/lift_eval.h5 --out $@ --stride 10 \
		> results/nerf-lift/eval.txt
	cat results/nerf-lift/eval.txt

results/nerf-lift/fig2_left.png: | models/nerf-lift/nerf.pt data/lift_eval.h5
	$(VENV)/viewimag nerf-figure --checkpoint models/nerf-lift/nerf.pt --data data/lift_eval.h5 --out $@

# The same held-out episodes from the 3-set's viewpoints, which the NeRF did not train on (docs/view-synthesis.md).
data/lift_eval_v3.h5: | setup
	$(VENV)/viewimag collect $(LIFT_TASK) --views front,3 --episodes 4 --seed 1000 --out $@ --resume

results/nerf-lift/eval_v3.json: | models/nerf-lift/nerf.pt data/lift_eval_v3.h5
	mkdir -p $(@D)
	$(VENV)/viewimag eval-nerf --checkpoint models/nerf-lift/nerf.pt --data data/lift_eval_v3.h5 --out $@ --stride 10 \
		> results/nerf-lift/eval_v3.txt
	$(VENV)/viewimag nerf-figure --checkpoint models/nerf-lift/nerf.pt --data data/lift_eval_v3.h5 \
		--out results/nerf-lift/fig2_v3.png
	cat results/nerf-lift/eval_v3.txt

# The view-synthesis protocol on Door (its cost: docs/view-synthesis-experiments.md; every step
# resumes or is skipped when done): 80 random-policy episodes recorded every 5th step, the cpu-preset NeRF,
# its held-out evaluation from the front view, Figure 2 (left) and the renderer benchmark, under $(NERF)/.
DOOR_ENV := --task Door --views front,22
NERF_RUN := runs/nerf-door80e5-11k-proprio
NERF := results/nerf-door80e5-11k-proprio
nerf-door-cpu: setup $(NERF)/eval.json $(NERF)/fig2_left.png $(NERF)/bench.txt

data/door_train80e5.h5: | setup
	$(VENV)/viewimag collect $(DOOR_ENV) --episodes 80 --every 5 --out $@ --resume

data/door_eval.h5: | setup
	$(VENV)/viewimag collect $(DOOR_ENV) --episodes 3 --seed 1000 --out $@ --resume

$(NERF_RUN)/nerf.pt: data/door_train80e5.h5 data/door_eval.h5
	$(VENV)/viewimag train-nerf --data $< --eval-data data/door_eval.h5 --out $(NERF_RUN) --preset cpu --resume \
		eval_every=1000 eval_states=24

$(NERF)/eval.json: $(NERF_RUN)/nerf.pt
	mkdir -p $(@D)
	$(VENV)/viewimag eval-nerf --checkpoint $< --data data/door_eval.h5 --out $@ --stride 10 > $(NERF)/eval.txt
	cat $(NERF)/eval.txt
	install -m644 $(NERF_RUN)/config.json $(NERF_RUN)/metrics.jsonl $(NERF_RUN)/heldout.png $(@D)

$(NERF)/fig2_left.png: $(NERF_RUN)/nerf.pt
	$(VENV)/viewimag nerf-figure --checkpoint $< --data data/door_eval.h5 --out $@

$(NERF)/bench.txt: $(NERF_RUN)/nerf.pt
	$(VENV)/viewimag bench nerf --checkpoint $< --data data/door_eval.h5 > $@
	cat $@

# The paper's-encoder NeRF for Door (model.proprio=false, what the Door vi arms imagine with): 80 mixed
# expert/random episodes recorded every 5th step in the agents' environment (the -cpu presets' hand box), so that
# the data covers the task (the lever turned, the door opened), not only the random policy's reach; 3 held-out mixed
# episodes of another seed; the cpu training preset, its evaluation and Figure 2 (left) under results/nerf-door/,
# and the checkpoint with fp16 weights as models/nerf-door/nerf.pt (delete them to train or evaluate again).
DOOR_MIXED := --task Door --hand-box true --policy mixed --views front,22
nerf-door: setup models/nerf-door/nerf.pt results/nerf-door/eval.json results/nerf-door/fig2_left.png

data/door_mixed80e5.h5: | setup
	$(VENV)/viewimag collect $(DOOR_MIXED) --episodes 80 --every 5 --workers 1 --out $@ --resume

data/door_mixed_eval.h5: | setup
	$(VENV)/viewimag collect $(DOOR_MIXED) --episodes 3 --seed 1000 --workers 1 --out $@ --resume

runs/nerf-door/nerf.pt: data/door_mixed80e5.h5 data/door_mixed_eval.h5
	$(VENV)/viewimag train-nerf --data $< --eval-data data/door_mixed_eval.h5 --out runs/nerf-door --preset cpu --resume \
		model.proprio=false eval_every=1000 eval_states=24

models/nerf-door/nerf.pt:
	$(MAKE) runs/nerf-door/nerf.pt
	$(VENV)/viewimag export --nerf runs/nerf-door/nerf.pt --out $@

results/nerf-door/eval.json: | models/nerf-door/nerf.pt data/door_mixed_eval.h5
	mkdir -p $(@D)
	$(VENV)/viewimag eval-nerf --checkpoint models/nerf-door/nerf.pt --data data/door_mixed_eval.h5 --out $@ --stride 10 \
		> results/nerf-door/eval.txt
	cat results/nerf-door/eval.txt
	install -m644 runs/nerf-door/config.json runs/nerf-door/metrics.jsonl runs/nerf-door/heldout.png $(@D)

results/nerf-door/fig2_left.png: | models/nerf-door/nerf.pt data/door_mixed_eval.h5
	$(VENV)/viewimag nerf-figure --checkpoint models/nerf-door/nerf.pt --data data/door_mixed_eval.h5 --out $@

data/liftoccluded.h5: | setup
	$(VENV)/viewimag collect $(OCC_ENV) --episodes 40 --out $@ --resume

data/liftoccluded_eval.h5: | setup
	$(VENV)/viewimag collect $(OCC_ENV) --episodes 4 --seed 1000 --out $@ --resume

runs/nerf-liftoccluded/nerf.pt: data/liftoccluded.h5 data/liftoccluded_eval.h5
	$(VENV)/viewimag train-nerf --data $< --eval-data data/liftoccluded_eval.h5 --out runs/nerf-liftoccluded --resume

$(OCC)/visibility.json: | setup
	$(VENV)/viewimag visibility --task LiftOccluded --controller OSC_POSITION --hand-box true --horizon 200 \
		--episodes 10 --out $@

$(OCC)/random_policy.json: | setup
	$(VENV)/viewimag eval --run runs/cpu-occluded/liftoccluded-single-front-cpu/seed0 --policy random --episodes 20 --out $@

$(OCC)/nerf/eval.json: runs/nerf-liftoccluded/nerf.pt
	$(VENV)/viewimag eval-nerf --checkpoint $< --data data/liftoccluded_eval.h5 --out $@ --stride 10
	install -m644 runs/nerf-liftoccluded/config.json runs/nerf-liftoccluded/metrics.jsonl $(@D)

$(OCC)/nerf/real_vs_imagined.png: runs/nerf-liftoccluded/nerf.pt
	$(VENV)/viewimag nerf-figure --checkpoint $< --data data/liftoccluded_eval.h5 --out $@

test: setup lint
	$(VENV)/python -m pytest -q

test-all: setup
	$(VENV)/python -m pytest -q -m ""

bench: setup
	$(VENV)/viewimag bench env
	$(VENV)/viewimag bench agent

# The single-view agents at the CPU budget (docs/agent.md): 3 seeds of Lift and Door single-front, 30,000
# steps each (what a run costs: docs/experiments.md, "What a run costs"), their random baselines, the per-seed
# table and figure, and every run's small files under results/learn-cpu/.
LEARN := runs/learn-cpu
learn-cpu: setup
	$(VENV)/viewimag sweep --grid learn-cpu --seeds 3 --workers 2 --threads 1 --out $(LEARN)
	for preset in lift-single-front-cpu door-single-front-cpu; do test -e $(LEARN)/$$preset/seed0/eval-random.json || \
	  $(VENV)/viewimag eval --run $(LEARN)/$$preset/seed0 --policy random --episodes 20 || exit 1; done
	$(VENV)/viewimag learning --runs $(LEARN) --out results/learn-cpu
	scripts/keep-results.sh results/learn-cpu $(LEARN)

# The world-model screen on Lift (issue 64): the screens that rank the world-model levers (9-19 min each on one
# core), each resuming or skipped when its results are in results/screen-lift/, and their table.
screen-lift: setup
	scripts/screen-lift.sh

# Door's levers against the loss of its early policy (issue 65): one seed-0 run of 30,000 steps per lever (about an
# hour each on one core), each resuming or skipped when its results are in results/door-levers/, their snapshots
# measured and the learning table beside the baseline (scripts/door-levers.sh ARM... runs some of them).
door-levers: setup
	scripts/door-levers.sh

# Door's -proprio-cpu presets (issue 65; results/door-proprio-cpu/README.md): single-front seeds 0-2 and the fixed
# front + side pair seed 0 at 30,000 steps (40-60 min each on one core), resuming; the random and zero-action
# baselines (20 episodes), each run's snapshots measured (4 episodes each), the learning table, the small files kept.
DOOR_PROPRIO := runs/door-proprio-cpu
DOOR_PROPRIO_OUT := results/door-proprio-cpu
DOOR_PROPRIO_RUNS := door-single-front-proprio-cpu:0,door-single-front-proprio-cpu:1,door-single-front-proprio-cpu:2,door-multi-front-side-proprio-cpu:0
door-proprio-cpu: setup
	scripts/restore-results.sh $(DOOR_PROPRIO_OUT) $(DOOR_PROPRIO)
	$(VENV)/viewimag sweep --grid grids/door-proprio-cpu.yaml --seeds 3 --workers 2 --threads 1 --out $(DOOR_PROPRIO) \
	  --only $(DOOR_PROPRIO_RUNS)
	for policy in random zero; do run=$(DOOR_PROPRIO)/door-single-front-proprio-cpu/seed0; \
	  test -e $$run/eval-$$policy.json || $(VENV)/viewimag eval --run $$run --policy $$policy --episodes 20 || exit 1; done
	for run in $(DOOR_PROPRIO)/*/seed?; do out=$(DOOR_PROPRIO_OUT)/snapshots/$${run#$(DOOR_PROPRIO)/}; \
	  if test -e $$out/snapshots.json || ! test -d $$run/snapshots; then :; \
	  else $(VENV)/viewimag snapshots --run $$run --out $$out --episodes 4 || exit 1; fi; done
	$(VENV)/viewimag learning --runs $(DOOR_PROPRIO) --out $(DOOR_PROPRIO_OUT)
	scripts/keep-results.sh $(DOOR_PROPRIO_OUT) $(DOOR_PROPRIO)

# Every GPU-node path at a tiny size (a few minutes; the CPU where there is no GPU): a table, non-zero on failure.
cuda-smoke: setup
	$(VENV)/viewimag smoke --out runs/smoke

lint: setup
	$(VENV)/ruff check viewimag tests scripts

clean:
	rm -rf $(DEMO) .pytest_cache
