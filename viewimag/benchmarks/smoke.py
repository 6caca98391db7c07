"""The device smoke check (``viewimag smoke``, ``make cuda-smoke``): every path a GPU node takes, at a
tiny size, in a few minutes, with a table at the end and a non-zero exit on any failure.

The runs that must survive a kill (a NeRF and a vi-learn-3 agent) are real ``viewimag`` commands in
subprocesses, killed with SIGKILL once they have checkpointed and resumed by the same command (the
agent once more on the CPU); the rest runs in this process. On a machine without a GPU the same
check runs on the CPU (a slow test keeps it from rotting before a GPU is lent).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from viewimag.device import native_bf16, resolve_device, resolve_precision
from viewimag.errors import UserError

# The tiny NeRF of the check (the tests' size), as train-nerf overrides.
TINY_NERF = ["batch_states=4", "rays_per_view=64", "log_every=5", "image_every=1000000", "eval_states=2",
             "model.latent_dim=64", "model.encoder_depth=8", "model.plane_res=16", "model.plane_channels=8",
             "model.hidden=32", "model.workspace_samples=16", "model.room_samples=16", "model.room_res=[48,56,28]"]


def viewimag(*args: str) -> list[str]:
    return [sys.executable, "-m", "viewimag.cli", *args]


def run(command: list[str], log: Path, timeout: float = 600) -> str:
    """Run a command to its end; its output (appended to ``log``), or a RuntimeError with its tail."""
    with open(log, "a") as f:
        f.write(f"$ {' '.join(command)}\n")
        f.flush()
        code = subprocess.run(command, stdout=f, stderr=subprocess.STDOUT, timeout=timeout).returncode
    text = log.read_text(errors="replace")
    if code:
        raise RuntimeError(f"exit {code}: " + " | ".join(text.strip().splitlines()[-3:]))
    return text


def kill_after(command: list[str], log: Path, ready: Callable[[], bool], timeout: float = 600) -> None:
    """Start a command and SIGKILL it once ``ready()`` holds (it has checkpointed)."""
    with open(log, "a") as f:
        f.write(f"$ {' '.join(command)}  (killed once it has checkpointed)\n")
        f.flush()
        proc = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        start = time.time()
        while not ready():
            if proc.poll() is not None:
                raise RuntimeError(f"finished (exit {proc.returncode}) before it could be killed; see {log}")
            if time.time() - start > timeout:
                proc.kill()
                raise RuntimeError(f"no checkpoint within {timeout:.0f} s; see {log}")
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _peak_mib(device: torch.device) -> str:
    if device.type != "cuda":
        return "-"
    return f"{torch.cuda.max_memory_allocated(device) / 2**20:.0f} MiB"


class Check:
    """The table: one row per step, what it measured, pass or fail."""

    def __init__(self, out: Path, log=print):
        self.out, self.rows, self.log = out, [], log

    def step(self, name: str, fn: Callable[[], str]) -> None:
        self.log(f"[smoke] {name} ...")
        start = time.time()
        try:
            detail, ok = fn(), True
        except Exception as e:  # noqa: BLE001  (every failure is a row of the table, not the end of the check)
            detail, ok = f"{type(e).__name__}: {e}", False
        self.rows.append((name, ok, time.time() - start, detail))
        self.log(f"[smoke] {name}: {'ok' if ok else 'FAILED'} ({time.time() - start:.1f} s) {detail}")

    def table(self) -> str:
        lines = ["| step | result | seconds | measured |", "|---|---|---|---|"]
        lines += [f"| {n} | {'ok' if ok else 'FAILED'} | {s:.1f} | {d.replace('|', '/')} |"
                  for n, ok, s, d in self.rows]
        return "\n".join(lines)

    @property
    def failed(self) -> int:
        return sum(not ok for _, ok, _, _ in self.rows)


def smoke(out: Path, device_name: str = "auto", log=print) -> Check:
    device = resolve_device(device_name, "--device")
    dev = str(device)
    out.mkdir(parents=True, exist_ok=True)
    check, logs = Check(out, log), out / "logs"
    logs.mkdir(exist_ok=True)
    data, held, nerf_dir, vi = out / "lift.h5", out / "lift_eval.h5", out / "nerf", out / "vi"

    def found() -> str:
        from viewimag.envs.tasks import EnvConfig, ViewEnv

        env = ViewEnv(EnvConfig(views="front"))
        try:
            env.reset(seed=0)
            gl = env.renderer.gl_renderer()
        finally:
            env.close()
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
        return (f"{dev} ({name}), torch {torch.__version__}, CUDA {torch.version.cuda or '-'}, bf16 units "
                f"{native_bf16(device)} (auto: {resolve_precision('auto', device)}); {gl}")

    def collect() -> str:
        env = ["--task", "Lift", "--views", "front,3,22", "--horizon", "20"]
        run(viewimag("collect", *env, "--episodes", "2", "--out", str(data), "--resume"), logs / "collect.log")
        run(viewimag("collect", *env, "--episodes", "1", "--seed", "1000", "--out", str(held), "--resume"),
            logs / "collect.log")
        return f"{data.name}: 2 episodes, {held.name}: 1, 26 views"

    def nerf_resume() -> str:
        cmd = viewimag("train-nerf", "--data", str(data), "--eval-data", str(held), "--out", str(nerf_dir),
                       "--resume", "iterations=20", "eval_every=10", "checkpoint_every=10", f"device={dev}",
                       *TINY_NERF)
        if not (nerf_dir / "nerf.pt").exists():
            kill_after(cmd, logs / "nerf.log", lambda: (nerf_dir / "checkpoint.pt").exists())
        text = run(cmd, logs / "nerf.log")
        if "resuming at iteration" not in text:
            raise RuntimeError("the second command did not resume")
        return "20 iterations with --eval-data, killed after the checkpoint at 10, resumed to the end"

    def precisions() -> str:
        from viewimag.envs.dataset import MultiViewDataset
        from viewimag.synthesis import make_synthesizer
        from viewimag.synthesis.base import Scene, SynthesisConfig

        ckpt = str(nerf_dir / "nerf.pt")
        with MultiViewDataset(held) as d:
            g, targets = d.group(0), [vp for vp in d.viewpoints if vp.name.startswith("v22_")]
            scene = Scene(torch.from_numpy(g["images"][:1, :1]), torch.from_numpy(g["c2w"][()][None, :1]).float(),
                          torch.from_numpy(g["intrinsics"][()][None, :1]).float(),
                          proprio=torch.from_numpy(g["proprio"][:1]))
        images = {}
        for precision in ("auto", "fp32"):
            synth = make_synthesizer(SynthesisConfig("nerf", ckpt, {"precision": precision}), device)
            synth.synthesize(scene, targets)  # warm-up: rays, kernels
            start = time.time()
            images[precision] = synth.synthesize(scene, targets).float().cpu()
            images[precision + "_s"] = time.time() - start
        diff = (images["auto"] - images["fp32"]).abs().mean().item()
        if diff >= 2.0:
            raise RuntimeError(f"auto and fp32 differ by {diff:.2f} grey levels on average (more than rounding)")
        return (f"22 views: auto {images['auto_s']:.3f} s, fp32 {images['fp32_s']:.3f} s, "
                f"mean |difference| {diff:.3f} grey levels")

    def paper_nerf() -> str:
        from viewimag.config import apply_overrides
        from viewimag.run.presets import nerf_preset
        from viewimag.run.train_nerf import train_nerf

        cfg = apply_overrides(nerf_preset("paper-gpu"), ["iterations=5", "batch_states=8", "log_every=5",
                                                    "image_every=1000000", "checkpoint_every=1000000", "eval_every=0",
                                                    f"device={dev}"])
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        start = time.time()
        train_nerf(str(data), str(out / "nerf-paper"), cfg, log=lambda line: None)
        return f"paper-gpu, 5 iterations: {5 / (time.time() - start):.2f} it/s (set-up included), " \
               f"peak {_peak_mib(device)}"

    def paper_agent() -> str:
        from viewimag.benchmarks.agent import time_updates

        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        r = time_updates("lift-single-front", "auto", 5, dev)
        return f"paper size {r['batch']}, auto precision: {1 / r['total']:.2f} updates/s " \
               f"(world model {r['model']:.3f} s, behaviour {r['behavior']:.3f} s), peak {_peak_mib(device)}"

    def bench_vi() -> str:
        env = None if device.type == "cuda" else dict(os.environ, CUDA_VISIBLE_DEVICES="")  # bench vi takes auto
        log_file = logs / "bench_vi.log"
        with open(log_file, "a") as f:
            code = subprocess.run(viewimag("bench", "vi", "--updates", "2", "--checkpoint", str(nerf_dir / "nerf.pt")),
                                  stdout=f, stderr=subprocess.STDOUT, env=env, timeout=600).returncode
        if code:
            raise RuntimeError(f"exit {code}; see {log_file}")
        row = next((line for line in log_file.read_text().splitlines() if line.startswith("| 22 |")), None)
        if row is None:
            raise RuntimeError(f"no N = 22 row in its table; see {log_file}")
        _, update, value, _, added = (c.strip() for c in row.strip("| ").split("|"))
        return f"N = 22: update {update} s, value learning {value} s ({added})"

    def agent_resume() -> str:
        base = ["train", "--preset", "lift-vi-learn-3-cpu", "--budget", "tiny", "--run", str(vi),
                f"synthesis.checkpoint={nerf_dir}/nerf.pt"]
        if not (vi / "done.json").exists():
            def trained() -> bool:  # a checkpoint written after the first updates
                metrics = vi / "metrics.jsonl"
                return metrics.exists() and "train/updates" in metrics.read_text() and (vi / "checkpoint.pt").exists()

            kill_after(viewimag(*base, "steps=160", f"agent.device={dev}"), logs / "vi.log", trained)
            text = run(viewimag(*base, "steps=160", f"agent.device={dev}"), logs / "vi.log")
            if "resumed" not in text.split("$ ")[-1]:
                raise RuntimeError(f"the second command did not resume on {dev}")
        text = run(viewimag(*base, "steps=240", "agent.device=cpu"), logs / "vi.log")
        if "resumed" not in text.split("$ ")[-1]:
            raise RuntimeError("the third command did not resume on the CPU")
        steps = json.loads((vi / "done.json").read_text())["env_steps"]
        return f"vi-learn-3: killed, resumed on {dev} to 160 steps, resumed on cpu to {steps}"

    def saliency() -> str:
        run(viewimag("saliency", "--run", str(vi), "--states", "2"), logs / "saliency.log")
        if not (vi / "saliency.png").exists():
            raise RuntimeError("no saliency.png")
        return f"{vi / 'saliency.png'}"

    for name, fn in (("device", found), ("collect", collect), ("NeRF: kill and resume", nerf_resume),
                     ("NeRF: auto vs fp32", precisions), ("NeRF: paper-gpu", paper_nerf),
                     ("agent: paper size", paper_agent), ("bench vi", bench_vi),
                     ("vi-learn-3: kill, resume, CPU", agent_resume), ("saliency", saliency)):
        check.step(name, fn)
    return check


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``viewimag smoke``'s options."""
    p.add_argument("--out", default="runs/smoke", help="working directory (data, runs, logs, smoke.md)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")


def main(args: argparse.Namespace) -> None:
    check = smoke(Path(args.out), args.device, log=lambda line: print(line, flush=True))
    table = check.table()
    print("\n" + table)
    (Path(args.out) / "smoke.md").write_text(table + "\n")
    if check.failed:
        raise UserError(f"{check.failed} of {len(check.rows)} smoke steps failed; logs in {Path(args.out) / 'logs'}")
