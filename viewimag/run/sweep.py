"""Sweeps: every (preset × seed) run of a grid, each in its own run directory, on local processes
or on a Ray cluster. Runs are the ordinary ``viewimag train`` command, so a finished run is
skipped (its ``done.json``), an interrupted one resumes, and a failed one never stops the rest.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import queue
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from viewimag.config import apply_overrides
from viewimag.errors import UserError
from viewimag.run.checkpoint import DONE, check_imagination, lock_holder
from viewimag.run.presets import GRID_BUDGETS, GRIDS, budget, built_in_panels, preset


@dataclass
class Grid:
    name: str
    presets: list[str]
    overrides: list[str] = field(default_factory=list)  # key=value for every run of the grid
    # Figure 1 panels drawn from the sweep, {title: presets} (empty: one panel of every preset)
    panels: dict[str, list[str]] = field(default_factory=dict)
    # key=value for the runs of one preset, after ``overrides`` (an arm that needs a setting the others must not get)
    preset_overrides: dict[str, list[str]] = field(default_factory=dict)
    command_line: list[str] = field(default_factory=list)  # key=value for every run, last of all
    budget: str | None = None  # a named budget (presets.BUDGETS) every run takes before ``overrides``

    def overrides_for(self, name: str) -> list[str]:
        return [*self.overrides, *self.preset_overrides.get(name, []), *self.command_line]

    def config(self, name: str):
        """The resolved config of the grid's runs of preset ``name`` (before their seed)."""
        return apply_overrides(preset(name, self.budget), self.overrides_for(name))


def load_grid(spec: str, overrides: list[str]) -> Grid:
    """A named grid, or a YAML file ``{name: ..., presets: [...], budget: NAME, overrides: [...], panels: {title:
    [...]}, preset_overrides: {preset: [...]}}`` (all but ``name`` and ``presets`` optional). ``overrides`` (the
    command line's) apply to every run, last: after the grid's budget, its own overrides and its
    ``preset_overrides``."""
    if spec in GRIDS:
        grid = Grid(spec, list(GRIDS[spec]), [], built_in_panels(spec), budget=GRID_BUDGETS.get(spec))
    elif spec.endswith((".yaml", ".yml")) and Path(spec).is_file():
        try:
            data = yaml.safe_load(Path(spec).read_text())
            grid = Grid(str(data["name"]), [str(p) for p in data["presets"]],
                        [str(o) for o in data.get("overrides", [])],
                        {str(k): [str(p) for p in v] for k, v in (data.get("panels") or {}).items()},
                        {str(k): [str(o) for o in v] for k, v in (data.get("preset_overrides") or {}).items()},
                        budget=str(data["budget"]) if data.get("budget") else None)
        except (yaml.YAMLError, KeyError, TypeError, AttributeError) as e:
            raise UserError(f"{spec}: not a grid file with name, presets and overrides ({e})") from None
        named = [(f"panel '{title}' draws", presets) for title, presets in grid.panels.items()]
        for what, presets in [*named, ("preset_overrides name", list(grid.preset_overrides))]:
            if stray := [p for p in presets if p not in grid.presets]:
                raise UserError(f"{spec}: {what} {', '.join(stray)}, not among the grid's presets")
    else:
        raise UserError(f"unknown grid '{spec}'; valid: {', '.join(GRIDS)} or a .yaml file")
    grid.command_line = list(overrides)
    if grid.budget:
        budget(grid.budget)  # a clear error for an unknown name
    for name in grid.presets:  # every run's config must resolve before anything starts
        grid.config(name).validate()
    return grid


@dataclass
class Trial:
    preset: str
    seed: int
    run: Path

    @property
    def log(self) -> Path:
        return self.run.parent / f"{self.run.name}.log"

    def command(self, overrides: list[str], budget_name: str | None = None) -> list[str]:
        return [sys.executable, "-m", "viewimag.cli", "train", "--preset", self.preset, "--run", str(self.run),
                *(["--budget", budget_name] if budget_name else []), f"seed={self.seed}", *overrides]

    def done(self, steps: int) -> bool:
        path = self.run / DONE
        return path.exists() and json.loads(path.read_text()).get("steps") == steps

    def status(self, steps: int) -> tuple[str, str]:
        """("done", "78.1 min"), ("started", "env step 12,000 logged") or ("not started", "")."""
        if self.done(steps):
            return "done", f"{json.loads((self.run / DONE).read_text()).get('wall_min', '?')} min"
        metrics = self.run / "metrics.jsonl"
        for line in reversed(metrics.read_text().splitlines() if metrics.exists() else []):
            try:
                return "started", f"env step {json.loads(line)['step']:,} logged"
            except (json.JSONDecodeError, KeyError):  # a line torn by a kill
                continue
        return ("started", "") if self.run.exists() else ("not started", "")


