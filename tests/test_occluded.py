"""Scripted experts, mixed data, expert prefill, the occluded Lift variant and the visibility table.

References: robosuite's own success check for the experts; geometry for the occluders (a camera
on the −y side of the dividers sees the cube exactly when the cube is on the −y side, one on the +x
side exactly when it is on the +x side); the
visibility summary against a hand count."""

import json

import h5py
import mujoco
import numpy as np
import pytest
import yaml

from tests.helpers import TINY, viewimag
from viewimag.analysis.visibility import Visibility, choice_summary, episode_visibility, summarise
from viewimag.envs.cameras import free_c2w
from viewimag.envs.occluded import DoorOcclusionConfig, OcclusionConfig
from viewimag.envs.policies import LiftExpert, expert_class, make_policy
from viewimag.envs.tasks import EnvConfig, ViewEnv, resolve_views
from viewimag.errors import UserError
from viewimag.run.collect import episode_seed


def _rollout(env, policy, seed, noise=0.0):
    act = make_policy(policy, env, np.random.default_rng(seed), noise)
    obs, _ = env.reset(seed=seed)
    done, success, ret = False, False, 0.0
    while not done:
        obs, reward, _, done, info = env.step(act(obs))
        success, ret = success or info["success"], ret + reward
    return success, ret


@pytest.fixture(scope="module")
def occluded_env():
    env = ViewEnv(EnvConfig(task="LiftOccluded", views="", horizon=120))
    yield env
    env.close()


@pytest.mark.parametrize("task, controller, actions, horizon, seed, experts",
                         [("Lift", "OSC_POSE", "all", 120, 0, 4), ("Lift", "OSC_POSITION", "all", 120, 1, 2),
                          ("Door", "OSC_POSE", "all", 240, 2, 3), ("Door", "OSC_POSE", "position_yaw", 240, 3, 3)])
def test_expert_solves_the_task_where_random_actions_do_not(task, controller, actions, horizon, seed, experts):
    env = ViewEnv(EnvConfig(task=task, views="", horizon=horizon, controller=controller, actions=actions))
    try:
        expert = [_rollout(env, "expert", episode_seed(seed, k)) for k in range(experts)]
        random = [_rollout(env, "random", episode_seed(seed, k)) for k in range(2)]
    finally:
        env.close()
    # robosuite's check: the cube 4 cm above the table, the door's hinge past 0.3 rad
    assert all(s for s, _ in expert)
    assert not any(s for s, _ in random)
    if task == "Lift":
        assert min(r for _, r in expert) > 5 * max(r for _, r in random)


def test_lift_expert_works_in_the_occluded_variant(occluded_env):
    # the occluders are visual only: the arm reaches through the divider's plane to a cube on either side
    assert all(_rollout(occluded_env, "expert", episode_seed(1, k))[0] for k in range(3))


def test_experts_refuse_what_they_do_not_know(door_env):
    with pytest.raises(UserError, match="no scripted expert for task Stack"):
        expert_class("Stack")
    with pytest.raises(UserError, match="the Lift expert cannot act in Door"):
        LiftExpert(door_env, np.random.default_rng(0))
    position_only = ViewEnv(EnvConfig(task="Door", views="", controller="OSC_POSITION"))
    with pytest.raises(UserError, match="the Door expert needs controller OSC_POSE \\(got OSC_POSITION\\)"):
        expert_class("Door")(position_only, np.random.default_rng(0))
    position_only.close()
    with pytest.raises(UserError, match="unknown policy 'greedy'"):
        make_policy("greedy", door_env, np.random.default_rng(0))
    r = viewimag("train", "--preset", "door-single-front-cpu", "--run", "/nonexistent/x", "prefill_policy=nope")
    assert r.returncode == 2 and "prefill_policy=nope" in r.stderr


