"""The training loop end to end on Lift, at a tiny size: it trains, tests, checkpoints, and a run
killed with SIGKILL resumes to exactly the same result as one never interrupted."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.helpers import STEPS, TINY, kill_then_resume, metrics, viewimag
from viewimag.config import apply_overrides
from viewimag.errors import UserError
from viewimag.run.presets import preset


def _train_args(run, *extra):
    return ["train", "--preset", "lift-single-front-cpu", "--run", str(run), f"steps={STEPS}", *TINY, *extra]


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("train") / "straight"
    r = viewimag(*_train_args(run), timeout=600)
    assert r.returncode == 0, r.stderr
    return run


def test_run_trains_tests_and_writes_its_artifacts(straight_run):
    run = straight_run
    for name in ("config.yaml", "checkpoint.pt", "metrics.jsonl", "returns.png", "provenance.jsonl"):
        assert (run / name).is_file(), name
    started = json.loads((run / "provenance.jsonl").read_text().splitlines()[0])
    assert started["argv"][1:3] == ["train", "--preset"] and started["commit"] and started["env_steps"] == 0
    if hasattr(__import__("ctypes").CDLL(None), "mallopt"):
        assert started["allocator"] == "glibc, tuned for training"
    assert json.loads((run / "done.json").read_text())["wall_min"] > 0
    assert (run / "config.yaml").read_text().startswith("# ran on cpu in fp32\n")  # as asked by TINY
    assert len(list((run / "episodes").glob("episode-*.npz"))) == 7
    assert sorted(p.name for p in (run / "videos").iterdir()) == ["test-00000080.gif", "test-00000160.gif",
                                                                  "test-00000240.gif"]
    assert list((run / "tb").glob("events.out.tfevents.*"))
    logged = metrics(run)
    assert sum("test/return" in m for m in logged) == 3
    trained = [m for m in logged if "model/loss" in m]
    # 2 world-model warm-up updates and pretraining after the prefill, then 2 updates per 40 env steps
    assert [m["train/updates"] for m in trained] == [2, 4, 6, 8, 10, 12, 14]
    assert "behavior/actor_loss" not in trained[0] and "behavior/actor_loss" in trained[1]
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["counters"]["env_steps"] == STEPS and state["counters"]["updates"] == 14
    # the replay's memory beside the process's: the bytes of the episodes' arrays as the files hold them
    logged = [m for m in (json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines())
              if "system/replay_mb" in m]
    on_disk = sum(a.nbytes for f in sorted((run / "episodes").glob("episode-*.npz")) for a in np.load(f).values())
    assert logged[-1]["system/replay_mb"] == pytest.approx(on_disk / 2 ** 20)
    assert 0 < logged[0]["system/replay_mb"] < logged[-1]["system/replay_mb"] < logged[-1]["system/rss_mb"]


def test_sigkill_then_same_command_resumes_to_the_same_result(straight_run, tmp_path):
    kill_then_resume(_train_args(tmp_path / "killed"), tmp_path / "killed", straight_run)


def test_eval_reports_return_and_success(straight_run, tmp_path):
    from viewimag.run.figures import eval_baselines

    out = tmp_path / "eval.json"
    r = viewimag("eval", "--run", str(straight_run), "--episodes", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert len(result["returns"]) == 2 and result["env_steps"] == STEPS
    assert result["return_mean"] == pytest.approx(sum(result["returns"]) / 2)
    # the random policy on the same environment and episodes: the baseline the agent must beat
    baseline = [straight_run / "eval-random.json", tmp_path / "random.json"]
    (straight_run / "returns.png").unlink()
    for path in baseline:
        out_args = [] if path.parent == straight_run else ["--out", str(path)]
        r = viewimag("eval", "--run", str(straight_run), "--episodes", "2", "--policy", "random", *out_args)
        assert r.returncode == 0, r.stderr
    assert (straight_run / "returns.png").exists()  # redrawn with the baseline (by default only)
    assert list(eval_baselines(straight_run).values()) == [json.loads(baseline[0].read_text())["return_mean"]]
    first, again = (json.loads(p.read_text()) for p in baseline)
    assert first["policy"] == "random" and first["returns"] == again["returns"]  # the same seeded episodes
    assert first["returns"] != result["returns"]
    r = viewimag("eval", "--run", str(straight_run), "--policy", "greedy", "--out", str(tmp_path / "x.json"))
    assert r.returncode == 2 and "unknown policy 'greedy'; valid: agent, random, zero, expert, mixed" in r.stderr


def test_an_exported_policy_acts_as_its_run_in_a_few_files_and_cannot_be_trained_on(straight_run, tmp_path):
    from viewimag.run.checkpoint import TRAINING_ONLY, load_checkpoint

    policy = tmp_path / "policy"
    r = viewimag("export", "--run", str(straight_run), "--out", str(policy))
    assert r.returncode == 0, r.stderr
    full, small = (load_checkpoint(d / "checkpoint.pt") for d in (straight_run, policy))
    assert set(small["agent"]) == {k for k in full["agent"] if not k.startswith(TRAINING_ONLY)} < set(full["agent"])
    assert (policy / "checkpoint.pt").stat().st_size < (straight_run / "checkpoint.pt").stat().st_size / 2
    results = []
    for run in (straight_run, policy):  # the same greedy actions: the same returns, episode by episode
        out = tmp_path / f"{run.name}.json"
        r = viewimag("eval", "--run", str(run), "--episodes", "2", "--out", str(out),
                     "--video", str(tmp_path / "v.gif"))
        assert r.returncode == 0, r.stderr
        results.append(json.loads(out.read_text()))
    assert results[0]["returns"] == results[1]["returns"] and results[1]["env_steps"] == STEPS
    assert (tmp_path / "v.gif").stat().st_size > 0 and (tmp_path / "v.png").stat().st_size > 0
    r = viewimag(*_train_args(policy, "steps=400"))
    assert r.returncode == 2 and "an exported policy (viewimag export), which acts but cannot be trained on" in r.stderr


@pytest.mark.parametrize("extra,says", [
    (["agent.model.depth=3"], "unknown config key 'agent.model.depth'"),
    (["batch_size=many"], "batch_size=many: expected a value of type int"),
    (["agent.precision=fp8"], "agent.precision=fp8: expected auto, fp32, bf16"),
    (["batch_length=100"], "batch_length=100 is longer than an episode (21 steps)"),
    (["model_warmup=-1"], "model_warmup=-1: must be >= 0"),
    (["agent.viewpoint.explore=1.5"], "agent.viewpoint.explore=1.5: a probability, in [0, 1]"),
    (["agent.viewpoint.explore=0.1", "agent.viewpoint.sample_train=false"],
     "agent.viewpoint.explore=0.1 mixes into sampled choices: it needs agent.viewpoint.sample_train=true"),
])
def test_bad_train_input(tmp_path, extra, says):
    r = viewimag(*_train_args(tmp_path / "run", *extra))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and says in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


def test_an_override_sets_one_entry_of_a_free_form_options_dict():
    cfg = apply_overrides(preset("liftoccluded-vi-learn-22-cpu"),
                          ["synthesis.options.samples=48", "synthesis.options.precision=fp32"])
    assert cfg.synthesis.options == {"samples": 48, "precision": "fp32"}
    assert preset("liftoccluded-vi-learn-22-cpu").synthesis.options == {}  # not shared between configs
    with pytest.raises(UserError, match="unknown config key 'synthesis.option.samples'"):
        apply_overrides(preset("liftoccluded-vi-learn-22-cpu"), ["synthesis.option.samples=48"])


def test_unknown_preset(tmp_path):
    r = viewimag("train", "--preset", "lift-quad-view", "--run", str(tmp_path / "run"))
    assert r.returncode == 2 and "unknown preset 'lift-quad-view'; valid: lift-single-front" in r.stderr


def test_resume_with_another_config_or_a_corrupt_checkpoint_is_refused(straight_run, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(straight_run, run)
    r = viewimag(*_train_args(run, "agent.model.lr=0.001", "seed=3"))
    assert r.returncode == 2 and "agent.model.lr (run: 0.0006, now: 0.001)" in r.stderr and "seed (run: 0" in r.stderr
    (run / "checkpoint.pt").write_bytes(b"not a checkpoint")
    r = viewimag(*_train_args(run, f"steps={STEPS + 40}"))
    assert r.returncode == 2 and f"{run / 'checkpoint.pt'}: corrupt or unreadable checkpoint" in r.stderr
    assert len(list((run / "episodes").glob("*.npz"))) == 7  # nothing was reset


def test_a_run_resumes_when_its_config_lacks_keys_added_since_at_their_defaults(tmp_path):
    import yaml

    from viewimag.errors import UserError
    from viewimag.run.checkpoint import check_resumable
    from viewimag.run.presets import preset

    cfg = preset("lift-single-front-cpu")
    saved = dataclasses.asdict(cfg)
    del saved["agent"]["viewpoint"], saved["synthesis"]  # a run started before these existed
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(saved))
    check_resumable(tmp_path, cfg)
    cfg.agent.viewpoint.mode = "random"
    with pytest.raises(UserError, match="agent.viewpoint.mode"):
        check_resumable(tmp_path, cfg)


def test_training_warns_when_the_critic_exceeds_the_imagined_reward_bound(tmp_path):
    from viewimag.run.checkpoint import Counters
    from viewimag.run.replay import EpisodeReplay
    from viewimag.run.train import Run

    class Logger:
        def scalars(self, step, values):
            self.values = values

    lines = []
    run = Run.__new__(Run)  # the training phase alone, with updates that report given metrics
    run.counters, run.logger, run.log, run.probe = Counters(), Logger(), lines.append, None
    run.replay = EpisodeReplay(tmp_path)
    run.batches = lambda updates: [None] * updates
    for value_max, warned in ((50.0, False), (120.0, True)):
        lines.clear()
        run.update = lambda drawn, behavior, v=value_max: {"behavior/value_max": v, "behavior/value_bound": 78.0}
        run.train_phase(4)
        assert any("exceeds 78.0" in line for line in lines) == warned, lines
        assert run.logger.values["behavior/value_max"] == value_max and run.logger.values["train/updates"] > 0
    # a metric reported by some updates only (value learning, on updates whose batch holds pool states) is
    # averaged over those updates
    reports = iter([{"viewpoint/value_loss": 2.0}, {}, {"viewpoint/value_loss": 4.0}, {}])
    run.update = lambda drawn, behavior: next(reports)
    run.train_phase(4)
    assert run.logger.values["viewpoint/value_loss"] == 3.0


@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_a_phase_draws_its_batches_in_order_and_none_past_its_end(device):
    """On a GPU the next batch is drawn while the update before it runs (a thread); either way a phase
    draws exactly its updates' batches from the batch stream, in order, so that a checkpoint after the
    phase leaves no batch half-drawn."""
    from types import SimpleNamespace

    import numpy as np

    from viewimag.run.train import Run

    run = Run.__new__(Run)
    run.agent = SimpleNamespace(device=torch.device(device))
    run.batch_rng = np.random.default_rng(5)
    run.draw = lambda: run.batch_rng.integers(1 << 30)  # stands in for sampling a batch
    got = list(run.batches(6))
    reference = np.random.default_rng(5)
    assert got == [reference.integers(1 << 30) for _ in range(6)]
    assert run.batch_rng.bit_generator.state == reference.bit_generator.state  # nothing drawn ahead


@pytest.mark.parametrize("preset, extra", [
    ("lift-single-front-cpu", []),
    ("lift-vi-learn-3-cpu", ["synthesis.name=oracle", "agent.viewpoint.pool_stride=3",
                             "agent.viewpoint.value_states=8", "agent.viewpoint.units=16"]),
])
def test_memory_stays_flat_over_many_updates(tmp_path, preset, extra):
    """RSS after 330 updates within 5% of RSS after 30 (training phases on the prefill of a tiny run): a
    tensor kept alive per update (a batch, a graph) would grow it by more."""
    from viewimag.config import apply_overrides
    from viewimag.run.presets import preset as named
    from viewimag.run.process import rss_mb
    from viewimag.run.train import Run

    cfg = apply_overrides(named(preset), ["steps=80", *TINY, *extra])
    run = Run(tmp_path / "run", cfg, log=lambda *_: None)
    try:
        run.train()  # the prefill, warm-up and first updates
        run.train_phase(30)
        early = rss_mb()
        run.train_phase(300)
        assert rss_mb() <= 1.05 * early, (early, rss_mb())
    finally:
        run.close()


@pytest.mark.skipif(not hasattr(__import__("ctypes").CDLL(None), "malloc_trim"), reason="glibc only")
def test_freed_memory_that_glibc_keeps_is_released_before_memory_is_logged():
    """The step of RSS where behaviour learning starts is glibc keeping the pages of a freed transient peak:
    190 MB of 64 KiB blocks (glibc's heap, below its mmap threshold) freed under a block still held stay
    resident until released."""
    from viewimag.run.process import release_freed_memory, rss_mb

    blocks = [torch.ones(16 * 1024) for _ in range(3000)]
    held = torch.ones(16)  # above the blocks on the heap: the heap's top cannot shrink past it
    before = rss_mb()
    del blocks
    kept = rss_mb()
    release_freed_memory()
    assert kept - rss_mb() > 0.5 * 190, (before, kept, rss_mb())
    del held


FAULTS_PER_UPDATE = """
import resource, statistics, sys
from viewimag.run.process import tune_glibc_for_training
print(sys.argv[1] == "tuned" and tune_glibc_for_training())
import torch
from viewimag.agent.dreamer import Dreamer
from viewimag.benchmarks.agent import random_batch
from viewimag.config import apply_overrides
from viewimag.run.presets import preset
torch.set_num_threads(1)
cfg = apply_overrides(preset("lift-single-front-cpu"), ["agent.precision=fp32", "agent.compile=false",
    "agent.model.cnn_depth=8", "agent.model.deter=32", "agent.model.hidden=32", "agent.behavior.units=32",
    "agent.model.reward_units=32"])
agent = Dreamer(1, 7, cfg.agent)
batch = agent.to_device(random_batch(8, 16, 1, 7))
agent.update(batch)
faults = []
for _ in range(10):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    agent.update(batch)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(statistics.median(faults))
"""


def faults_in_fresh_process(script: str, mode: str) -> tuple[str, float]:
    """(whether glibc took every setting, minor faults) printed by a fault-counting script run in a fresh process,
    as `viewimag train` starts, with glibc at its defaults or tuned (``mode``)."""
    out = subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, check=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}).stdout.split()
    return out[0], float(out[1])


@pytest.mark.skipif(not hasattr(__import__("ctypes").CDLL(None), "mallopt"), reason="glibc only")
def test_glibc_tuned_for_training_reuses_an_update_s_memory_instead_of_faulting_it_in_anew():
    """Each in a fresh process, as `viewimag train` starts: minor page faults per update of a small agent
    under glibc's defaults (memory mapped, unmapped and trimmed every update) and tuned."""
    (applied_default, default), (applied, tuned) = (faults_in_fresh_process(FAULTS_PER_UPDATE, mode)
                                                    for mode in ("default", "tuned"))
    assert (applied_default, applied) == ("False", "True")  # glibc accepted every setting
    assert tuned * 10 < default, (default, tuned)


BIG_BLOCK_FAULTS = """
import resource, statistics, sys
from viewimag.run.process import tune_glibc_for_training
print(sys.argv[1] == "tuned" and tune_glibc_for_training())
import torch
faults = []
for _ in range(30):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(16 * 2**20)  # 64 MiB, above the largest mmap threshold glibc accepts (32 MiB), freed at once
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(max(faults[-10:]))
"""


@pytest.mark.skipif(not hasattr(__import__("ctypes").CDLL(None), "mallopt"), reason="glibc only")
def test_glibc_tuned_for_training_reuses_blocks_above_any_mmap_threshold():
    """A two-view update's largest tensors exceed 32 MiB: under glibc's defaults each is mapped afresh and
    faulted in page by page (16,384 pages of 4 KiB); tuned, the heap's freed blocks are reused once they
    have coalesced. Until then each aligned allocation is a little larger than the freed block beside it and
    extends the heap (seen: the first 7 to 9 of them), so only the last 10 of 30 count."""
    (_, default), (applied, tuned) = (faults_in_fresh_process(BIG_BLOCK_FAULTS, mode) for mode in ("default", "tuned"))
    assert applied == "True"
    assert default > 0.9 * 16 * 2**20 * 4 / 4096, default  # every page of the block, every time
    assert tuned < 100, tuned


def test_a_run_directory_takes_one_trainer_at_a_time(tmp_path):
    import os

    from viewimag.run.checkpoint import lock_run

    held = lock_run(tmp_path)
    with pytest.raises(UserError, match=f"another viewimag train is running in this directory \\(pid {os.getpid()}\\)"):
        lock_run(tmp_path)
    held.close()  # the process ends: its lock goes with it
    lock_run(tmp_path).close()


def test_a_run_holds_its_directory_until_closed_and_a_failed_open_lets_go(tmp_path):
    from viewimag.config import apply_overrides
    from viewimag.run.checkpoint import lock_run
    from viewimag.run.presets import preset as named
    from viewimag.run.train import Run

    cfg = apply_overrides(named("lift-single-front-cpu"), ["steps=80", *TINY])
    run = Run(tmp_path / "run", cfg, log=lambda *_: None)
    with pytest.raises(UserError, match="another viewimag train is running"):
        Run(tmp_path / "run", cfg, log=lambda *_: None)
    run.close()
    lock_run(tmp_path / "run").close()
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="corrupt or unreadable checkpoint"):
        Run(tmp_path / "bad", cfg, log=lambda *_: None)
    lock_run(tmp_path / "bad").close()  # the failed Run did not keep the lock


