"""The HTML report renders in a real headless browser (Debian's chromium) and shows every figure."""

import base64
import io
import json
import re
import shutil
import subprocess

import imageio.v2 as imageio
import numpy as np

from tests.helpers import plant, viewimag


def test_report_renders_every_figure_in_headless_chromium(tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, "Debian's chromium is missing: scripts/setup.sh installs it"
    plant(tmp_path / "m", "fig1-middle-cpu", {"door-single-front-cpu": [[1, 2], [2, 3]],
                                                "door-vi-learn-3-cpu": [[2, 4], [3, 5]]})
    vi = tmp_path / "m" / "door-vi-learn-3-cpu" / "seed0"
    with open(vi / "metrics.jsonl", "a") as f:
        for step, frac in ((1000, [0.2, 0.5, 0.3]), (2000, [0.1, 0.8, 0.1])):
            f.write(json.dumps({"step": step, **{f"viewpoint/chosen/v3_0{i}": x for i, x in enumerate(frac)},
                                "viewpoint/policy_entropy": 1.0 - step / 4000}) + "\n")
    (vi / "choice_visibility.json").write_text(json.dumps({"steps": 10, "chosen_sees": 0.7, "oracle_sees": 0.9,
                                                           "uniform_sees": 0.3, "best_fixed_sees": 0.5}))
    (vi / "videos").mkdir()
    imageio.mimsave(vi / "videos" / "test-00002000.gif", [np.full((8, 16, 3), 40 * k, np.uint8) for k in range(4)])
    r = viewimag("report", "--runs", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    page = tmp_path / "m" / "report.html"
    dom = subprocess.run([chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                          "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120).stdout
    loaded = re.search(r'data-images="(\d+)/(\d+)"', dom)
    assert loaded, dom[:500]
    assert loaded.group(1) == loaded.group(2) == "3"  # Figure 1, the test video, the viewpoint statistics
    assert "door-vi-learn-3-cpu" in dom and "Viewpoint statistics" in dom
    assert "<td>door-vi-learn-3-cpu</td><td>70%</td><td>90%</td><td>30%</td><td>50%</td>" in dom  # the choices


def test_a_large_video_keeps_every_kth_frame_shown_k_times_as_long(tmp_path):
    from PIL import Image, ImageSequence

    from viewimag.analysis.report import _video_uri

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (32, 32, 3), np.uint8) for _ in range(10)]
    gif = tmp_path / "v.gif"
    imageio.mimsave(gif, frames, duration=100, loop=0)
    size = gif.stat().st_size
    assert _video_uri(gif, budget=size) == "data:image/gif;base64," + base64.b64encode(gif.read_bytes()).decode()
    uri = _video_uri(gif, budget=size // 3 + 1)  # k = 3: frames 0, 3, 6, 9
    with Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1]))) as im:
        kept = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
        assert im.info["duration"] == 300
    with Image.open(gif) as im:
        original = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    assert len(kept) == 4
    for a, b in zip(kept, original[::3], strict=True):
        np.testing.assert_array_equal(a, b)


def test_choice_phases_average_each_phase_of_training_episodes_and_skip_the_prefill():
    from viewimag.analysis.viewpoints import choice_phases, choices_figure

    def episode(step, frac, prefill=False):
        return {"step": step, "train/prefill": float(prefill),
                **{f"viewpoint/chosen/v{i}": x for i, x in enumerate(frac)}}

    metrics = [episode(100, [1 / 3] * 3, prefill=True), episode(200, [1 / 3] * 3, prefill=True),
               episode(300, [1.0, 0.0, 0.0]), episode(400, [0.5, 0.5, 0.0]), {"step": 400, "test/return": 1.0},
               episode(500, [0.0, 0.2, 0.8]), episode(600, [0.0, 0.0, 1.0]), episode(700, [0.0, 0.4, 0.6])]
    names, spans, shares = choice_phases(metrics, phases=2)
    assert names == ["v0", "v1", "v2"]
    assert spans == [(300, 500), (600, 700)]  # five training episodes: groups of three and two
    np.testing.assert_allclose(shares, [[0.5, 0.7 / 3, 0.8 / 3], [0.0, 0.2, 0.8]])
    np.testing.assert_allclose(shares.sum(1), 1.0)
    learned = metrics + [{"step": 700, "viewpoint/policy_entropy": 0.9, "viewpoint/agreement": 0.5}]
    fig = choices_figure(learned)
    heatmap, policy, agreement = fig.axes[0], fig.axes[1], fig.axes[3]  # axes[2]: the heatmap's colour bar
    # ten phases by default, more than the five training episodes: a row for each
    np.testing.assert_allclose(heatmap.images[0].get_array(), [[1, 0, 0], [0.5, 0.5, 0], [0, 0.2, 0.8], [0, 0, 1],
                                                              [0, 0.4, 0.6]])
    assert [line.get_ydata()[0] for line in agreement.lines] == [0.5, 1 / 3]  # the policy's, then chance's
    assert len(policy.lines) == 3  # π's entropy, the episodes' entropy and the uniform one
    import matplotlib.pyplot as plt

    plt.close(fig)
    assert len(choices_figure(metrics).axes) == 2  # no policy learns: the heatmap and its colour bar alone
    assert choice_phases(metrics[:2])[:2] == ([], [])
    assert choices_figure(metrics[:2]) is None  # prefill only: nothing chosen by the agent yet