def test_occluders_are_visual_only_and_split_the_views(occluded_env, lift_env):
    env = occluded_env
    names = [env.model.geom(g).name for g in range(env.model.ngeom)]
    panels = [g for g, n in enumerate(names) if n.startswith("occluder_")]
    assert len(panels) == 3  # front wall, divider along x, cross divider along y
    assert not env.model.geom_contype[panels].any() and not env.model.geom_conaffinity[panels].any()
    named = {vp.name: vp for vp in resolve_views("front,22", "LiftOccluded")}
    # v22_06 stands on the -y side (azimuth 92), v22_07 on the +y side (278), v22_21 high on the +x side (174)
    cameras = [named[n] for n in ("front", "v22_06", "v22_07", "v22_21")]
    quadrants = set()
    for k in range(8):
        env.reset(seed=episode_seed(7, k))
        cube_x, cube_y = env.task_obs()["cube_pos"][:2]
        assert 0.05 - 1e-6 <= abs(cube_y) <= 0.2 + 1e-6 and 0.05 - 1e-6 <= abs(cube_x) <= 0.15 + 1e-6
        # the occluders are in no observation vector: the same fields and sizes as Lift's
        assert {k: np.shape(v) for k, v in env.task_obs().items()} == \
            {k: np.shape(v) for k, v in lift_env.task_obs().items()}
        seen = env.target_visible(cameras)
        assert not seen[0]  # behind the front wall
        assert (seen[1], seen[2], seen[3]) == (cube_y < 0, cube_y > 0, cube_x > 0), (cube_x, cube_y, seen)
        quadrants.add((cube_x > 0, cube_y > 0))
    assert len(quadrants) == 4


@pytest.fixture(scope="module")
def door_occluded_env():
    env = ViewEnv(EnvConfig(task="DoorOccluded", views=""))
    yield env
    env.close()


def _place_slot(env, x):
    env.data.mocap_pos[env.model.body_mocapid[env.model.body("occluder_wall").id]][0] = x
    mujoco.mj_forward(env.model, env.data)


def test_door_occluded_sees_the_lever_through_the_slot_only(door_occluded_env, door_env):
    env = door_occluded_env
    panels = [g for g in range(env.model.ngeom) if env.model.geom(g).name.startswith("occluder_")]
    assert len(panels) == 4  # wall on both sides of the slot, roof, end wall
    assert not env.model.geom_contype[panels].any() and not env.model.geom_conaffinity[panels].any()
    # the target is the lever on the robot's side only, not the latch on the door's far face
    assert {env.model.geom(g).name for g in env.target_geoms()} == {"Door_handle", "Door_handle_visual"}
    # two viewpoints on the robot's side of the wall (azimuths 251 and 261, elevations -20 and -48)
    front, *across = resolve_views("front,v22_02,v22_15", "DoorOccluded")
    slots = []
    for k in range(4):
        env.reset(seed=episode_seed(9, k))
        slots.append(env.data.mocap_pos[env.model.body_mocapid[env.model.body("occluder_wall").id]][0])
        lever = env.data.geom_xpos[env.model.geom("Door_handle").id].copy()
        for vp in across:
            cam = free_c2w(vp.lookat, vp.distance, vp.azimuth, vp.elevation)[:3, 3]
            # the slot where the line from the camera to the lever crosses the wall, then 0.3 m beside it
            t = (cam[1] - env.config.door_occlusion.wall_y) / (cam[1] - lever[1])
            on_line = cam[0] + t * (lever[0] - cam[0])
            for dx in (0.0, 0.3, -0.3):
                _place_slot(env, on_line + dx)
                assert env.target_visible([front, vp]).tolist() == [False, dx == 0.0], (k, vp.name, dx)
        # the occluders are in no observation vector: the same fields and sizes as Door's
        assert {k: np.shape(v) for k, v in env.task_obs().items()} == \
            {k: np.shape(v) for k, v in door_env.task_obs().items()}
    o = env.config.door_occlusion
    assert all(abs(x - o.slot_x) <= o.slot_range for x in slots) and len(set(slots)) == 4  # drawn per reset