def test_a_run_stopped_in_its_warm_up_resumes_from_its_last_chunk_to_the_same_result(tmp_path, monkeypatch):
    """Stopped first inside the world-model warm-up, then in the first test after it (once the pretraining's
    metrics are logged at the warm-up's env step): each resume starts from the last warm-up checkpoint, logs
    no row twice, and the run ends as one never stopped."""
    import viewimag.run.train as train_module

    monkeypatch.setattr(train_module, "WARMUP_CHUNK", 2)
    cfg = apply_overrides(preset("lift-single-front-cpu"), ["steps=160", *TINY, "model_warmup=5"])
    train_module.train(tmp_path / "straight", cfg, log=lambda *_: None)
    update, test_phase = train_module.Run.update, train_module.Run.test_phase
    calls = []

    def stop_at_the_fifth_update(self, drawn, behavior=True):
        calls.append(behavior)
        if len(calls) == 5:  # the third chunk's first update: chunks of 2 and 2 are checkpointed
            raise KeyboardInterrupt
        return update(self, drawn, behavior)

    def stop_in_the_test(self):
        raise KeyboardInterrupt

    run = tmp_path / "stopped"
    rows_at_stop = []
    for stop, updates_at_stop in ((stop_at_the_fifth_update, 4), (stop_in_the_test, 5)):
        monkeypatch.setattr(train_module.Run, "update" if stop is stop_at_the_fifth_update else "test_phase", stop)
        with pytest.raises(KeyboardInterrupt):
            train_module.train(run, cfg, log=lambda *_: None)
        monkeypatch.setattr(train_module.Run, "update", update)
        monkeypatch.setattr(train_module.Run, "test_phase", test_phase)
        state = torch.load(run / "checkpoint.pt", weights_only=False)
        assert (state["counters"]["updates"], state["counters"]["trained_until"]) == (updates_at_stop, -1)
        assert not calls[-1]  # stopped in a world-model-only update, or after them all
        rows_at_stop.append(state["metrics_rows"])
    assert len(metrics(run)) > state["metrics_rows"]  # the pretraining's row, logged after the checkpoint
    said = []
    train_module.train(run, cfg, log=said.append)
    assert "resumed" in said[0] and "5 updates" in said[0]
    # each start says where its process's rows begin (the memory report splits by them)
    starts = [json.loads(line) for line in (run / "provenance.jsonl").read_text().splitlines()]
    assert [(s["updates"], s["metrics_rows"]) for s in starts] == [(0, 0), (4, rows_at_stop[0]), (5, rows_at_stop[1])]
    assert metrics(run) == metrics(tmp_path / "straight")
    a, b = (torch.load(r / "checkpoint.pt", weights_only=False) for r in (run, tmp_path / "straight"))
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    assert a["counters"] == b["counters"]


