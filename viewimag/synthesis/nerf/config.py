"""The NeRF's architecture and sampling settings (saved in every checkpoint)."""

from __future__ import annotations

from dataclasses import dataclass

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass
class NerfConfig:
    latent_dim: int = 256
    encoder_depth: int = 32
    plane_res: int = 32
    plane_channels: int = 16
    hidden: int = 128
    pos_freqs: int = 4
    dir_freqs: int = 2
    workspace_samples: int = 32
    room_samples: int = 32
    room_res: tuple[int, int, int] = (96, 112, 56)  # x, y, z cells of the static room grid
    pixel_channels: int = 16  # pixel-aligned features read from the input views (0: none)
    # Add the step's proprioception (joint angles, gripper, end-effector pose: robosuite's robot0_proprio-state,
    # which the environment gives beside the camera) to z: the arm's pose without inferring it from one view.
    # Off: the paper's encoder (the cpu training preset turns it on).
    proprio: bool = False
    workspace: Box = ((-0.7, -0.8, 0.75), (0.4, 0.45, 1.7))
    room: Box = ((-2.1, -3.1, -0.05), (3.1, 3.1, 3.05))