def test_door_occluded_is_door_to_the_expert():
    # visual-only occluders and robosuite's door placement: the same episode as in Door, solved
    door = ViewEnv(EnvConfig(task="Door", views="", horizon=240))
    occluded = ViewEnv(EnvConfig(task="DoorOccluded", views="", horizon=240))
    try:
        seed = episode_seed(2, 0)
        plain, hidden = _rollout(door, "expert", seed), _rollout(occluded, "expert", seed)
    finally:
        door.close()
        occluded.close()
    assert plain[0] and hidden == plain, (plain, hidden)


def test_door_occluded_states_restore_the_slot(door_occluded_env):
    env, candidates = door_occluded_env, resolve_views("22", "DoorOccluded")
    env.reset(seed=1)
    state, live = env.state(), env.target_visible(candidates)
    env.reset(seed=2)  # another slot
    assert (episode_visibility(env, {"sim_state": state[None]}, candidates)[0] == live).all()


def test_occluders_that_hide_the_cube_from_every_candidate_are_refused():
    with pytest.raises(UserError, match="hide the cube_main from every candidate viewpoint"):
        ViewEnv(EnvConfig(task="LiftOccluded", views="front", occlusion=OcclusionConfig(thickness=0.5)))
    with pytest.raises(UserError, match="front_wall_x"):
        EnvConfig(task="LiftOccluded", occlusion=OcclusionConfig(front_wall_x=0.1)).validate()
    with pytest.raises(UserError, match="env.door_occlusion.end_x=0.0: must lie in front of every slot"):
        EnvConfig(task="DoorOccluded", door_occlusion=DoorOcclusionConfig(end_x=0.0)).validate()
    with pytest.raises(UserError, match="the occluders \\(env.door_occlusion\\) hide the Door_latch"):
        ViewEnv(EnvConfig(task="DoorOccluded", views="", door_occlusion=DoorOcclusionConfig(slot_width=0.001)))


def test_visibility_summary_matches_a_hand_count():
    seen = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 1, 0]], bool)
    vis = Visibility(["a", "b", "c"], ["random", "random", "expert", "expert"], seen)
    out = summarise(vis, {"ab": ["a", "b"], "bc": ["b", "c"]})
    assert out["viewpoints"]["a"] == {"all": 0.5, "expert": 0.5, "random": 0.5}
    assert out["viewpoints"]["b"]["expert"] == 0.5 and out["viewpoints"]["c"]["all"] == 0.0
    assert out["sets"]["ab"]["per_state_best"] == 0.75  # states 0, 1, 3
    assert out["sets"]["bc"] == {"candidates": 2, "best_single": "b", "best_single_fraction": 0.5,
                                 "per_state_best": 0.5}


def test_visibility_from_recorded_states_matches_the_live_render(occluded_env):
    env, candidates = occluded_env, resolve_views("3", "LiftOccluded")
    act = make_policy("mixed", env, np.random.default_rng(3), 0.1)
    obs, _ = env.reset(seed=3)
    live, states = [], []
    for _ in range(30):
        live.append(env.target_visible(candidates))
        states.append(env.state())
        obs, *_ = env.step(act(obs))
    assert (episode_visibility(env, {"sim_state": np.stack(states)}, candidates) == np.stack(live)).all()


def test_choice_summary_matches_a_hand_count():
    seen = np.array([[1, 0], [0, 1], [0, 0], [1, 1]], bool)
    out = choice_summary(seen, np.array([0, 0, 1, 1]), ["a", "b"])
    assert out["chosen_sees"] == 0.5 and out["oracle_sees"] == 0.75 and out["uniform_sees"] == 0.5
    assert out["best_fixed_sees"] == 0.5 and out["chosen_share"] == {"a": 0.5, "b": 0.5}