def test_snapshots_keep_the_agent_of_every_test_and_eval_opens_one(tmp_path):
    """With snapshots=true each test keeps the agent's weights; the last (taken at the run's last step, after its
    last updates) is the final checkpoint's agent, and ``load_run(run, snapshot)`` reads one back."""
    import viewimag.run.train as train_module
    from viewimag.run.checkpoint import load_run, snapshots
    from viewimag.run.evaluate import evaluate

    cfg = apply_overrides(preset("lift-single-front-cpu"), ["steps=160", *TINY, "snapshots=true"])
    run = train_module.train(tmp_path / "run", cfg, log=lambda *_: None)
    assert snapshots(run) == [80, 160]
    final = torch.load(run / "checkpoint.pt", weights_only=False)["agent"]
    _, snap = load_run(run, 160)
    assert snap["counters"]["env_steps"] == 160 and snap.keys() >= {"config", "agent"}
    assert all(torch.equal(final[k], snap["agent"][k]) for k in final)
    _, early = load_run(run, 80)
    assert not all(torch.equal(final[k], early["agent"][k]) for k in final)
    with pytest.raises(UserError, match="no snapshot at env step 40; kept: 80, 160"):
        load_run(run, 40)
    result = evaluate(run, 1, log=lambda *_: None, snapshot=80)
    assert result["env_steps"] == 80


