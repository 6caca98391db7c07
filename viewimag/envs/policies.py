"""Policies that collect data without learning: uniform random actions, zero actions (a baseline),
scripted experts that read the simulator's state (Lift: reach, grasp, lift; Door: grasp the lever,
turn it, pull), and a mix of the two whose episodes cover the whole task as well as the states around it.

Every policy is built per episode as ``make_policy(name, env, rng, noise)`` and called on the
environment's observation; experts read the task state from ``env.task_obs()``. Actions are
OSC_POSE deltas in [-1, 1]: (dx, dy, dz, rx, ry, rz, gripper), gripper +1 closes; the entries the
environment does not take are dropped (OSC_POSITION: the rotations, and the hand keeps its initial
orientation; env.actions=position_yaw: rx and ry, which the environment drives itself).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from viewimag.envs.hand import rotation_error
from viewimag.envs.tasks import TASKS, ViewEnv
from viewimag.errors import UserError

POSITION_GAIN = 15.0  # action per metre of position error (an action of 1 moves ~2.4 cm per agent step)
ROTATION_GAIN = 2.0  # action per radian of orientation error (an action of 1 turns up to 0.5 rad per control step)
OPEN, CLOSE = -1.0, 1.0


def _yaw(quat_xyzw: np.ndarray) -> float:
    """Rotation about the world z axis of a frame, from the direction its x axis points in the xy-plane."""
    x, y, z, w = quat_xyzw
    return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def _wrap(angle: float, period: float) -> float:
    return (angle + period / 2) % period - period / 2


def _move(error: np.ndarray, gripper: float, yaw_error: float = 0.0) -> np.ndarray:
    action = np.zeros(7)
    action[:3] = np.clip(POSITION_GAIN * error, -1, 1)
    action[5] = np.clip(ROTATION_GAIN * yaw_error, -1, 1)
    action[6] = gripper
    return action


def _pose(error: np.ndarray, rotation: np.ndarray, gripper: float) -> np.ndarray:
    action = _move(error, gripper)
    action[3:6] = np.clip(ROTATION_GAIN * rotation, -1, 1)
    return action


class RandomPolicy:
    """Uniform random actions in [-1, 1]."""

    def __init__(self, env: ViewEnv, rng: np.random.Generator, noise: float = 0.0):
        self.action_dim, self.rng = env.action_dim, rng

    def __call__(self, obs: dict) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.action_dim)


class WanderPolicy:
    """Uniform random actions, each held for a geometric number of steps (mean ``hold``): a random walk that
    reaches the faces of the hand box (env.hand_box), where a step-by-step random or mixed policy never goes."""

    def __init__(self, env: ViewEnv, rng: np.random.Generator, noise: float = 0.0, hold: int = 10):
        self.action_dim, self.rng, self.hold = env.action_dim, rng, hold
        self.action, self.left = np.zeros(self.action_dim), 0

    def __call__(self, obs: dict) -> np.ndarray:
        if self.left == 0:
            self.action = self.rng.uniform(-1.0, 1.0, self.action_dim)
            self.left = int(self.rng.geometric(1 / self.hold))
        self.left -= 1
        return self.action


class ZeroPolicy:
    """All-zero actions: the hand holds still (with env.actions=position_yaw it still turns to the held
    orientation), the "do nothing" baseline."""

    def __init__(self, env: ViewEnv, rng: np.random.Generator, noise: float = 0.0):
        self.action_dim = env.action_dim

    def __call__(self, obs: dict) -> np.ndarray:
        return np.zeros(self.action_dim)


class Expert:
    """A phase machine over the task state plus Gaussian action noise of std ``noise``."""

    task = ""
    controllers = ("OSC_POSE",)

    def __init__(self, env: ViewEnv, rng: np.random.Generator, noise: float = 0.0):
        if env.config.task.removesuffix("Occluded") != self.task:
            raise UserError(f"the {self.task} expert cannot act in {env.config.task}")
        if env.config.controller not in self.controllers:
            raise UserError(f"the {self.task} expert needs controller {' or '.join(self.controllers)} "
                            f"(got {env.config.controller})")
        self.env, self.rng, self.noise = env, rng, noise
        self.entries = list(env.pose_entries)  # the OSC_POSE entries the environment takes
        self.turns = 5 in self.entries  # False: position-only control
        self.phase, self.timer = 0, 0

    def __call__(self, obs: dict) -> np.ndarray:
        action = self.act(self.env.task_obs())
        action = action[self.entries]
        if self.noise:
            action = action + self.noise * self.rng.standard_normal(action.shape)
        return np.clip(action, -1.0, 1.0)

    def go(self, phase: int) -> None:
        self.phase, self.timer = phase, 0

    def act(self, s: dict) -> np.ndarray:
        raise NotImplementedError


class LiftExpert(Expert):
    """Above the cube, yaw aligned with its faces; down; close; lift. Starts over if the cube slips."""

    task = "Lift"
    controllers = ("OSC_POSE", "OSC_POSITION")
    HOVER, GRASP_STEPS, LIFT = 0.08, 5, 0.12  # LIFT: above the cube's resting height (success: 0.04)
    rest: float | None = None

    def act(self, s: dict) -> np.ndarray:
        eef, cube = s["robot0_eef_pos"], s["cube_pos"]
        if self.rest is None:
            self.rest = float(cube[2])  # the cube's resting height, read at the episode's first step
        yaw_error = _wrap(_yaw(s["cube_quat"]) - _yaw(s["robot0_eef_quat"]), math.pi / 2)
        self.timer += 1
        if self.phase == 0:  # hover above the cube, open, turn to its faces
            error = cube + [0, 0, self.HOVER] - eef
            if np.linalg.norm(error[:2]) < 0.01 and abs(error[2]) < 0.03 and (abs(yaw_error) < 0.1 or not self.turns):
                self.go(1)
            return _move(error, OPEN, yaw_error)
        if self.phase == 1:  # descend around it
            error = cube - eef
            if np.linalg.norm(error) < 0.012 or self.timer > 30:
                self.go(2)
            return _move(error, OPEN, yaw_error)
        if self.phase == 2:  # close the fingers in place
            if self.timer >= self.GRASP_STEPS:
                self.go(3)
            return _move(cube - eef, CLOSE)
        if np.linalg.norm(cube - eef) > 0.04:  # the cube slipped out: start over
            self.go(0)
            return _move(np.zeros(3), OPEN)
        return _move(np.array([0.0, 0.0, self.rest + self.LIFT - eef[2]]), CLOSE)


class DoorExpert(Expert):
    """Turn the hand to point at the door with the fingers above and below the lever; close on it;
    turn the lever down (the latch opens); pull the handle toward the robot, the door swinging on its
    hinge. Lets go and starts over if the handle slips out. Where the hand cannot roll with the lever
    (env.actions=position_yaw) it keeps pressing the lever down while it pulls, so the lever stays in its grip."""

    task = "Door"
    # gripper axes (columns): x along world x, finger axis along world z, approach along world -y
    GRASP_ROTATION = np.array(TASKS["Door"].hand_orientation)
    STANDOFF, GRASP_STEPS, TURN, PULL, OPENED = 0.10, 6, 0.03, 0.015, 0.35  # success: > 0.3 rad

    def act(self, s: dict) -> np.ndarray:
        eef, handle = s["robot0_eef_pos"], s["handle_pos"]
        rot = rotation_error(self.GRASP_ROTATION, s["robot0_eef_quat"])
        self.timer += 1
        if self.phase == 0:  # in front of the lever, turned, open
            error = handle + [0, self.STANDOFF, 0] - eef
            if np.linalg.norm(error) < 0.015 and np.linalg.norm(rot) < 0.1:
                self.go(1)
            return _pose(error, rot, OPEN)
        if self.phase == 1:  # forward around it
            error = handle + [0, 0.005, 0] - eef
            if np.linalg.norm(error) < 0.01 or self.timer > 30:
                self.go(2)
            return _pose(error, rot, OPEN)
        if self.phase == 2:  # close on the lever
            if self.timer >= self.GRASP_STEPS:
                self.go(3)
            return _pose(handle - eef, rot, CLOSE)
        if np.linalg.norm(handle - eef) > 0.08:  # lost the handle: start over
            self.go(0)
            return _pose(np.array([0.0, 0.05, 0.0]), rot, OPEN)
        if self._joint("Door_hinge")[2] > self.OPENED:  # open: hold still
            return _pose(np.zeros(3), np.zeros(3), CLOSE)
        # the hand turns with the lever (until the latch is open) and the door, keeping its hold
        lever = self._turned("Door_latch_joint") if self.phase == 3 else self.lever
        rot = rotation_error(self._turned("Door_hinge") @ lever @ self.GRASP_ROTATION, s["robot0_eef_quat"])
        if self.phase == 3:  # turn the lever down, along its circle about the latch axis
            if abs(float(s["handle_qpos"])) > 1.0 or self.timer > 40:
                self.go(4)
                self.lever = lever
            return _pose(self.TURN * self._lever_down(eef), rot, CLOSE)
        # pull along the handle's circle about the door's hinge (opening turns it about +z)
        r = (eef - self._joint("Door_hinge")[0])[:2]
        step = self.PULL * np.array([-r[1], r[0], 0.0]) / np.linalg.norm(r)
        if self.env.config.actions == "position_yaw":
            step = step + self.TURN / 2 * self._lever_down(eef)
        return _pose(step, rot, CLOSE)

    def _lever_down(self, eef: np.ndarray) -> np.ndarray:
        """The unit direction that turns the lever down along its circle about the latch axis, at the hand."""
        r = (eef - self._joint("Door_latch_joint")[0])[[0, 2]]
        tangent = np.array([-r[1], 0.0, r[0]]) / np.linalg.norm(r)
        return tangent if tangent[2] < 0 else -tangent

    def _joint(self, name: str) -> tuple[np.ndarray, np.ndarray, float]:
        """A hinge joint's anchor and axis in the world, and its angle, in the current state."""
        model, data = self.env.model, self.env.data
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        return data.xanchor[j].copy(), data.xaxis[j].copy(), float(data.qpos[model.jnt_qposadr[j]])

    def _turned(self, name: str) -> np.ndarray:
        """The rotation (3×3) a hinge joint has turned its body by."""
        _, axis, angle = self._joint(name)
        quat, mat = np.zeros(4), np.zeros(9)
        mujoco.mju_axisAngle2Quat(quat, axis, angle)
        mujoco.mju_quat2Mat(mat, quat)
        return mat.reshape(3, 3)


