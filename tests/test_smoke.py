"""The device smoke check runs end to end on this machine's device (the CPU here), so that it cannot
rot before a GPU is lent: every step passes, and the table names each of them."""

import pytest

from tests.helpers import viewimag


@pytest.mark.slow
def test_smoke_check_passes_on_this_machine(tmp_path):
    r = viewimag("smoke", "--out", str(tmp_path / "smoke"), timeout=1800)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr
    table = (tmp_path / "smoke" / "smoke.md").read_text()
    for step in ("device", "NeRF: kill and resume", "NeRF: auto vs fp32", "NeRF: paper-gpu", "agent: paper size",
                 "bench vi", "vi-learn-3: kill, resume, CPU", "saliency"):
        assert f"| {step} | ok |" in table, table
    assert "FAILED" not in table
