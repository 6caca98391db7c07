"""What several test modules share: the command line in a subprocess, the tiny budget's settings, a kill-and-resume
check, planted sweep results and a small agent."""

import json
import os
import signal
import subprocess
import sys
import time

import torch

from viewimag.agent.dreamer import AgentConfig, Dreamer
from viewimag.agent.viewpoint import ViewpointConfig
from viewimag.agent.world_model import WorldModelConfig
from viewimag.run.presets import TINY_BUDGET

# The tiny budget (viewimag/run/presets.py) as train overrides, in fp32 on the CPU: bit-exact resumes.
TINY = [f"{k}={v}" for k, v in TINY_BUDGET.items()] + ["agent.precision=fp32", "agent.device=cpu"]
STEPS = 280  # 7 episodes of 20 agent steps (40 control steps)


def viewimag(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "viewimag.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def metrics(run):
    """A run's metrics without what differs between processes: wall times and memory."""
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in m.items() if not k.startswith(("time/", "system/"))} for m in lines]


def kill_then_resume(args, run, reference=None):
    """Start ``viewimag args``, SIGKILL it mid-run, repeat the command: it must finish, and end as
    ``reference`` when one is given."""
    cmd = [sys.executable, "-m", "viewimag.cli", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline:  # kill it once it has trained and checkpointed, mid-run
        if (run / "checkpoint.pt").exists() and len(list((run / "episodes").glob("*.npz"))) >= 4:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    r = viewimag(*args, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "resumed" in r.stdout
    a = torch.load(run / "checkpoint.pt", weights_only=False)
    assert f"steps={a['counters']['env_steps']}" in args
    if reference is None:
        return
    assert metrics(run) == metrics(reference)
    b = torch.load(reference / "checkpoint.pt", weights_only=False)
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    assert a["optim"].keys() == b["optim"].keys()


def plant(out, grid, curves):
    """curves: {preset: [returns per seed]} at test steps 1000, 2000, ..."""
    out.mkdir(parents=True)
    (out / "sweep.json").write_text(json.dumps({"grid": grid, "presets": list(curves)}))
    for name, seeds in curves.items():
        for s, returns in enumerate(seeds):
            run = out / name / f"seed{s}"
            run.mkdir(parents=True)
            lines = [{"step": 1000 * (i + 1), "test/return": r, "test/success": float(r > 50)}
                     for i, r in enumerate(returns)]
            lines.insert(1, {"step": 1500, "train/return": -99.0})  # ignored: not a test
            (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))


def small_agent(mode="learn", candidates=5, proprio_dim=0):
    cfg = AgentConfig(model=WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16),
                      viewpoint=ViewpointConfig(mode=mode, units=32), device="cpu", proprio=proprio_dim > 0)
    cfg.behavior.units, cfg.behavior.layers, cfg.behavior.actor_layers = 16, 2, 2
    torch.manual_seed(0)
    return Dreamer(2, 7, cfg, candidates, proprio_dim)
