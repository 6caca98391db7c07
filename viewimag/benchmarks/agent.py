"""Agent benchmark: seconds per DreamerV1 training update (world model, behaviour, both) at the
paper's size and the CPU presets' size, in fp32 and bf16, the work an update does and the share of the
device's matrix-product rate it runs at, and environment steps per second while acting against the
environment alone, all in one process."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from viewimag.agent.dreamer import Dreamer
from viewimag.config import apply_overrides
from viewimag.device import cpu_name, native_bf16, resolve_device, resolve_precision
from viewimag.envs.tasks import ViewEnv
from viewimag.run.presets import GRID_BUDGETS, GRIDS, preset
from viewimag.run.process import allocator, tune_glibc_for_training


def random_batch(batch: int, length: int, views: int, action_dim: int, size: int = 64) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    c2w = torch.eye(4).expand(batch, length, views, 4, 4).clone()
    return {"images": torch.randint(0, 256, (batch, length, views, size, size, 3), dtype=torch.uint8, generator=g),
            "c2w": c2w, "action": torch.rand(batch, length, action_dim, generator=g) * 2 - 1,
            "reward": torch.rand(batch, length, generator=g)}


# The `-cpu` update before its strides (DreamerV1's: every replayed step imagined from and reconstructed), timed
# beside the preset's own (docs/agent.md, "Cheaper updates").
DREAMER_UPDATE = ("agent.behavior.start_stride=1", "agent.model.decode_stride=1")


def time_updates(preset_name: str, precision: str, updates: int, device: str = "auto",
                 compile: bool = False, overrides: tuple[str, ...] = ()) -> dict[str, float]:
    cfg = apply_overrides(preset(preset_name), list(overrides))
    cfg.agent.precision, cfg.agent.device, cfg.agent.compile = precision, device, compile
    torch.manual_seed(0)
    agent = Dreamer(1, 7, cfg.agent)
    batch = agent.to_device(random_batch(cfg.batch_size, cfg.batch_length, 1, 7))
    t0 = time.perf_counter()
    agent.update(batch)  # warm-up: allocator, kernels, and with ``compile`` the compiler
    first = time.perf_counter() - t0
    model = behavior = 0.0
    for _ in range(updates):
        m, _ = agent.update(batch)
        model, behavior = model + m["time/model_s"], behavior + m["time/behavior_s"]
    return {"model": model / updates, "behavior": behavior / updates, "total": (model + behavior) / updates,
            "first": first, "batch": f"{cfg.batch_size}x{cfg.batch_length}"}


def update_flops(preset_name: str, views: int = 1, device: str = "auto",
                 overrides: tuple[str, ...] = ()) -> dict[str, float]:
    """FLOPs of one update of a preset's agent (world model, behaviour): its matrix products and
    convolutions, forward and backward, as torch's FlopCounterMode counts them (2 per multiply-add). Elementwise
    work is not counted, so a rate computed from these is a lower bound of the arithmetic done."""
    cfg = apply_overrides(preset(preset_name), list(overrides))
    cfg.agent.precision, cfg.agent.device, cfg.agent.compile = "fp32", device, False
    torch.manual_seed(0)
    agent = Dreamer(views, 7, cfg.agent)
    batch = agent.to_device(random_batch(cfg.batch_size, cfg.batch_length, views, 7))
    counted = {}
    for part, behavior in (("model", False), ("total", True)):
        with FlopCounterMode(display=False) as counter:
            agent.update(batch, behavior=behavior)
        counted[part] = float(counter.get_total_flops())
    return {"model": counted["model"], "behavior": counted["total"] - counted["model"], "total": counted["total"]}


def matmul_rate(precision: str, device: torch.device, n: int = 2048, reps: int = 5) -> float:
    """FLOP/s of an n×n by n×n matrix product at ``precision`` on ``device``, the best of ``reps``: what the
    library reaches on this hardware with the threads the process has, the yardstick of the rates above."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = (torch.randn(n, n, device=device).to(dtype) for _ in range(2))
    best = float("inf")
    for _ in range(reps + 1):  # the first product warms the kernels up
        t0 = time.perf_counter()
        a @ b
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def acting_rate(steps: int) -> tuple[float, float]:
    """(env steps/s with the CPU-preset actor choosing the actions, with random actions)."""
    cfg = preset("lift-single-front-cpu")
    env = ViewEnv(cfg.env)
    agent = Dreamer(1, env.action_dim, cfg.agent)
    c2w = torch.from_numpy(env.cameras()[0][None]).float()
    rng = np.random.default_rng(0)
    rates = {"agent": [], "random": []}
    try:
        for block in range(4):  # alternate blocks so that load on the machine hits both alike
            for mode in ("agent", "random") if block % 2 == 0 else ("random", "agent"):
                obs, _ = env.reset(seed=block)
                carry = agent.initial()
                t0 = time.perf_counter()
                for step in range(steps):
                    if step and step % env.max_steps == 0:  # a new episode past the horizon
                        obs, _ = env.reset(seed=block)
                        carry = agent.initial()
                    if mode == "agent":
                        a, carry = agent.act(torch.from_numpy(obs["images"][None]), c2w, carry, explore=True)
                        action = a[0].float().cpu().numpy()
                    else:
                        action = rng.uniform(-1, 1, env.action_dim)
                    obs, *_ = env.step(action)
                rates[mode].append(steps * cfg.env.action_repeat / (time.perf_counter() - t0))
    finally:
        env.close()
    return float(np.median(rates["agent"])), float(np.median(rates["random"]))


