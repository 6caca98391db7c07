"""The Gymnasium-style environment: seeding, action repeat, truncation, input checks."""

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viewimag.envs.hand import nearest_yawed
from viewimag.envs.tasks import TASKS, EnvConfig, ViewEnv, task_spec
from viewimag.errors import UserError


def test_reset_is_seeded(door_env):
    obs_a, _ = door_env.reset(seed=11)
    state_a, door_a = door_env.state(), door_env.model.body("Door_main").pos.copy()
    obs_b, _ = door_env.reset(seed=11)
    np.testing.assert_array_equal(door_env.state(), state_a)
    np.testing.assert_array_equal(obs_a["images"], obs_b["images"])
    door_env.reset(seed=12)
    assert not np.allclose(door_env.model.body("Door_main").pos, door_a)


def test_step_repeats_actions_and_truncates():
    env = ViewEnv(EnvConfig(task="Lift", views="front", horizon=7, action_repeat=2))
    obs, info = env.reset(seed=0)
    assert obs["images"].shape == (1, 64, 64, 3) and obs["images"].dtype == np.uint8
    assert obs["proprio"].shape == (env._env.observation_spec()["robot0_proprio-state"].shape[0],)
    assert env.max_steps == 4 and info == {"success": False}
    t0 = env.data.time
    steps = 0
    truncated = False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_dim), render=steps % 2 == 1)
        assert ("images" in obs) == (steps % 2 == 1)  # render=False skips the images
        steps += 1
        assert isinstance(reward, float) and not terminated
    assert steps == 4
    # 7 control steps at 20 Hz: the last agent step holds a single control step.
    assert env.data.time - t0 == pytest.approx(7 / 20)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.action_dim))
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        env.step(np.zeros(3))
    env.close()


def _outside_hand_box(env, seed, steps=60):
    """How far (m) the hand gets outside the task's hand box under bang-bang actions that switch
    direction every 10 agent steps."""
    lo, hi = (np.asarray(b) for b in TASKS[env.config.task].hand_box)
    rng, worst = np.random.default_rng(seed), 0.0
    env.reset(seed=seed)
    for t in range(steps):
        if t % 10 == 0:
            action = rng.choice([-1.0, 1.0], env.action_dim)
        env.step(action)
        eef = env.task_obs()["robot0_eef_pos"]
        worst = max(worst, float(np.max(np.maximum(lo - eef, 0) + np.maximum(eef - hi, 0))))
    return worst


def test_hand_box_keeps_the_hand_around_the_table():
    free = ViewEnv(EnvConfig(task="Lift", views="", horizon=200, controller="OSC_POSITION"))
    boxed = ViewEnv(EnvConfig(task="Lift", views="", horizon=200, controller="OSC_POSITION", hand_box=True))
    try:
        assert _outside_hand_box(free, 0) > 0.3  # robosuite lets the hand fly off ...
        assert _outside_hand_box(boxed, 0) < 0.03  # ... the box stops it at its faces (OSC overshoots a little)
        for env in (free, boxed):  # steps that stay inside are passed on unchanged
            env.reset(seed=1)
            for _ in range(3):
                *_, info = env.step(np.array([0.3, -0.5, -1.0, 1.0]))
                assert not info["blocked"]
        np.testing.assert_array_equal(free.task_obs()["robot0_eef_pos"], boxed.task_obs()["robot0_eef_pos"])
        boxed.reset(seed=1)  # straight down: the table-side face stops the hand, and the step says so
        blocked = [boxed.step(np.array([0.0, 0.0, -1.0, 1.0]))[-1]["blocked"] for _ in range(30)]
        assert not blocked[0] and blocked[-1]
        assert boxed.task_obs()["robot0_eef_pos"][2] > TASKS["Lift"].hand_box[0][2] - 0.03
    finally:
        free.close()
        boxed.close()


def test_hand_box_penalty_charges_the_shortened_part_of_the_step():
    plain = ViewEnv(EnvConfig(task="Lift", views="", horizon=200, controller="OSC_POSITION", hand_box=True))
    charged = ViewEnv(EnvConfig(task="Lift", views="", horizon=200, controller="OSC_POSITION", hand_box=True,
                                hand_box_penalty=0.5))
    try:
        for env in (plain, charged):
            env.reset(seed=1)
        down = np.array([0.2, 0.0, -1.0, 1.0])  # straight into the table-side face
        for _ in range(30):
            eef = charged.task_obs()["robot0_eef_pos"].copy()
            _, r_plain, *_ = plain.step(down)
            _, r, _, _, info = charged.step(down)
            np.testing.assert_array_equal(plain.state(), charged.state())  # the penalty changes nothing else
            assert info["task_reward"] == r_plain
            # by hand, for the first of the two control steps (the second starts where it ended)
            step = down[:3] * charged._position_scale
            short = np.abs(down[:3] - np.clip((np.clip(eef + step, *charged._hand_box) - eef)
                                              / charged._position_scale, -1, 1)).sum()
            if info["blocked"]:
                assert r < r_plain and r_plain - r >= 0.5 * short - 1e-9
            else:
                assert r == r_plain
        assert info["blocked"]
    finally:
        plain.close()
        charged.close()


