"""The hand's orientation: the rotation that turns it into a wanted one, and a reference turned to its yaw (what
``env.actions=position_yaw`` holds and what the scripted experts steer by)."""

from __future__ import annotations

import mujoco
import numpy as np


def rotation_error(target: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (world frame) that turns the frame with orientation ``quat_xyzw`` into ``target`` (3×3)."""
    current, wanted, diff, err = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(wanted, target.flatten())
    current[:] = quat_xyzw[[3, 0, 1, 2]]  # robosuite's xyzw -> MuJoCo's wxyz
    inverse = np.zeros(4)
    mujoco.mju_negQuat(inverse, current)
    mujoco.mju_mulQuat(diff, wanted, inverse)
    mujoco.mju_quat2Vel(err, diff, 1.0)
    return err


def nearest_yawed(reference: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The turn of ``reference`` (3×3) about the world's z axis closest to ``current``: Rz(θ)·reference with θ
    maximising trace(Rz(θ)ᵀ·current·referenceᵀ)."""
    m = current @ reference.T
    theta = np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1])
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ reference
