"""robosuite Lift and Door behind a Gymnasium-style interface, seen from any list of viewpoints.

The rest of the project never touches robosuite: it sees ``ViewEnv`` (``reset(seed=...)``,
``step(action)``), viewpoints and camera matrices, and saved MuJoCo states.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache

import mujoco
import numpy as np

from viewimag.envs.cameras import NAMED_CAMERAS, Viewpoint, camera_name, hemisphere, load_viewpoints
from viewimag.envs.hand import nearest_yawed, rotation_error
from viewimag.envs.occluded import DoorOcclusionConfig, OcclusionConfig, door_occluded_class, lift_occluded_class
from viewimag.envs.render import RenderConfig, ViewRenderer, get_state, set_state, state_layout
from viewimag.errors import UserError


@dataclass(frozen=True)
class TaskSpec:
    robosuite_name: str
    lookat: tuple[float, float, float]  # centre of the workspace that candidate viewpoints look at
    distance: float  # candidate viewpoints' distance from it
    target_body: str  # the object whose visibility matters (cube, door handle)
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]]  # box where things move
    hand_box: tuple[tuple[float, float, float], tuple[float, float, float]]  # where env.hand_box keeps the hand
    # The hand's orientation (columns: its body's axes in the world) that env.actions=position_yaw holds, up
    # to the turn about the vertical that the agent drives.
    hand_orientation: tuple[tuple[float, float, float], ...]
    target_geoms: tuple[str, ...] = ()  # only these geoms of target_body count as the target (all if empty)


LIFT = TaskSpec("Lift", (0.0, 0.0, 0.85), 1.0, "cube_main", ((-0.6, -0.5, 0.78), (0.5, 0.5, 1.6)),
                ((-0.3, -0.3, 0.81), (0.3, 0.3, 1.15)),
                ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)))  # pointing down
DOOR = TaskSpec("Door", (-0.15, -0.2, 1.0), 1.5, "Door_latch", ((-0.7, -0.8, 0.75), (0.4, 0.45, 1.7)),
                ((-0.4, -0.45, 0.85), (0.15, 0.2, 1.3)),
                ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)))  # at the door (−y), fingers above and below
TASKS = {
    "Lift": LIFT,
    "LiftOccluded": dataclasses.replace(LIFT, robosuite_name="LiftOccluded"),  # envs/occluded.py
    "Door": DOOR,
    # the target is the lever on the robot's side: Door_latch also holds the latch on the far face
    "DoorOccluded": dataclasses.replace(DOOR, robosuite_name="DoorOccluded",
                                        target_geoms=("Door_handle", "Door_handle_visual")),
}
# The occluded variants (envs/occluded.py): the EnvConfig field of their occluders, their robosuite class.
OCCLUDED = {"LiftOccluded": ("occlusion", lift_occluded_class), "DoorOccluded": ("door_occlusion", door_occluded_class)}
# The room of robosuite's arenas (floor and walls), which holds every camera.
ROOM = ((-2.1, -3.1, -0.05), (3.1, 3.1, 3.05))
# The entries of the proprio observation (robosuite's robot0_proprio-state of the Panda) that fix the robot's pose:
# joint angles with their cosines and sines (0:21), end-effector position and orientations (35:46), finger
# positions (46:48). The others are joint velocities (21:28, 48:50) and accelerations (28:35).
PROPRIO_POSE = (*range(0, 21), *range(35, 48))

# The entries of OSC_POSE's (dx, dy, dz, rx, ry, rz, gripper) that each env.actions choice drives.
ACTION_SPACES = {"all": None, "position_yaw": (0, 1, 2, 5, 6)}
HOLD_GAIN = 2.0  # rotation action per radian of error with which the environment holds the undriven rotations
CONTROLLERS = ("OSC_POSE", "OSC_POSITION", "JOINT_VELOCITY", "JOINT_POSITION", "IK_POSE")
NAMED_SETS = (3, 22)
MODEL_SEED = 0  # robosuite's generator while it builds the model
MIN_PIXELS = 4  # a viewpoint sees the target object when this many pixels of it are drawn


@dataclass
class EnvConfig:
    """Everything that defines an environment; each field is a command-line flag."""

    task: str = "Lift"
    views: str = "front"  # cameras and named sets, comma-separated ("front,22"), or a YAML/JSON file
    image_size: int = 64
    horizon: int = 500  # control steps at control_freq (500 = 25 s)
    action_repeat: int = 2
    control_freq: int = 20
    controller: str = "OSC_POSE"
    # Keep the end effector in the task's hand box (TaskSpec.hand_box, around the table): position
    # steps of the OSC controllers that would leave it stop at its faces. Off in robosuite.
    hand_box: bool = False
    # With hand_box: a reward of −penalty × the summed |shortening| of the hand's step (0..3 per control step),
    # so that pushing into a face, which does nothing, is not free either. info["task_reward"] keeps the task's.
    hand_box_penalty: float = 0.0
    # The agent's actions: "all" the controller's, or "position_yaw" (OSC_POSE only): hand position, turn about
    # the vertical and gripper (5 actions); the environment drives the other two rotations to hold the task's
    # hand_orientation (turned by the hand's current yaw).
    actions: str = "all"
    reward_shaping: bool = True
    hard_reset: bool = False  # False keeps resets at ~0.05 s; the door is still randomized
    render: RenderConfig = field(default_factory=RenderConfig)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)  # LiftOccluded's occluders
    door_occlusion: DoorOcclusionConfig = field(default_factory=DoorOcclusionConfig)  # DoorOccluded's

    def validate(self) -> None:
        task_spec(self.task)
        if self.occluded:
            self.occluders.validate()
        for key in ("image_size", "horizon", "action_repeat", "control_freq"):
            if getattr(self, key) <= 0:
                raise UserError(f"{key.replace('_', '-')} must be a positive integer (got {getattr(self, key)})")
        if self.controller not in CONTROLLERS:
            raise UserError(f"unknown controller '{self.controller}'; valid: {', '.join(CONTROLLERS)}")
        resolve_views(self.views, self.task)
        if self.hand_box_penalty < 0 or (self.hand_box_penalty and not self.hand_box):
            raise UserError(f"env.hand_box_penalty={self.hand_box_penalty}: must be >= 0, and needs env.hand_box")
        if self.actions not in ACTION_SPACES:
            raise UserError(f"env.actions={self.actions}: valid: {', '.join(ACTION_SPACES)}")
        if self.actions == "position_yaw" and self.controller != "OSC_POSE":
            raise UserError(f"env.actions=position_yaw needs controller OSC_POSE, not {self.controller}")
        if self.hand_box and self.controller not in ("OSC_POSE", "OSC_POSITION"):
            raise UserError(f"env.hand_box needs an OSC controller (OSC_POSE, OSC_POSITION), not {self.controller}")

    @property
    def occluded(self) -> bool:
        return self.task in OCCLUDED

    @property
    def occluders(self) -> OcclusionConfig | DoorOcclusionConfig:
        """The occluded task's occluder config (``occlusion`` or ``door_occlusion``)."""
        return getattr(self, OCCLUDED[self.task][0])