def _hand(env) -> np.ndarray:
    """The hand body's orientation (3×3) from robosuite's robot0_eef_quat (xyzw)."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, env.task_obs()["robot0_eef_quat"][[3, 0, 1, 2]])
    return mat.reshape(3, 3)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))


def test_nearest_yawed_is_the_closest_turn_about_z_by_search():
    rng = np.random.default_rng(0)
    for _ in range(5):
        reference, current = (Rotation.random(random_state=rng).as_matrix() for _ in range(2))
        thetas = np.linspace(-np.pi, np.pi, 20001)
        turned = [Rotation.from_euler("z", t).as_matrix() @ reference for t in thetas]
        best = min(_angle(m, current) for m in turned)
        assert _angle(nearest_yawed(reference, current), current) == pytest.approx(best, abs=1e-3)


def test_position_yaw_holds_the_task_hand_orientation_and_turns_about_z():
    env = ViewEnv(EnvConfig(task="Door", views="", horizon=200, actions="position_yaw"))
    reference = np.array(task_spec("Door").hand_orientation)
    try:
        assert env.action_dim == 5 and env.pose_entries == (0, 1, 2, 5, 6)
        env.reset(seed=3)
        assert _angle(nearest_yawed(reference, _hand(env)), _hand(env)) > 1.0  # starts pointing down
        for _ in range(40):  # no yaw: the environment turns the hand to point at the door
            env.step(np.array([0.0, 0.0, 0.0, 0.0, -1.0]))
        start = _hand(env)
        assert _angle(nearest_yawed(reference, start), start) < 0.05
        for _ in range(5):  # the agent's yaw turns the hand about the vertical, the tilt still held
            env.step(np.array([0.0, 0.0, 0.0, 0.5, -1.0]))
        turned = _hand(env)
        assert _angle(nearest_yawed(reference, turned), turned) < 0.05
        yaw = Rotation.from_matrix(turned @ start.T).as_rotvec()
        assert yaw[2] > 0.1 and np.hypot(yaw[0], yaw[1]) < np.tan(np.radians(10)) * yaw[2]  # axis within 10° of z
    finally:
        env.close()


def test_camera_matrices_for_the_observation_views(lift_env):
    c2w, K = lift_env.cameras()
    assert c2w.shape == (1, 4, 4) and K.shape == (1, 3, 3)
    np.testing.assert_allclose(c2w[0, :3, 3], lift_env.data.cam_xpos[lift_env.model.camera("frontview").id])


@pytest.mark.parametrize("change,match", [
    ({"task": "Stack"}, "unknown task 'Stack'; valid: Lift, LiftOccluded, Door"),
    ({"image_size": 0}, "image-size must be a positive integer"),
    ({"horizon": -5}, "horizon must be a positive integer"),
    ({"controller": "OSC"}, "unknown controller 'OSC'"),
    ({"views": "front,nowhere"}, "unknown camera 'nowhere'"),
    ({"hand_box": True, "controller": "JOINT_VELOCITY"}, "env.hand_box needs an OSC controller"),
    ({"actions": "yaw"}, "env.actions=yaw: valid: all, position_yaw"),
    ({"hand_box_penalty": 0.1}, "env.hand_box_penalty=0.1: must be >= 0, and needs env.hand_box"),
    ({"actions": "position_yaw", "controller": "OSC_POSITION"}, "position_yaw needs controller OSC_POSE"),
])
def test_bad_config(change, match):
    cfg = EnvConfig(**change)
    with pytest.raises(UserError, match=match):
        cfg.validate()


def test_the_executed_action_is_the_hand_step_the_box_let_through():
    """info['executed']: the action with its hand step as the box shortened it, averaged over the repeats. The
    reference is the penalty's own account of the shortened part (only the z step is shortened here)."""
    env = ViewEnv(EnvConfig(task="Lift", views="", horizon=200, controller="OSC_POSITION", hand_box=True,
                            hand_box_penalty=0.5))
    plain = ViewEnv(EnvConfig(task="Lift", views="", horizon=200, controller="OSC_POSITION", hand_box=True))
    try:
        for e in (env, plain):
            e.reset(seed=1)
        down = np.array([0.0, 0.0, -1.0, 1.0])  # straight into the table-side face
        seen_blocked = False
        for _ in range(30):
            _, r, _, _, info = env.step(down)
            _, r_plain, *_ = plain.step(down)
            executed = info["executed"]
            np.testing.assert_array_equal(executed[[0, 1, 3]], down[[0, 1, 3]])
            if not info["blocked"]:
                assert executed[2] == down[2]
                continue
            seen_blocked = True
            shortened = (r_plain - r) / 0.5  # summed |shortening| over the action_repeat control steps
            assert executed[2] == pytest.approx(-1.0 + shortened / env.config.action_repeat, abs=1e-5)
            assert -1.0 < executed[2] <= 1.0
        assert seen_blocked
    finally:
        env.close()
        plain.close()
