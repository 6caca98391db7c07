"""Seconds per `-cpu` update (lift-single-front-cpu, fp32, one thread) of an older checkout beside this one,
alternating processes round by round so that load on a shared machine hits every arm alike; prints a table of
medians and each arm's speed-up over the older code.

    git worktree add /tmp/old d417206   # the code issue 41 measured
    OMP_NUM_THREADS=1 python scripts/update_probe.py --old /tmp/old --rounds 3 --updates 5

Arms: the old checkout's update (eager, its own preset); this checkout's with the maths before the `-cpu` presets'
strides (`DREAMER_UPDATE` of `viewimag bench agent`), eager and compiled; and the preset's own update, eager and
compiled. Every process gets `train`'s glibc settings, set here, so that the old code runs under the same allocator.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from viewimag.run.process import _GLIBC_TRAINING

HERE = Path(__file__).resolve().parent.parent
ARMS = ("old", "strides-1", "strides-1-compiled", "eager", "compiled")

CHILD = """
import ctypes, inspect, json, sys
import torch
torch.set_num_threads(1)
libc = ctypes.CDLL("libc.so.6")  # train's settings, passed from this checkout (the old code may lack them)
assert all(libc.mallopt(p, v) == 1 for p, v in json.loads(sys.argv[3]))
from viewimag.benchmarks import agent as bench
arm, updates = sys.argv[1], int(sys.argv[2])
kw = {"overrides": bench.DREAMER_UPDATE} if arm.startswith("strides-1") else {}
if "compile" in inspect.signature(bench.time_updates).parameters:
    kw["compile"] = arm.endswith("compiled")
print(json.dumps(bench.time_updates("lift-single-front-cpu", "fp32", updates, **kw)))
"""


def time_arm(arm: str, tree: Path, updates: int) -> dict:
    env = os.environ | {"PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    glibc = json.dumps(_GLIBC_TRAINING)
    out = subprocess.run([sys.executable, "-c", CHILD, arm, str(updates), glibc], env=env, cwd=tree, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old", type=Path, required=True, help="a checkout of the older code (git worktree)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=5, help="timed updates per process, after one warm-up")
    parser.add_argument("--out", type=Path, help="also write every process's timings here (JSON lines)")
    args = parser.parse_args()
    if not (args.old / "viewimag").is_dir():
        sys.exit(f"update_probe: {args.old} holds no viewimag checkout")
    rows = []
    for round_ in range(1, args.rounds + 1):
        for arm in ARMS:
            r = time_arm(arm, args.old if arm == "old" else HERE, args.updates) | {"arm": arm, "round": round_}
            rows.append(r)
            print(f"round {round_} {arm}: {r['total']:.3f} s/update (world model {r['model']:.3f}, behaviour "
                  f"{r['behavior']:.3f})", flush=True)
            if args.out:
                with args.out.open("a") as f:
                    f.write(json.dumps(r) + "\n")
    med = {arm: {k: statistics.median(r[k] for r in rows if r["arm"] == arm) for k in ("model", "behavior", "total")}
           for arm in ARMS}
    print("\n| arm | world model (s) | behaviour (s) | total (s) | vs old | vs old, per round |")
    print("|---|---|---|---|---|---|")
    for arm in ARMS:
        per_round = [o["total"] / r["total"] for o, r in zip((r for r in rows if r["arm"] == "old"),
                                                             (r for r in rows if r["arm"] == arm), strict=True)]
        m = med[arm]
        print(f"| {arm} | {m['model']:.3f} | {m['behavior']:.3f} | {m['total']:.3f} | "
              f"{med['old']['total'] / m['total']:.2f}x | {', '.join(f'{x:.2f}' for x in per_round)} |")


if __name__ == "__main__":
    main()