def task_spec(task: str) -> TaskSpec:
    if task not in TASKS:
        raise UserError(f"unknown task '{task}'; valid: {', '.join(TASKS)}")
    return TASKS[task]


def viewpoint_set(n: int, task: str) -> list[Viewpoint]:
    """The candidate set of N viewpoints around the task's workspace (N = 3 and 22 in the paper)."""
    spec = task_spec(task)
    return hemisphere(n, spec.lookat, spec.distance, prefix=f"v{n}_")


def resolve_views(views: str, task: str) -> list[Viewpoint]:
    """A views spec: a comma list of cameras (front, side, ...), named sets ('3', '22') and single
    candidates of a set ('v3_02'), or a file."""
    spec = views.strip()
    if spec.endswith((".json", ".yaml", ".yml")):
        return load_viewpoints(spec)
    out: list[Viewpoint] = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        if re.fullmatch(r"v\d+_\d+", item):  # one candidate of a named set, e.g. v3_02
            n, i = (int(x) for x in item[1:].split("_"))
            if n not in NAMED_SETS or i >= n:
                raise UserError(f"unknown candidate viewpoint '{item}': sets are {NAMED_SETS}, indices 0..N-1")
            out.append(viewpoint_set(n, task)[i])
        elif item.isdigit():
            if int(item) not in NAMED_SETS:
                raise UserError(f"unknown viewpoint set '{item}'; valid: {', '.join(map(str, NAMED_SETS))}, "
                                f"cameras ({', '.join(NAMED_CAMERAS)}) or a .yaml/.json file")
            out += viewpoint_set(int(item), task)
        else:
            out.append(Viewpoint(item, camera_name(item)))
    return out