def test_the_prefill_episodes_are_the_replay_s_first_until_the_prefill_s_steps(tmp_path):
    import viewimag.run.train as train_module

    cfg = apply_overrides(preset("lift-single-front-cpu"), ["steps=200", *TINY, "prefill=100", "prefill_share=0.5"])
    train_module.train(tmp_path / "run", cfg, log=lambda *_: None)
    run = train_module.Run(tmp_path / "run", cfg, log=lambda *_: None)
    try:
        # episodes of 40 control steps: 40, 80 < 100 <= 120: the prefill is the first three
        assert len(run.replay) == 5 and run.prefill_episodes() == 3
        sample, _ = run.draw()
        assert set(sample["_episode"][2:]) <= {0, 1, 2}  # batch_size 4: the last 2 rows from the prefill
    finally:
        run.close()
    with pytest.raises(UserError, match=r"prefill_share=1.0: a share of the batch, in \[0, 1\)"):
        apply_overrides(preset("lift-single-front-cpu"), ["prefill_share=1.0"]).validate()


def test_executed_actions_are_what_the_replay_stores(tmp_path, monkeypatch):
    """replay_action=executed: the replay holds the env's executed actions (its info), the actor's raw ones
    otherwise, in prefill and exploring episodes alike."""
    import viewimag.run.train as train_module
    from viewimag.envs.tasks import ViewEnv

    step, seen = ViewEnv.step, {"raw": [], "executed": []}

    def recording(self, action, render=True):
        out = step(self, action, render)
        seen["raw"].append(np.clip(action, -1, 1).astype(np.float32))
        seen["executed"].append(out[-1]["executed"])
        return out

    monkeypatch.setattr(ViewEnv, "step", recording)
    monkeypatch.setattr(train_module.Run, "test_phase", lambda self: None)  # the replay's episodes only
    for kind in ("executed", "raw"):
        seen = {"raw": [], "executed": []}
        cfg = apply_overrides(preset("lift-single-front-cpu"), ["steps=120", *TINY, f"replay_action={kind}"])
        train_module.train(tmp_path / kind, cfg, log=lambda *_: None)
        files = sorted((tmp_path / kind / "episodes").glob("*.npz"))
        stored = np.concatenate([np.load(p)["action"][1:] for p in files])
        np.testing.assert_array_equal(stored, np.stack(seen[kind]))
        blocked = np.concatenate([np.load(p)["blocked"][1:] for p in files])
        assert blocked.any()  # the prefill hits the box's faces: there the two kinds differ
        assert not np.array_equal(np.stack(seen["raw"])[blocked], np.stack(seen["executed"])[blocked])
    with pytest.raises(UserError, match="replay_action=clipped: valid: raw, executed"):
        apply_overrides(preset("lift-single-front-cpu"), ["replay_action=clipped"]).validate()