def trials(grid: Grid, seeds: int, out: Path, only: list[str] | None = None) -> list[Trial]:
    """Seed-major: seed 0 of every preset first, so that a sweep cut short still compares every arm.
    ``only``: the trials named ``PRESET`` (every seed) or ``PRESET:SEED``, in the same order."""
    every = [Trial(p, s, out / p / f"seed{s}") for s in range(seeds) for p in grid.presets]
    if not only:
        return every
    names = {f"{t.preset}:{t.seed}" for t in every} | set(grid.presets)
    if stray := [o for o in only if o not in names]:
        raise UserError(f"--only {', '.join(stray)}: not a preset of grid '{grid.name}' (or PRESET:SEED with a "
                        f"seed below --seeds {seeds}); its presets: {', '.join(grid.presets)}")
    return [t for t in every if t.preset in only or f"{t.preset}:{t.seed}" in only]


def budgets(grid: Grid) -> dict[str, int]:
    """The env steps at which each preset's run of the grid is done."""
    return {p: grid.config(p).steps for p in grid.presets}


def plan(grid: Grid, seeds: int, out: Path, only: list[str] | None = None) -> list[str]:
    """What a sweep would do, without running anything: a line per trial in the order they run."""
    steps = budgets(grid)
    listed = trials(grid, seeds, out, only)
    states = [t.status(steps[t.preset]) for t in listed]
    counts = Counter(kind for kind, _ in states)
    head = f"[sweep] {grid.name} -> {out}: {len(listed)} runs, " + ", ".join(f"{n} {k}" for k, n in counts.items())
    own = [f"  {name}'s runs also take: {' '.join(extra)}" for name, extra in grid.preset_overrides.items()]
    return [head, *own, *(f"  {t.preset} seed {t.seed}: {kind}{f' ({detail})' if detail else ''}"
                          for t, (kind, detail) in zip(listed, states, strict=True))]


def check_out_dir(out: Path, grid: Grid, seeds: int, write: bool = True) -> None:
    """``out`` holds this grid's sweep or nothing: never mix runs of two grids. A grid may grow presets at
    its end (arms added once the first ones ran). ``write``: create ``out`` and its manifest."""
    manifest = out / "sweep.json"
    if manifest.exists():
        saved = json.loads(manifest.read_text())
        presets = saved.get("presets") or []
        if saved.get("grid") != grid.name:
            raise UserError(f"{out} holds the sweep of grid '{saved.get('grid')}', not '{grid.name}'; "
                            "choose another --out")
        if grid.presets[:len(presets)] != presets:
            raise UserError(f"{out} holds grid '{grid.name}' with presets {', '.join(presets)}; the grid may add "
                            "presets at its end, not change or reorder these; choose another --out")
    elif out.exists() and any(out.iterdir()):
        raise UserError(f"{out} is not empty and holds no sweep; choose another --out")
    if not write:
        return
    out.mkdir(parents=True, exist_ok=True)
    manifest.write_text(json.dumps({"grid": grid.name, "presets": grid.presets, "overrides": grid.overrides,
                                    "preset_overrides": grid.preset_overrides, "command_line": grid.command_line,
                                    "seeds": seeds, "panels": grid.panels}, indent=2))


def tail(path: Path, lines: int = 5) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return "(no log)"


