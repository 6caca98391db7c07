"""A run's logs: ``metrics.jsonl`` (one JSON object per line, with the environment step) and
TensorBoard scalars and images, both cut back to a checkpoint's position when a run resumes."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np


class RunLogger:
    def __init__(self, run_dir: Path, resume_step: int | None = None, key: str = "step",
                 resume_rows: int | None = None):
        """``resume_step``: the checkpoint's step, after which the rows logged go (None: a fresh run, whose
        leftovers all go); ``resume_rows``: the rows the file had at the checkpoint (``rows``), where several
        checkpoints share a step; ``key``: the name of the step in the rows (an agent's env step, a NeRF's
        iteration)."""
        from torch.utils.tensorboard import SummaryWriter

        self.path, self.key = run_dir / "metrics.jsonl", key
        if resume_step is None:
            self.path.unlink(missing_ok=True)
            self.rows = 0
        else:
            self.rows = keep_metrics_upto(self.path, key, resume_step, resume_rows)
        self._file = open(self.path, "a")
        # TensorBoard hides events at steps >= purge_step: those of the checkpoint's step stay
        self._tb = SummaryWriter(str(run_dir / "tb"), purge_step=0 if resume_step is None else resume_step + 1)

    def scalars(self, step: int, values: dict[str, float], group: str = "") -> None:
        """One row of metrics.jsonl; in TensorBoard each value under ``group/`` (its key without ``group_``)."""
        self._file.write(json.dumps({self.key: step, **values}) + "\n")
        self._file.flush()
        self.rows += 1
        for key, value in values.items():
            self._tb.add_scalar(f"{group}/{key.removeprefix(group + '_')}" if group else key, value, step)

    def image(self, step: int, tag: str, image: np.ndarray) -> None:
        """An (H, W, 3) uint8 picture."""
        self._tb.add_image(tag, image, step, dataformats="HWC")

    def read(self) -> list[dict]:
        self._file.flush()
        return read_metrics(self.path)

    def close(self) -> None:
        self._file.close()
        self._tb.close()


def read_metrics(path: str | Path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def keep_metrics_upto(path: Path, key: str, last: int, rows: int | None = None) -> int:
    """Drop the rows of ``path`` whose ``key`` exceeds ``last``, a checkpoint's position, and those past its
    first ``rows``: a resumed run logs them again. The file is replaced whole, so an interruption leaves
    either the old rows or the kept ones. Returns the rows kept."""
    if not path.exists():
        return 0
    kept = []
    for line in filter(str.strip, path.read_text().splitlines()):  # blank lines skipped, as read_metrics does
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # the last line, torn by the kill
            break
        if row[key] <= last:
            kept.append(row)
    kept = kept[:rows]
    part = path.with_suffix(".part")
    part.write_text("".join(json.dumps(row) + "\n" for row in kept))
    os.replace(part, path)
    return len(kept)


def provenance() -> dict:
    """The command, the code's commit (with '+dirty' for uncommitted changes), the CPU and the allocator, for
    results files."""
    import platform
    import subprocess
    import sys

    from viewimag.device import cpu_name
    from viewimag.run.process import allocator

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty=+dirty", "--abbrev=12"],
                                capture_output=True, text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": sys.argv, "commit": commit,
            "cpu": cpu_name(), "machine": platform.machine(), "allocator": allocator()}


def record_start(run_dir: Path, **extra) -> None:
    """A line of the run's ``provenance.jsonl`` for this start or resume: what made the run, and where."""
    with open(run_dir / "provenance.jsonl", "a") as f:
        f.write(json.dumps(provenance() | extra) + "\n")
