# make demo: set up a fresh machine, then run the main job at a small built-in default.
# make test: set up, then lint and run the test suite (what CI runs).
VENV := .venv/bin
DEMO := demo

.PHONY: setup demo test test-all bench lint clean

setup: .venv/.setup-done

.venv/.setup-done: scripts/setup.sh pyproject.toml constraints.txt
	bash scripts/setup.sh

demo: setup
	$(VENV)/viewimag collect --task Lift --views 22 --episodes 2 --horizon 40 --out $(DEMO)/lift.h5 --resume
	$(VENV)/viewimag views --data $(DEMO)/lift.h5 --episode 0 --step 10 --out $(DEMO)/lift_views.png

test: setup lint
	$(VENV)/python -m pytest -q

test-all: setup
	$(VENV)/python -m pytest -q -m ""

bench: setup
	$(VENV)/viewimag bench env
	$(VENV)/viewimag bench agent

lint: setup
	$(VENV)/ruff check viewimag tests

clean:
	rm -rf $(DEMO) .pytest_cache