EXPERTS: dict[str, type[Expert]] = {cls.task: cls for cls in (LiftExpert, DoorExpert)}


def expert_class(task: str) -> type[Expert]:
    """The scripted expert of a task (an occluded variant shares its task's expert)."""
    base = task.removesuffix("Occluded")
    if base not in EXPERTS:
        raise UserError(f"no scripted expert for task {task}; experts: {', '.join(EXPERTS)}")
    return EXPERTS[base]


def expert_policy(env: ViewEnv, rng: np.random.Generator, noise: float = 0.0) -> Expert:
    """The scripted expert of the environment's task."""
    return expert_class(env.config.task)(env, rng, noise)


class MixedPolicy:
    """Per episode, an expert with noise std drawn from U(0, 2·noise) that takes a uniform random
    action with a probability drawn from U(0, 0.5) at each step: the task is solved in many
    episodes, and the states next to the expert's path are visited too."""

    def __init__(self, env: ViewEnv, rng: np.random.Generator, noise: float = 0.1):
        self.expert = expert_policy(env, rng, rng.uniform(0, 2 * noise))
        self.random = RandomPolicy(env, rng)
        self.rng, self.epsilon = rng, rng.uniform(0, 0.5)

    def __call__(self, obs: dict) -> np.ndarray:
        action = self.expert(obs)  # the expert's phase machine advances at every step
        return self.random(obs) if self.rng.random() < self.epsilon else action


POLICIES: dict[str, Callable] = {"random": RandomPolicy, "zero": ZeroPolicy, "expert": expert_policy,
                                 "mixed": MixedPolicy, "wander": WanderPolicy}


def make_policy(name: str, env: ViewEnv, rng: np.random.Generator, noise: float = 0.0) -> Callable:
    if name not in POLICIES:
        raise UserError(f"unknown policy '{name}'; valid: {', '.join(POLICIES)}")
    return POLICIES[name](env, rng, noise)
