"""The memory report: RSS besides the replay per process of a run, from run directories written by hand
(numbers worked out below)."""

import json

import pytest

from tests.helpers import viewimag
from viewimag.analysis.memory import processes, report
from viewimag.errors import UserError


def _run(path, rows, starts):
    path.mkdir(parents=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (path / "provenance.jsonl").write_text("".join(json.dumps(s) + "\n" for s in starts))


def _mem(step, updates, rss, replay=None):
    row = {"step": step, "train/updates": updates, "system/rss_mb": rss}
    return row if replay is None else row | {"system/replay_mb": replay}


def test_memory_per_process_against_the_yardstick(tmp_path):
    sweep = tmp_path / "sweep"
    # the second process starts at row 4, at the env step of the first one's last row: only metrics_rows splits
    # it right
    _run(sweep / "lift-x-cpu" / "seed0",
         [{"step": 1000, "train/return": 3.0}, _mem(1000, 100, 1100, 100), _mem(1000, 300, 1150, 100),
          _mem(2000, 400, 1300, 150), _mem(2000, 400, 900, 150), _mem(3000, 500, 960, 200)],
         [{"env_steps": 0, "updates": 0, "metrics_rows": 0, "commit": "0123456789ab", "cpu": "AMD EPYC (AVX2)",
           "precision": "fp32"},
          {"env_steps": 2000, "updates": 400, "metrics_rows": 4, "cpu": "Intel Xeon (AMX)", "precision": "bf16"}])
    # a run from before metrics_rows was recorded: split at the first row past the start's env step
    _run(sweep / "lift-x-cpu" / "seed1", [_mem(1000, 300, 1000), _mem(2000, 400, 1040), _mem(3000, 500, 800)],
         [{"env_steps": 0}, {"env_steps": 2000}])
    _run(sweep / "lift-x-cpu" / "seed2", [{"step": 1000, "train/return": 3.0}], [{"env_steps": 0}])
    assert [[r["train/updates"] for r in p] for _, p in processes(sweep / "lift-x-cpu" / "seed0")] == [
        [100, 300, 400], [400, 500]]
    md, png = report([sweep], tmp_path / "out")
    text = md.read_text()
    # seed0: 1150 - 100 = 1050 after 300 updates, 1300 - 150 = 1150 last: +9.5%; then 750 -> 760: +1.3%
    assert ("| sweep/lift-x-cpu/seed0 | 1 of 2 | 0123456 | AMD EPYC (AVX2), fp32 | 300 → 400 | 1,050 → 1,150 "
            "| 1,150 | +9.5% | no |") in text
    assert ("| sweep/lift-x-cpu/seed0 | 2 of 2 | ? | Intel Xeon (AMX), bf16 | 400 → 500 | 750 → 760 | 760 "
            "| +1.3% | yes |") in text
    assert ("| sweep/lift-x-cpu/seed1 | 1 of 2 | ? | ? | 300 → 400 | 1,000 → 1,040 (raw RSS: no replay logged) "
            "| 1,040 | +4.0% | yes |") in text
    assert "| sweep/lift-x-cpu/seed1 | 2 of 2 | ? | ? | 500 → 500 | 800 → 800" in text
    assert "No memory logged (runs from before `system/rss_mb`): sweep/lift-x-cpu/seed2." in text
    assert png.stat().st_size > 10_000


def test_memory_of_runs_that_logged_none_is_one_line_and_writes_nothing(tmp_path):
    _run(tmp_path / "old", [{"step": 1000, "train/return": 3.0}], [{"env_steps": 0}])
    r = viewimag("memory", "--runs", str(tmp_path / "old"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "no memory in the metrics.jsonl" in r.stderr
    assert not (tmp_path / "out").exists()
    with pytest.raises(UserError, match="neither a training run"):
        report([tmp_path / "nothing"], tmp_path / "out")