def test_a_held_viewpoint_changes_only_every_k_steps(tmp_path):
    from viewimag.run.episode import run_episode
    from viewimag.run.train import Run

    cfg = apply_overrides(preset("lift-vi-random-22-cpu"), ["steps=80", *TINY, "synthesis.name=oracle",
                                                            "agent.viewpoint.hold=3"])
    run = Run(tmp_path / "run", cfg, log=lambda *_: None)
    try:
        rng = np.random.default_rng(0)
        held = run_episode(run.env, run.agent, 0, "explore", rng, run.imaginer)["viewpoint"]
        run.imaginer.cfg.hold = 1
        free = run_episode(run.env, run.agent, 0, "explore", rng, run.imaginer)["viewpoint"]
    finally:
        run.close()
    t = np.arange(len(held))
    np.testing.assert_array_equal(held, held[t - t % 3])
    assert len(set(held[::3])) > 3  # new choices at the block starts
    assert (free[1:] != free[:-1]).mean() > 0.5  # hold 1: a new uniform choice of 22 every step


def test_the_snapshot_report_scores_every_snapshot_on_the_same_episodes(tmp_path):
    import viewimag.run.train as train_module
    from viewimag.analysis.snapshots import discounted_returns, report
    from viewimag.run.evaluate import evaluate

    np.testing.assert_allclose(discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])
    cfg = apply_overrides(preset("lift-single-front-cpu"), ["steps=160", *TINY, "snapshots=true"])
    run = train_module.train(tmp_path / "run", cfg, log=lambda *_: None)
    report(run, tmp_path / "out", episodes=2, log=lambda *_: None)
    result = json.loads((tmp_path / "out" / "snapshots.json").read_text())
    assert [r["env_steps"] for r in result["rows"]] == [80, 160] and (tmp_path / "out" / "snapshots.png").exists()
    for row in result["rows"]:  # the greedy returns are eval's on the same seeds
        ref = evaluate(run, 2, log=lambda *_: None, snapshot=row["env_steps"])
        assert row["return_mean"] == pytest.approx(ref["return_mean"])
        assert row["prefill_share"] == min(1.0, 80 / row["env_steps"])