def paper_grid_budget(seconds_per_update: float, env_steps_per_s: float, seeds: int = 3) -> dict[str, float]:
    """Hours per paper-size run (updates, acting) and days for Figure 1 middle and right, at these rates.

    Synthesis (one imagined view per step and the candidate pools) comes on top: ``bench vi``.
    """
    cfg = preset("door-single-front")
    updates = cfg.steps // cfg.train_every * cfg.train_steps
    runs = len(dict.fromkeys(GRIDS["fig1-middle"] + GRIDS["fig1-right"])) * seeds
    update_h, acting_h = updates * seconds_per_update / 3600, cfg.steps / env_steps_per_s / 3600
    return {"updates": updates, "runs": runs, "update_h": update_h, "acting_h": acting_h,
            "grid_days": runs * (update_h + acting_h) / 24}


def cpu_run_projection(seconds_per_update: float, env_steps_per_s: float) -> dict[str, float]:
    """Minutes of one run of grid learn-cpu's Lift preset at these rates: its updates (warm-up, the first
    training call, then ``train_steps`` per ``train_every``) and its acting, test episodes included."""
    cfg = preset(GRIDS["learn-cpu"][0], GRID_BUDGETS["learn-cpu"])
    updates = cfg.model_warmup + cfg.train_steps + (cfg.steps - cfg.prefill) // cfg.train_every * cfg.train_steps
    tested = (cfg.steps // cfg.test_every + 1) * cfg.test_episodes * cfg.env.horizon
    return {"steps": cfg.steps, "updates": updates, "update_min": updates * seconds_per_update / 60,
            "acting_min": (cfg.steps + tested) / env_steps_per_s / 60}


def work_table(rows: list, device: torch.device, precisions: tuple[str, ...]) -> str:
    """The work of each size's update, the rate each timed row ran at, and that rate's share of this
    device's matrix-product rate at its precision: how much faster the same maths could run here at most."""
    peak = {p: matmul_rate(p, device) for p in precisions}
    flops = {(name, o): update_flops(name, overrides=o) for name, o in dict.fromkeys((n, o) for n, _, _, o, _ in rows)}
    rates = ", ".join(f"{v / 1e9:.0f} GFLOP/s in {p}" for p, v in peak.items())
    lines = ["\nWork per update (matrix products and convolutions, forward and backward; FlopCounterMode) and "
             f"rate; a 2048x2048 matrix product runs at {rates} here",
             "| size | precision | GFLOP: world model / behaviour / total | GFLOP/s: world model / behaviour / total "
             "| of the matmul rate | at most faster |", "|---|---|---|---|---|---|"]
    for name, precision, compile, overrides, r in rows:
        f = flops[name, overrides]
        rate = {k: f[k] / r[k] for k in ("model", "behavior", "total")}
        label = row_label(precision, compile, overrides)
        lines.append(f"| {'cpu' if name.endswith('-cpu') else 'paper'} | {label} | {f['model'] / 1e9:.1f} / "
                     f"{f['behavior'] / 1e9:.1f} / {f['total'] / 1e9:.1f} | {rate['model'] / 1e9:.1f} / "
                     f"{rate['behavior'] / 1e9:.1f} / {rate['total'] / 1e9:.1f} "
                     f"| {rate['total'] / peak[precision]:.0%} | {peak[precision] / rate['total']:.2f}x |")
    return "\n".join(lines)


def row_label(precision: str, compile: bool, overrides: tuple[str, ...]) -> str:
    return precision + (", world model compiled" if compile else "") + (
        f" ({', '.join(o.rsplit('.', 1)[-1] for o in overrides)}: other maths)" if overrides else "")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``viewimag bench agent``'s options."""
    parser.add_argument("--steps", type=int, default=100, help="environment steps per acting measurement")
    parser.add_argument("--updates", type=int, default=5, help="CPU-size updates timed per precision")
    parser.add_argument("--paper-updates", type=int, default=2, help="paper-size updates timed per precision")
    parser.add_argument("--no-compile", action="store_true",
                        help="skip the compiled updates (each compiles for minutes)")


def main(args: argparse.Namespace) -> None:
    tune_glibc_for_training()  # it times what train does, under train's allocator
    device = resolve_device("auto")
    # bf16 only where the device computes it: emulated, it takes many times fp32's time and says nothing
    precisions = ("fp32", "bf16") if native_bf16(device) else ("fp32",)
    where = cpu_name() if device.type == "cpu" else torch.cuda.get_device_name(device)
    print(f"agent benchmark on {where}; precisions {', '.join(precisions)}; {allocator()}", flush=True)
    used = resolve_precision("auto", device)  # what the -cpu presets' precision=auto picks here
    rows = []
    for name, updates in (("lift-single-front", args.paper_updates), ("lift-single-front-cpu", args.updates)):
        # eager at every precision, then compiled at the presets' precision: the old path beside the new one;
        # then, at the CPU size, the maths before the strides beside it (eager, against the eager row of its precision)
        arms = [(p, False, ()) for p in precisions] + ([] if args.no_compile else [(used, True, ())])
        for precision, compile, overrides in arms + ([(used, False, DREAMER_UPDATE)] if name.endswith("-cpu") else []):
            r = time_updates(name, precision, updates, compile=compile, overrides=overrides)
            rows.append((name, precision, compile, overrides, r))
            print(f"  measured {name} {row_label(precision, compile, overrides)}: {r['total']:.3f} s/update "
                  f"(first update {r['first']:.0f} s)", flush=True)
    print(f"\nDreamerV1 update, seconds (mean of {args.paper_updates} paper-size / {args.updates} CPU-size updates "
          f"after a warm-up; {where})")
    print("| size | batch | precision | world model | behaviour | total | vs fp32 eager | first update |\n"
          "|---|---|---|---|---|---|---|---|")
    for name, precision, compile, overrides, r in rows:
        base = next(x for n, p, c, o, x in rows if n == name and p == "fp32" and not c and not o)["total"]
        size = "paper" if not name.endswith("-cpu") else "cpu"
        label = row_label(precision, compile, overrides)
        print(f"| {size} | {r['batch']} | {label} | {r['model']:.3f} | {r['behavior']:.3f} | {r['total']:.3f} "
              f"| {base / r['total']:.2f}x | {r['first']:.1f} s |")
    for name, _, compile, overrides, r in rows:
        if not (compile or overrides):
            continue
        eager = next(x for n, p, c, o, x in rows if n == name and p == used and not c and not o)
        if compile:
            print(f"{name}: compiled {eager['total'] / r['total']:.2f}x the eager {used} update (world model "
                  f"{eager['model'] / r['model']:.2f}x, behaviour {eager['behavior'] / r['behavior']:.2f}x)")
        else:
            print(f"{name}: the eager {used} update {r['total'] / eager['total']:.2f}x faster than with "
                  f"{' '.join(overrides)}, the maths before (world model {r['model'] / eager['model']:.2f}x, "
                  f"behaviour {r['behavior'] / eager['behavior']:.2f}x)")
    print(work_table(rows, device, precisions), flush=True)
    agent_rate, random_rate = acting_rate(args.steps)
    print(f"\nActing (Lift, front 64x64, CPU-size actor, exploring): {agent_rate:.1f} env steps/s; random actions "
          f"{random_rate:.1f} env steps/s; the actor costs {random_rate / agent_rate - 1:+.0%} time")
    preset_compiles = preset("lift-single-front-cpu").agent.compile and not args.no_compile
    cpu_update = next(r["total"] for n, p, c, o, r in rows
                      if n == "lift-single-front-cpu" and p == used and c == preset_compiles and not o)
    p = cpu_run_projection(cpu_update, agent_rate)
    how = used + (", world model compiled" if preset_compiles else "")
    print(f"\nA {p['steps']:,}-step run of grid learn-cpu on this machine ({how}): {p['updates']:,} updates x "
          f"{cpu_update:.3f} s = {p['update_min']:.0f} min and {p['acting_min']:.0f} min of acting, "
          f"{p['update_min'] + p['acting_min']:.0f} min")
    fastest = min(r["total"] for n, _, _, o, r in rows if n == "lift-single-front" and not o)
    b = paper_grid_budget(fastest, agent_rate)
    print(f"\nPaper-size budget on this device: {b['updates']:,} updates x {fastest:.3f} s = {b['update_h']:.1f} h and "
          f"{b['acting_h']:.1f} h of acting per run; Figure 1 middle + right ({b['runs']} runs) "
          f"{b['grid_days']:.1f} days, plus synthesis (bench vi)")