def import_robosuite():
    """Import robosuite without its import-time chatter (macro-file and optional-package warnings)."""
    import contextlib
    import io

    logging.disable(logging.WARNING)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import robosuite
    finally:
        logging.disable(logging.NOTSET)
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    return robosuite


def controller_config(controller: str) -> dict:
    import_robosuite()
    from robosuite.controllers import load_composite_controller_config, load_part_controller_config

    config = load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = config["body_parts"]["right"]
    if controller != arm["type"]:
        arm = {**load_part_controller_config(default_controller=controller), "gripper": arm["gripper"]}
    config["body_parts"] = {"right": arm}  # a single Panda arm: drop the other parts' configs
    return config


@lru_cache(maxsize=4)
def _compiled(xml: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(xml)


class ViewEnv:
    """A robosuite task seen from ``viewpoints``: observations are images plus proprioception.

    ``step`` repeats the action ``action_repeat`` times (summing the reward); the episode is
    truncated after ``horizon`` control steps; it never terminates early, and ``info['success']``
    tells whether the task is solved.
    """

    def __init__(self, config: EnvConfig, viewpoints: list[Viewpoint] | None = None):
        config.validate()
        self.config = config
        self.spec = task_spec(config.task)
        self.viewpoints = resolve_views(config.views, config.task) if viewpoints is None else list(viewpoints)
        suite = import_robosuite()
        controllers = controller_config(config.controller)
        extra = {}
        if config.occluded:
            OCCLUDED[config.task][1]()  # registers the variant with robosuite
            extra["occlusion"] = config.occluders
        self._env = suite.make(
            self.spec.robosuite_name,
            robots="Panda",
            controller_configs=controllers,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            reward_shaping=config.reward_shaping,
            control_freq=config.control_freq,
            horizon=config.horizon,
            ignore_done=True,  # truncation is ours
            hard_reset=config.hard_reset,
            # robosuite draws model properties (Lift's cube size) from this generator while it builds
            # the model: a fixed seed gives every process the same scene; reset(seed) reseeds it.
            seed=MODEL_SEED,
            **extra,
        )
        self._renderer: ViewRenderer | None = None
        self._steps = 0
        self._needs_reset = True
        self.proprio_dim = self._env.observation_spec()["robot0_proprio-state"].shape[0]
        self._driven = ACTION_SPACES[config.actions]
        self._controller_dim = self._env.action_spec[0].shape[0]
        self.action_dim = self._controller_dim if self._driven is None else len(self._driven)
        arm = controllers["body_parts"]["right"]
        self._position_scale = np.asarray(arm["output_max"], np.float64)[:3] / arm["input_max"]  # metres per unit
        self._hand_box = np.asarray(self.spec.hand_box, np.float64)  # (2, 3): lower and upper corner
        # the body whose orientation robosuite reports as robot0_eef_quat, and the rotations the env holds
        self._hand_body = self._env.sim.model.body_name2id(self._env.robots[0].robot_model.eef_name["right"])
        self._hand_reference = np.asarray(self.spec.hand_orientation, np.float64)
        self._held = [] if self._driven is None else [i for i in (3, 4, 5) if i not in self._driven]
        if config.occluded:
            self._check_occluders()

    # -- simulator access ----------------------------------------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        return self._env.sim.model._model

    @property
    def data(self) -> mujoco.MjData:
        return self._env.sim.data._data

    @property
    def renderer(self) -> ViewRenderer:
        # A hard reset builds a new MjModel; the renderer must follow it.
        if self._renderer is None or self._renderer.model is not self.model:
            if self._renderer is not None:
                self._renderer.close()
            size = self.config.image_size
            self._renderer = ViewRenderer(self.model, size, size, self.config.render)
        return self._renderer

    @property
    def pose_entries(self) -> tuple[int, ...]:
        """Which entries of an OSC_POSE action (dx, dy, dz, rx, ry, rz, gripper) the agent's actions are."""
        if self.config.controller == "OSC_POSITION":
            return (0, 1, 2, 6)
        return tuple(range(7)) if self._driven is None else self._driven

    @property
    def max_steps(self) -> int:
        """Agent steps per episode."""
        return -(-self.config.horizon // self.config.action_repeat)

    def state(self) -> np.ndarray:
        return get_state(self.model, self.data)

    def state_layout(self) -> list[tuple[str, int]]:
        return state_layout(self.model)

    def render(self, viewpoints: list[Viewpoint] | None = None) -> np.ndarray:
        return self.renderer.render(self.data, self.viewpoints if viewpoints is None else viewpoints)

    def cameras(self, viewpoints: list[Viewpoint] | None = None) -> tuple[np.ndarray, np.ndarray]:
        return self.renderer.cameras(self.data, self.viewpoints if viewpoints is None else viewpoints)

    def episode_xml(self) -> str:
        """The MJCF of the current episode, with the poses this reset gave to bodies (the door)."""
        xml = self._env.model.get_xml()
        original, model = _compiled(xml), self.model
        moved = [
            b for b in range(1, model.nbody)
            if not (np.allclose(original.body_pos[b], model.body_pos[b], atol=0, rtol=0)
                    and np.allclose(original.body_quat[b], model.body_quat[b], atol=0, rtol=0))
        ]
        if not moved:
            return xml
        root = ET.fromstring(xml)
        bodies = {el.get("name"): el for el in root.iter("body")}
        for b in moved:
            el = bodies[model.body(b).name]
            for attr in ("euler", "axisangle", "xyaxes", "zaxis"):
                el.attrib.pop(attr, None)
            el.set("pos", " ".join(repr(float(x)) for x in model.body_pos[b]))
            el.set("quat", " ".join(repr(float(x)) for x in model.body_quat[b]))
        return ET.tostring(root, encoding="unicode")

    def target_geoms(self) -> np.ndarray:
        """Ids of the geoms of the task's target object (the cube, the door handle)."""
        root = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, self.spec.target_body)
        bodies = {root}
        for b in range(root + 1, self.model.nbody):
            if self.model.body_parentid[b] in bodies:
                bodies.add(b)
        ids = np.flatnonzero(np.isin(self.model.geom_bodyid, list(bodies)))
        if self.spec.target_geoms:
            ids = np.array([g for g in ids if self.model.geom(g).name in self.spec.target_geoms])
        return ids

    def task_obs(self) -> dict[str, np.ndarray]:
        """robosuite's low-dimensional observation of the current step (object and end-effector
        poses, joint states): for scripted experts, never shown to the agent."""
        return self._task_obs

    def target_visible(self, viewpoints: list[Viewpoint], min_pixels: int = MIN_PIXELS) -> np.ndarray:
        """(V,) bool: whether each viewpoint sees the target object in the current state."""
        target = self.target_geoms()
        return np.array([np.isin(self.renderer.segmentation(self.data, vp), target).sum() >= min_pixels
                         for vp in viewpoints])

    def visible_in(self, states: np.ndarray, viewpoints: list[Viewpoint]) -> np.ndarray:
        """(S, V) bool: ``target_visible`` in each of the simulator states (S, ·) of the episode just run (the
        env's model is still that episode's); the env is left in the last of them."""
        out = []
        for state in states:
            set_state(self.model, self.data, state)
            out.append(self.target_visible(viewpoints))
        return np.stack(out) if out else np.zeros((0, len(viewpoints)), bool)

    def _check_occluders(self) -> None:
        """A clear error when, in a reset state, no candidate of the named sets sees the target."""
        self.reset(seed=0)
        candidates = [vp for n in NAMED_SETS for vp in viewpoint_set(n, self.config.task)]
        if not self.target_visible(candidates).any():
            raise UserError(f"{self.config.task}: the occluders (env.{OCCLUDED[self.config.task][0]}) hide the "
                            f"{self.spec.target_body} "
                            f"from every candidate viewpoint of the sets {NAMED_SETS}; make them smaller")
        self._needs_reset = True

    # -- Gymnasium-style interface -------------------------------------------------------
    def _observe(self, obs: dict, render: bool = True) -> dict:
        # mj_step leaves body poses from before its integration; images must show the saved state.
        mujoco.mj_forward(self.model, self.data)
        self._task_obs = obs
        out = {"proprio": obs["robot0_proprio-state"].astype(np.float32)}
        if render:
            out["images"] = self.render() if self.viewpoints else \
                np.zeros((0, *([self.config.image_size] * 2), 3), np.uint8)
        return out

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        if seed is not None:
            # Reseed robosuite's generator in place: its samplers hold references to it.
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        obs = self._env.reset()
        self._steps, self._needs_reset = 0, False
        return self._observe(obs), {"success": bool(self._env._check_success())}

    def step(self, action, render: bool = True) -> tuple[dict, float, bool, bool, dict]:
        """One agent step; ``render=False`` leaves ``images`` out of the observation (and saves its cost)."""
        if self._needs_reset:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        action = np.clip(action, -1.0, 1.0)
        taken = action.copy()  # the agent's action as executed: its hand step as the hand box shortened it
        shortened = np.zeros(3)
        if self._driven is not None:
            full = np.zeros(self._controller_dim)
            full[list(self._driven)] = action
            action = full
        reward, penalty, success, blocked = 0.0, 0.0, False, False
        start = self._steps
        for _ in range(self.config.action_repeat):
            if self._driven is not None:
                action = self._hold_orientation(action)
            executed = self._in_hand_box(action) if self.config.hand_box else action
            if executed is not action:
                blocked = True
                penalty += self.config.hand_box_penalty * float(np.abs(action[:3] - executed[:3]).sum())
                shortened += action[:3] - executed[:3]
            obs, r, _, _ = self._env.step(executed)
            reward += float(r)
            self._steps += 1
            repeats = self._steps - start
            success = success or bool(self._env._check_success())
            if self._steps >= self.config.horizon:
                break
        taken[:3] -= shortened / repeats  # the first three actions are the hand's position step in every space
        truncated = self._steps >= self.config.horizon
        self._needs_reset = truncated
        # blocked: the hand box shortened the hand's step (at one of its faces the action has no effect)
        # executed: the action with its hand step averaged over the repeats as executed (env.hand_box)
        info = {"success": success, "blocked": blocked, "task_reward": reward, "executed": taken.astype(np.float32)}
        return self._observe(obs, render), reward - penalty, False, truncated, info

    def _hold_orientation(self, action: np.ndarray) -> np.ndarray:
        """The OSC_POSE action with the rotations the agent does not drive set to turn the hand toward the
        task's hand_orientation, yawed to the hand's current yaw."""
        body, held = self._hand_body, self._held
        quat = self.data.xquat[body][[1, 2, 3, 0]]  # MuJoCo's wxyz -> xyzw
        error = rotation_error(nearest_yawed(self._hand_reference, self.data.xmat[body].reshape(3, 3)), quat)
        action = action.copy()
        action[held] = np.clip(HOLD_GAIN * error[[i - 3 for i in held]], -1.0, 1.0)
        return action

    def _in_hand_box(self, action: np.ndarray) -> np.ndarray:
        """The action with its position step shortened so that the goal stays in the hand box (the
        robot base's axes, the frame of OSC steps, are the world's in these tasks)."""
        eef = self.data.site_xpos[self._eef_site]
        step = action[:3] * self._position_scale
        goal = np.clip(eef + step, *self._hand_box)
        if np.array_equal(goal, eef + step):
            return action
        return np.concatenate([np.clip((goal - eef) / self._position_scale, -1.0, 1.0), action[3:]])

    @property
    def _eef_site(self) -> int:
        return self._env.robots[0].eef_site_id["right"]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()