def test_a_run_written_before_train_py_s_split_resumes_as_it_would_have_gone_on(tmp_path):
    """tests/data/run-before-the-split (commit 65d1501, before the loop, presets, episodes and checkpoints moved to
    their own files) resumed to 280 env steps with today's code ends with the metrics that code's straight run
    logged: bit-identical on the machine that wrote it, and to float tolerance on another CPU."""
    import platform
    import shutil
    from pathlib import Path

    data = Path(__file__).parent / "data" / "run-before-the-split"
    run = tmp_path / "run"
    shutil.copytree(data, run)
    env = dict(os.environ, OMP_NUM_THREADS="1", VIEWIMAG_THREADS="1")  # as the data was written: one thread
    written = [o for o in TINY if not o.startswith("agent.viewpoint.")]  # the tiny size it was written at
    r = subprocess.run([sys.executable, "-m", "viewimag.cli", "train", "--preset", "lift-single-front-cpu", "--run",
                        str(run), f"steps={STEPS}", *written], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    straight = [json.loads(line) for line in (data / "straight.jsonl").read_text().splitlines()]
    resumed = metrics(run)
    assert [sorted(m) for m in resumed] == [sorted(m) for m in straight]
    if "AMD EPYC" in (Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else platform.processor()):
        assert resumed == straight
    for a, b in zip(resumed, straight, strict=True):
        assert a == pytest.approx(b, rel=1e-4, abs=1e-6)


def test_view_imagination_s_candidates_are_resolved_once_and_kept(monkeypatch):
    import viewimag.run.presets as presets_module

    calls = []
    resolve = presets_module.resolve_views
    monkeypatch.setattr(presets_module, "resolve_views", lambda *a: calls.append(a) or resolve(*a))
    cfg = preset("lift-vi-learn-22-oracle-cpu")
    cfg.validate()
    first = cfg.candidates()
    assert cfg.candidates() is first and len(first) == 22
    assert [c for c in calls if c[0] == "22"] == [("22", "Lift")]  # validate's, kept since
    cfg.agent.viewpoint.candidates = "3"
    assert len(cfg.candidates()) == 3  # a changed set is resolved anew
    assert preset("lift-single-front-cpu").candidates() == []


def test_a_posed_preset_is_its_base_preset_with_the_three_world_model_levers_and_nothing_else():
    from viewimag.config import flat
    from viewimag.run.presets import preset

    for task in ("lift", "liftoccluded"):
        for base in ("vi-learn-22", "vi-random-22", "vi-learn-22-oracle"):
            name = f"{task}-{base}-posed-cpu"
            if task == "liftoccluded" and base.endswith("oracle"):  # LiftOccluded's vi presets imagine by the oracle
                continue
            posed, plain = flat(preset(name)), flat(preset(f"{task}-{base}-cpu"))
            assert {k: v for k, v in posed.items() if plain[k] != v} == {
                "agent.model.pose_film": "decoder", "agent.model.prior_pose": True,
                "agent.model.view_dropout": 0.5}, name
    assert flat(preset("lift-vi-learn-22-oracle-posed-cpu"))["synthesis.name"] == "oracle"


def test_presets_applied_as_typed_settings_equal_their_key_value_text():
    """The presets set their changes as typed values (config.apply_settings); the same changes given as key=value
    text, as they were applied before, build the same config for every preset."""
    from viewimag.config import apply_settings, flat
    from viewimag.run import presets

    for name, (task, variant, cpu, proprio) in presets.PRESETS.items():
        if not cpu:
            continue
        posed = presets.POSED_CHANGES if variant in presets.POSED_VARIANTS else {}
        variant = presets.POSED_VARIANTS.get(variant, variant)
        base = presets._preset(task, variant, False)
        variant = presets.ORACLE_VARIANTS.get(variant, variant)
        changes = presets.CPU_CHANGES | (presets.CPU_VI_CHANGES if variant in presets.VI_VARIANTS else {})
        changes |= presets.LIFT_CPU_CHANGES if task.startswith("Lift") else {}
        changes |= presets.CPU_GRID_BUDGET if task == "LiftOccluded" else {}
        changes |= presets.DOOR_PROPRIO_CHANGES if proprio else {}
        text = apply_overrides(base, [f"{k}={v}" for k, v in (changes | posed).items()])
        assert flat(presets.preset(name)) == flat(text), name
    cfg = presets.preset("lift-single-front-cpu", "tiny")
    assert (cfg.steps, cfg.env.horizon, cfg.agent.model.deter) == (200_000, 40, 16)  # the budget over the preset
    with pytest.raises(UserError, match="unknown budget 'huge'; valid: learn-cpu, cpu-grid, tiny"):
        presets.preset("lift-single-front-cpu", "huge")
    for bad, says in (({"steps": "many"}, "steps='many': expected a value of type int"),
                      ({"agent.compile": 1}, "agent.compile=1: expected a value of type bool"),
                      ({"steps": True}, "steps=True: expected a value of type int"),
                      ({"agent.lr": 1.0}, "unknown config key 'agent.lr'")):
        with pytest.raises(UserError, match=says):
            apply_settings(presets.preset("lift-single-front-cpu"), bad)
    assert apply_settings(presets.preset("lift-single-front-cpu"), {"agent.model.lr": 1}).agent.model.lr == 1.0


def test_a_screen_scores_held_out_prefill_episodes_and_its_table_gives_ratios(tmp_path):
    """viewimag screen: prefill, warm-up, then the held-out scores (the world model's own KL recomputed from the
    saved checkpoint agrees); rerunning returns the saved result without training; screen-table's ratios by hand."""
    from viewimag.analysis.screens import report
    from viewimag.run.screen import screen

    def cfg(name, *extra):
        return apply_overrides(preset(name, "tiny"), ["agent.precision=fp32", "agent.device=cpu", *extra])

    one = screen(tmp_path / "one", cfg("lift-single-front-cpu"), episodes=2, log=lambda *_: None)
    state = torch.load(tmp_path / "one" / "checkpoint.pt", weights_only=False)
    assert (state["counters"]["env_steps"], state["counters"]["updates"]) == (80, 2)  # prefill and warm-up only
    assert one["held_out_steps"] == 2 * 20 and list(one["image_loss"]) == ["front"]  # windows of 10 of 21 steps
    two = screen(tmp_path / "two", cfg("lift-vi-random-22-cpu", "synthesis.name=oracle"), episodes=2,
                 log=lambda *_: None)
    assert list(two["image_loss"]) == ["front", "imagined"]
    assert 0 <= two["kl_top_sees"] <= two["best_per_state_sees"] <= 1 and "kl_top_sees" not in one
    said = []
    assert screen(tmp_path / "one", cfg("lift-single-front-cpu"), log=said.append) == one and not said
    md, _ = report([tmp_path / "one", tmp_path / "two"], "two", tmp_path / "table")
    row = next(line for line in md.read_text().splitlines() if line.startswith("| one |"))
    assert f"{one['kl'] / two['kl']:.2f}×" in row and "| – | – |" in row
    assert f"| two | Lift | {two['kl_top_sees']:.0%} | {two['uniform_sees']:.0%} |" in md.read_text()
    import shutil  # a screen of another task: no ratio to a Lift reference
    shutil.copytree(tmp_path / "one", tmp_path / "other")
    text = (tmp_path / "other" / "config.yaml").read_text()
    (tmp_path / "other" / "config.yaml").write_text(text.replace("task: Lift", "task: LiftOccluded", 1))
    md, _ = report([tmp_path / "one", tmp_path / "two", tmp_path / "other"], "two", tmp_path / "table")
    assert "| other |" not in md.read_text() and "Screens of LiftOccluded are left out" in md.read_text()


def test_a_screen_takes_the_prefill_of_a_finished_screen_that_differs_only_in_the_world_model(tmp_path):
    """--prefill-from: the copied episodes are those the screen collects itself (bit-equal), logged with the same
    train/ rows; a screen of other prefill settings is not taken (in a directory: the screen collects its own; named:
    an error that names the settings)."""
    from viewimag.run.screen import screen

    def cfg(*extra):
        return apply_overrides(preset("lift-vi-random-22-cpu", "tiny"),
                               ["agent.precision=fp32", "agent.device=cpu", "synthesis.name=oracle", *extra])

    def quiet(*_):
        pass

    screen(tmp_path / "screens" / "base", cfg(), episodes=1, log=quiet)
    said: list[str] = []
    other = ("agent.model.pose_film=decoder", "agent.proprio=true")  # neither is read by the prefill
    screen(tmp_path / "film", cfg(*other), episodes=1, log=said.append, prefill_from=tmp_path / "screens")
    assert any(f"copied from {tmp_path / 'screens' / 'base'}" in line for line in said)
    screen(tmp_path / "own", cfg(*other), episodes=1, log=quiet)
    names = sorted(p.name for p in (tmp_path / "own" / "episodes").glob("*.npz"))
    assert len(names) > 1 and names == sorted(p.name for p in (tmp_path / "film" / "episodes").glob("*.npz"))
    for name in names:
        with np.load(tmp_path / "own" / "episodes" / name) as own, np.load(tmp_path / "film" / "episodes" / name) as cp:
            assert own.files == cp.files and all(np.array_equal(own[k], cp[k]) for k in own.files)

    def train_rows(run):
        return [{k: v for k, v in row.items() if k.startswith("train/")} | {"step": row["step"]}
                for row in metrics(tmp_path / run) if "train/return" in row]

    assert train_rows("film") == train_rows("own") and train_rows("own")
    saved = tmp_path / "screens" / "base" / "config.yaml"  # a screen whose config predates a key still shares
    saved.write_text(saved.read_text().replace("prefill_wander: 0.0\n", ""))
    said = []
    screen(tmp_path / "film2", cfg("agent.model.pose_film=decoder"), episodes=1, log=said.append,
           prefill_from=tmp_path / "screens")
    assert any("copied from" in line for line in said)
    said = []
    screen(tmp_path / "seed1", cfg("seed=1"), episodes=1, log=said.append, prefill_from=tmp_path / "screens")
    assert any("collecting its own" in line for line in said)
    with pytest.raises(UserError, match=r"its prefill was collected with other settings: seed=0 \(here 1\)$"):
        screen(tmp_path / "seed1b", cfg("seed=1"), episodes=1, log=quiet, prefill_from=tmp_path / "screens" / "base")
