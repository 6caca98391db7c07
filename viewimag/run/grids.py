"""Run budgets and grids, in one place: the CPU budget at which agents learn, the named grids of
(preset x seed) runs that ``viewimag sweep --grid NAME`` takes, and the overrides each applies.
Grid files (``grids/*.yaml``) add grids of the same form without code."""

from __future__ import annotations

# The CPU budget at which the single-view agents learn (grid learn-cpu, docs/agent.md): 30,000 env steps
# with the presets' own prefill (10,000 mixed) and world-model warm-up (1,000 updates), 8 test
# episodes per point. The paper: 1M steps.
LEARN_CPU_BUDGET = {"steps": 30_000, "test_episodes": 8}
# The CPU comparison grids (cpu-occluded, fig1-*-cpu) run at that budget, imagining with the oracle
# unless a grid file names a NeRF. Budgets never cut prefill or warm-up: runs without them collapsed.
CPU_GRID_BUDGET = LEARN_CPU_BUDGET | {"synthesis.name": "oracle"}

# The paper's Figure 1 panels; "-cpu" grids use the CPU presets of the same runs.
GRIDS: dict[str, list[str]] = {
    "fig1-left": ["lift-single-front", "lift-single-side", "lift-single-bird"],
    "fig1-middle": ["door-single-front", "door-multi-front-side", "door-vi-learn-22", "door-vi-learn-3"],
    "fig1-right": ["door-vi-learn-22", "door-vi-learn-3", "door-vi-random-22", "door-vi-random-3"],
}
GRIDS |= {f"{name}-cpu": [f"{p}-cpu" for p in presets] for name, presets in list(GRIDS.items())}
# Figure 1 middle and right share two runs: one sweep of the union draws both panels.
GRIDS["fig1-door-cpu"] = list(dict.fromkeys(GRIDS["fig1-middle-cpu"] + GRIDS["fig1-right-cpu"]))
PANELS = {"fig1-door-cpu": ["fig1-middle-cpu", "fig1-right-cpu"]}


def built_in_panels(grid: str) -> dict[str, list[str]]:
    """{title: presets} of the Figure 1 panels a named grid draws (none: one panel)."""
    return {name: list(GRIDS[name]) for name in PANELS.get(grid, [])}

CPU_GRID_OVERRIDES = [f"{k}={v}" for k, v in CPU_GRID_BUDGET.items()]
GRID_OVERRIDES = {name: CPU_GRID_OVERRIDES for name in ("fig1-middle-cpu", "fig1-right-cpu", "fig1-door-cpu")}
# The single-view agents learning at the CPU budget.
GRIDS["learn-cpu"] = ["lift-single-front-cpu", "door-single-front-cpu"]
GRID_OVERRIDES["learn-cpu"] = [f"{k}={v}" for k, v in LEARN_CPU_BUDGET.items()]
# The LiftOccluded protocol (vi-learn-22 with the oracle; the NeRF run adds
# synthesis.name=nerf synthesis.checkpoint=PATH as grid overrides in a grid file, grids/).
GRIDS["cpu-occluded"] = [f"liftoccluded-{p}-cpu" for p in
                         ("single-front", "multi-front-best", "vi-random-22", "vi-learn-22")]