def run_trial(command: list[str], log: str, threads: int, gpus: str | None = None) -> int:
    """One run as a subprocess with ``threads`` CPU threads; its output goes to ``log``. ``gpus``: the
    CUDA_VISIBLE_DEVICES it gets ("" for none: the run's ``auto`` device is then the CPU); None: as inherited."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), VIEWIMAG_THREADS=str(threads))
    if gpus is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpus
        env.pop("MUJOCO_EGL_DEVICE_ID", None)  # chosen anew from the run's GPU (viewimag/gl.py)
    with open(log, "a") as f:
        return subprocess.run(command, stdout=f, stderr=subprocess.STDOUT, env=env).returncode


def visible_gpus() -> list[str]:
    """The ids of the CUDA devices this process sees, as CUDA_VISIBLE_DEVICES names them."""
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    listed = [g.strip() for g in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if g.strip()]
    return listed[:count] if listed else [str(i) for i in range(count)]


class LocalBackend:
    """Runs on this machine's cores: ``workers`` runs at a time, ``threads`` each, never more than the cores;
    with GPUs, each run gets one of them, spread round-robin over the workers."""

    def __init__(self, workers: int, threads: int, gpus: list[str] | None = None):
        cores = os.cpu_count() or 1
        if workers * threads > cores:
            raise UserError(f"{workers} workers x {threads} threads would oversubscribe the {cores} cores")
        self.pool = ThreadPoolExecutor(workers)
        self.threads = threads
        gpus = visible_gpus() if gpus is None else gpus
        self.slots: queue.Queue[str | None] = queue.Queue()
        for i in range(workers):
            self.slots.put(gpus[i % len(gpus)] if gpus else None)

    def _run(self, command: list[str], log: str) -> int:
        gpu = self.slots.get()
        try:
            return run_trial(command, log, self.threads, gpu)
        finally:
            self.slots.put(gpu)

    def submit(self, command: list[str], log: str) -> Future:
        return self.pool.submit(self._run, command, log)

    def close(self) -> None:
        self.pool.shutdown()


def _check_answers(address: str, timeout: float = 3.0) -> None:
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except (OSError, ValueError) as e:
        raise UserError(f"no Ray cluster answers at {address} ({e})") from None


class RayBackend:
    """Runs on an existing Ray cluster (``address``), one task per run with its resources."""

    def __init__(self, address: str, cpus: float, gpus: float, threads: int):
        try:
            import ray
        except ImportError:
            raise UserError("the ray backend needs Ray: pip install 'ray>=2.9'") from None
        if address != "auto":
            _check_answers(address)
        refused = getattr(ray.exceptions, "AuthenticationError", ())  # token auth: on by default since Ray 2.61
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        except refused as e:
            raise UserError(f"the Ray cluster at {address} refused this machine's token: {e}") from None
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise UserError(f"no Ray cluster answers at {address}: {str(e).splitlines()[0]}") from None
        self.ray = ray
        self.task = ray.remote(num_cpus=cpus, num_gpus=gpus)(run_trial)
        self.threads = threads
        # Ray sets CUDA_VISIBLE_DEVICES for a task it gave GPUs; one given none would otherwise see every GPU
        # of its node and take cuda:0 unscheduled: it runs on the CPU
        self.gpus = None if gpus else ""

    def submit(self, command: list[str], log: str) -> Future:
        return self.task.remote(command, log, self.threads, self.gpus).future()

    def close(self) -> None:
        self.ray.shutdown()


def sweep(grid: Grid, seeds: int, out: Path, backend, log=print, poll: float = 30.0,
          only: list[str] | None = None) -> dict[str, list[Trial]]:
    """Run every trial (of ``only``: :func:`trials`) not yet done; report progress every ``poll`` seconds.
    Returns trials by state. Refuses (UserError) before starting any where a run's synthesizer cannot imagine
    its candidates."""
    steps = budgets(grid)
    chosen = trials(grid, seeds, out, only)
    todo = [t for t in chosen if not t.done(steps[t.preset])]
    skipped = len(chosen) - len(todo)
    elsewhere = []  # runs another process is training now (another sweep, or a train started by hand)
    for t in todo:
        if pid := lock_holder(t.run):
            log(f"[sweep] {t.preset} seed {t.seed} is running in another process (pid {pid}): left to it")
            elsewhere.append(t)
    todo = [t for t in todo if t not in elsewhere]
    for name in dict.fromkeys(t.preset for t in todo):  # a synthesizer that cannot imagine a run's views fails now
        check_imagination(grid.config(name))
    log(f"[sweep] {grid.name}: {len(todo)} runs to do, {skipped} already done -> {out}")
    running: dict[Future, Trial] = {}
    for t in todo:
        t.run.parent.mkdir(parents=True, exist_ok=True)
        running[backend.submit(t.command(grid.overrides_for(t.preset), grid.budget), str(t.log))] = t
    state: dict[str, list[Trial]] = {"done": [], "failed": [], "elsewhere": elsewhere}
    start = time.time()
    while running:
        finished, _ = wait(list(running), timeout=poll, return_when=FIRST_COMPLETED)
        for fut in finished:
            t = running.pop(fut)
            try:
                ok = fut.result() == 0
            except Exception as e:  # noqa: BLE001  (a lost worker is a failed run, not a failed sweep)
                t.log.open("a").write(f"\n[sweep] the run's worker failed: {e}\n")
                ok = False
            state["done" if ok else "failed"].append(t)
            if not ok:
                log(f"[sweep] FAILED {t.preset} seed {t.seed} ({t.log}):\n{tail(t.log)}")
        active = sum(f.running() for f in running)
        log(f"[sweep] {len(state['done']) + skipped} done, {active} running, {len(running) - active} queued, "
            f"{len(state['failed'])} failed ({(time.time() - start) / 60:.1f} min)")
    if elsewhere:
        log(f"[sweep] {len(elsewhere)} run(s) left to the process training them; the same command takes up any "
            "that stops unfinished")
    backend.close()
    return state


def run_sweep(spec: str, overrides: list[str], seeds: int, out: str | None, only: str | None, list_only: bool,
              backend_name: str, workers: int, threads: int, address: str | None, cpus_per_trial: int | None,
              gpus_per_trial: float, poll: float, log=print) -> int:
    """``viewimag sweep``: the grid's trials on the chosen backend (or, with ``list_only``, its plan); how many
    failed."""
    if seeds <= 0 or workers <= 0 or threads <= 0:
        raise UserError("--seeds, --workers and --threads must be positive")
    grid = load_grid(spec, overrides)
    directory = Path(out or f"runs/{grid.name}")
    names = only.split(",") if only else None
    if list_only:
        check_out_dir(directory, grid, seeds, write=False)
        log("\n".join(plan(grid, seeds, directory, names)))
        return 0
    trials(grid, seeds, directory, names)  # a bad --only is refused before anything starts
    if backend_name == "ray":
        if not address:
            raise UserError("--backend ray needs --address of a running Ray cluster (host:port or 'auto')")
        backend = RayBackend(address, cpus_per_trial or threads, gpus_per_trial, threads)
    else:
        backend = LocalBackend(workers, threads)
    check_out_dir(directory, grid, seeds)
    return len(sweep(grid, seeds, directory, backend, log=log, poll=poll, only=names)["failed"])


# The command line: ``viewimag sweep``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--grid", required=True, help="fig1-left, fig1-middle, fig1-right (+ -cpu), "
                   "fig1-door-cpu (middle + right), cpu-occluded or a .yaml grid")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--out", help="sweep directory (default: runs/<grid>)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--workers", type=int, default=2, help="local: runs at a time (workers x threads <= cores)")
    p.add_argument("--threads", type=int, default=1, help="CPU threads per run")
    p.add_argument("--address", help="ray: address of an existing cluster (host:port, or auto)")
    p.add_argument("--cpus-per-trial", type=float, help="ray: CPUs reserved per run (default: --threads)")
    p.add_argument("--gpus-per-trial", type=float, default=0.0, help="ray: GPUs per run, fractions allowed")
    p.add_argument("--poll", type=float, default=30.0, help="seconds between progress lines")
    p.add_argument("--only", help="PRESET or PRESET:SEED, comma-separated: run only these of the grid's runs")
    p.add_argument("--list", action="store_true", help="print each run in the order the sweep runs them, with "
                   "its state (done, started, not started), and run nothing")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="for every run, e.g. synthesis.checkpoint=PATH")


def main(args: argparse.Namespace) -> None:
    failed = run_sweep(args.grid, args.overrides, args.seeds, args.out, args.only, args.list, args.backend,
                       args.workers, args.threads, args.address, args.cpus_per_trial, args.gpus_per_trial, args.poll,
                       log=functools.partial(print, flush=True))
    if failed:
        print(f"viewimag sweep: {failed} run(s) failed; the same command retries them", file=sys.stderr)
        sys.exit(1)