def test_collect_mixed_covers_the_task(tmp_path):
    out = tmp_path / "mixed.h5"
    r = viewimag("collect", "--task", "Lift", "--views", "front", "--horizon", "100", "--episodes", "4",
                 "--workers", "1", "--policy", "mixed", "--noise", "0.05", "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr
    with h5py.File(out) as f:
        assert f.attrs["policy"] == "mixed" and f.attrs["noise"] == 0.05
        successes = [bool(f[k]["success"][()].any()) for k in f if k.startswith("episode_")]
        actions = np.concatenate([f[k]["actions"][()] for k in f if k.startswith("episode_")])
    assert any(successes)  # the task is solved in some episodes ...
    assert np.abs(actions[:, 6]).min() < 0.9  # ... and random actions are mixed in (the expert's gripper is ±1)


def test_expert_prefill_is_recorded_and_fills_the_replay(tmp_path):
    run = tmp_path / "run"
    r = viewimag("train", "--preset", "lift-single-front-cpu", "--run", str(run), "steps=160", *TINY,
                 "env.horizon=100", "prefill=100", "prefill_policy=expert", "prefill_noise=0.0", timeout=600)
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["prefill_policy"] == "expert" and cfg["prefill_noise"] == 0.0
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    episodes = [m for m in metrics if "train/return" in m]
    assert episodes[0]["train/prefill"] == 1.0 and episodes[0]["train/success"] == 1.0
    assert episodes[-1]["train/prefill"] == 0.0


def test_zero_policy_holds_the_hand_still():
    env = ViewEnv(EnvConfig(task="Lift", views="", horizon=40, controller="OSC_POSITION"))
    try:
        act = make_policy("zero", env, np.random.default_rng(0))
        obs, _ = env.reset(seed=0)
        start = env.task_obs()["robot0_eef_pos"].copy()
        for _ in range(20):
            action = act(obs)
            assert action.shape == (env.action_dim,) and not action.any()
            obs, *_ = env.step(action, render=False)
        assert np.linalg.norm(env.task_obs()["robot0_eef_pos"] - start) < 0.01  # metres
    finally:
        env.close()


def test_wander_holds_each_random_action_a_geometric_number_of_steps(lift_env):
    act = make_policy("wander", lift_env, np.random.default_rng(0))
    actions = np.stack([act({}) for _ in range(20_000)])
    change = np.flatnonzero(np.abs(np.diff(actions, axis=0)).sum(1) > 0)
    runs = np.diff(change)
    assert runs.mean() == pytest.approx(10, rel=0.1)  # geometric, mean 10: its std is ~9.5, ~2,000 runs
    assert np.mean(runs == 1) == pytest.approx(0.1, abs=0.03)  # P(run = 1) = p = 1/10
    assert actions.min() >= -1 and actions.max() <= 1 and np.unique(actions[:, 0]).size == change.size + 1


def test_prefill_wander_walks_into_the_hand_box_and_without_it_the_prefill_draws_as_before():
    """A wander episode reaches the hand box's faces (blocked steps) where the mixed prefill does not; with no
    wander share, the prefill draws no more random numbers than its policy (a run without it is unchanged)."""
    from tests.helpers import small_agent
    from viewimag.run.episode import run_episode

    env = ViewEnv(EnvConfig(task="Door", views="front", hand_box=True, actions="position_yaw", horizon=200))
    try:
        agent = small_agent("none")  # not asked: a prefill episode acts by its policy alone
        blocked = {}
        for share in (0.0, 1.0):
            eps = [run_episode(env, agent, s, "prefill", np.random.default_rng(s), prefill=("mixed", 0.1, share))
                   for s in range(2)]
            blocked[share] = np.mean(np.concatenate([e["blocked"] for e in eps]))
        assert blocked[1.0] > 0.1 and blocked[0.0] < 0.05, blocked
        rng, ref = np.random.default_rng(5), np.random.default_rng(5)
        ep = run_episode(env, agent, 5, "prefill", rng, prefill=("random", 0.0, 0.0))
        expected = np.stack([ref.uniform(-1, 1, env.action_dim) for _ in range(len(ep["action"]) - 1)])
        np.testing.assert_allclose(ep["action"][1:], expected.astype(np.float32))
    finally:
        env.close()
