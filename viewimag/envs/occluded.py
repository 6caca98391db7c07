"""Occluded task variants: where the viewpoint decides.

``LiftOccluded`` is Lift with visual-only panels (no collision, not in any observation vector)
and the cube placed anywhere on a wider patch of the table, on either side of a gap:

- a *front wall* between the front camera and the table hides the cube from the front view
  (and from any low viewpoint on the front side);
- a *divider* standing on the table along the x axis (y = 0) hides the cube from viewpoints on
  the other side of it: the cube on the −y side is seen from the −y side only, and vice versa;
- with ``cross`` (the default), a second divider along the y axis (x = 0) does the same in x.

So no fixed viewpoint sees the cube in every state, while in almost every state one candidate
does, and which one depends on the state. Every size and place is a field of ``OcclusionConfig``
(metres, world frame; the table top is at z = 0.8).

``DoorOccluded`` is Door with a visual-only *slotted wall* in a vertical plane between the robot's
side of the room and the door's handle face, placed anew along x at every reset (the door keeps
robosuite's placement, where the scripted expert opens it). The handle on the robot's side (the
lever, the target) is seen only through the slot: by parallax each viewpoint sees through it a
different stretch of the door, so which viewpoint sees the lever depends on where the slot stands
and how far the door is open. A roof on the wall's top edge hides the lever from above, and an end
wall in front of the door from the front cameras. Its sizes and places are the
fields of ``DoorOcclusionConfig``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache

from viewimag.errors import UserError

TABLE_TOP = 0.8
PANEL_RGBA = "0.35 0.38 0.42 1"


def panel(name: str, centre, half) -> dict[str, str]:
    """An occluder as MJCF geom attributes: a box drawn in the visual group, colliding with nothing."""
    return {"name": name, "type": "box", "pos": " ".join(map(str, centre)), "size": " ".join(map(str, half)),
            "rgba": PANEL_RGBA, "contype": "0", "conaffinity": "0", "group": "1", "mass": "0"}


@dataclass
class OcclusionConfig:
    front_wall_x: float = 0.25  # the front wall's plane, between the table centre and the front camera
    front_wall_top: float = 1.25  # height of its top edge
    front_wall_width: float = 0.45  # half-width (along y)
    divider_top: float = 1.3  # height of the dividers' top edge (above the lifted cube and the hand box)
    divider_length: float = 0.3  # half-length (along x)
    cross: bool = True  # a second divider along y (x = 0): the cube stands in one of four quadrants
    thickness: float = 0.004  # half-thickness of both panels
    cube_x: float = 0.15  # the cube's centre is drawn uniformly in |x| <= cube_x (cube_gap <= |x| with cross) ...
    cube_y: float = 0.2  # ... and cube_gap <= |y| <= cube_y
    cube_gap: float = 0.05

    def validate(self) -> None:
        for key in ("front_wall_width", "divider_length", "thickness", "cube_x", "cube_y"):
            if getattr(self, key) <= 0:
                raise UserError(f"env.occlusion.{key}={getattr(self, key)}: must be > 0")
        limit = min(self.cube_x, self.cube_y) if self.cross else self.cube_y
        if not 0 <= self.cube_gap < limit:
            raise UserError(f"env.occlusion.cube_gap={self.cube_gap}: must be in [0, {limit}) (cube_x, cube_y)")
        for key in ("front_wall_top", "divider_top"):
            if getattr(self, key) <= TABLE_TOP:
                raise UserError(f"env.occlusion.{key}={getattr(self, key)}: must be above the table top ({TABLE_TOP})")
        if self.front_wall_x <= self.cube_x:
            raise UserError(f"env.occlusion.front_wall_x={self.front_wall_x} stands where the cube may be "
                            f"(|x| <= cube_x={self.cube_x})")

    def panels(self) -> list[dict[str, str]]:
        wall_h = (self.front_wall_top - TABLE_TOP) / 2
        div_h = (self.divider_top - TABLE_TOP) / 2
        panels = [
            panel("occluder_front_wall", (self.front_wall_x, 0.0, TABLE_TOP + wall_h),
                  (self.thickness, self.front_wall_width, wall_h)),
            panel("occluder_divider", (0.0, 0.0, TABLE_TOP + div_h), (self.divider_length, self.thickness, div_h)),
        ]
        if self.cross:
            panels.append(panel("occluder_cross", (0.0, 0.0, TABLE_TOP + div_h),
                                (self.thickness, self.divider_length, div_h)))
        return panels


@cache
def lift_occluded_class():
    """robosuite's Lift with the occluders and the split placement (registered with robosuite on
    first use, so that ``suite.make("LiftOccluded", ...)`` builds it)."""
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.utils.placement_samplers import UniformRandomSampler

    class SplitSampler(UniformRandomSampler):
        """Uniform over the two strips gap <= |y| <= y_max (and, with ``cross``, gap <= |x| <= x_max)."""

        def __init__(self, gap: float, cross: bool, **kwargs):
            self.gap, self.cross = gap, cross
            super().__init__(**kwargs)

        def _split(self, limit: float) -> float:
            side = 1.0 if self.rng.uniform() < 0.5 else -1.0
            return side * self.rng.uniform(self.gap, limit)

        def _sample_x(self, object_horizontal_radius):
            if self.cross:
                return self._split(self.x_range[1])
            return super()._sample_x(object_horizontal_radius)

        def _sample_y(self, object_horizontal_radius):
            return self._split(self.y_range[1])

    class LiftOccluded(Lift):
        def __init__(self, *args, occlusion: OcclusionConfig | None = None, **kwargs):
            self.occlusion = occlusion or OcclusionConfig()
            super().__init__(*args, **kwargs)

        def _load_model(self):
            super()._load_model()
            o = self.occlusion
            self.placement_initializer = SplitSampler(
                gap=o.cube_gap, cross=o.cross, name="ObjectSampler", mujoco_objects=self.cube,
                x_range=[-o.cube_x, o.cube_x], y_range=[-o.cube_y, o.cube_y], rotation=None,
                ensure_object_boundary_in_range=False,
                ensure_valid_placement=True, reference_pos=self.table_offset, z_offset=0.01, rng=self.rng)
            for attrs in o.panels():
                self.model.worldbody.append(ET.Element("geom", attrs))

    return LiftOccluded


@dataclass
class DoorOcclusionConfig:
    # the slotted wall's plane (world y), between the robot's side and the handle face; the lever of a
    # door opened 0.35 rad reaches y = -0.12
    wall_y: float = -0.05
    wall_bottom: float = 0.75
    wall_top: float = 1.6
    slot_x: float = -0.1  # the slot's mean centre (world x; the lever's centre is at x = -0.094)
    slot_range: float = 0.175  # at every reset the slot's centre is drawn uniformly in slot_x +- slot_range
    slot_width: float = 0.05  # the slot's half-width
    wall_back: float = 0.6  # the wall's length behind the slot (towards the robot, -x) ...
    wall_front: float = 0.8  # ... and in front of it (past the door, towards the front camera)
    roof_depth: float = 0.5  # a roof on the wall's top edge and an end wall, reaching this far over the door
    end_x: float = 0.35  # the end wall's plane (world x), between the door and the front camera
    thickness: float = 0.004

    def validate(self) -> None:
        for key in ("slot_width", "thickness", "wall_back", "wall_front"):
            if getattr(self, key) <= 0:
                raise UserError(f"env.door_occlusion.{key}={getattr(self, key)}: must be > 0")
        if self.slot_range < 0:
            raise UserError(f"env.door_occlusion.slot_range={self.slot_range}: must be >= 0")
        if self.roof_depth <= 0:
            raise UserError(f"env.door_occlusion.roof_depth={self.roof_depth}: must be > 0")
        if not self.slot_x + self.slot_range + self.slot_width < self.end_x <= \
                self.slot_x - self.slot_range + self.wall_front:
            raise UserError(f"env.door_occlusion.end_x={self.end_x}: must lie in front of every slot and within "
                            f"the wall (slot_x + slot_range + slot_width .. slot_x - slot_range + wall_front)")
        if self.wall_top <= self.wall_bottom:
            raise UserError(f"env.door_occlusion.wall_top={self.wall_top}: must be above "
                            f"wall_bottom={self.wall_bottom}")
        if min(self.wall_back, self.wall_front) <= self.slot_width:
            raise UserError(f"env.door_occlusion: wall_back and wall_front must be longer than "
                            f"slot_width={self.slot_width}")

    def wall(self) -> list[dict[str, str]]:
        """The wall's two panels on either side of the slot, in the frame of the slot's centre."""
        h, w = (self.wall_top - self.wall_bottom) / 2, self.slot_width
        return [panel(name, (sign * (length + w) / 2, 0.0, 0.0), ((length - w) / 2, self.thickness, h))
                for name, sign, length in (("occluder_wall_back", -1, self.wall_back),
                                           ("occluder_wall_front", 1, self.wall_front))]

    def enclosure(self) -> list[dict[str, str]]:
        """A roof over the door from the wall's top edge (hides the lever from above) and an end wall
        in front of the door (from the front cameras, which would look between the wall and the door)."""
        back = self.slot_x - self.slot_range - self.wall_back
        y, half_y = self.wall_y - self.roof_depth / 2, self.roof_depth / 2
        z, half_z = (self.wall_top + self.wall_bottom) / 2, (self.wall_top - self.wall_bottom) / 2
        return [panel("occluder_roof", ((back + self.end_x) / 2, y, self.wall_top),
                      ((self.end_x - back) / 2, half_y, self.thickness)),
                panel("occluder_end", (self.end_x, y, z), (self.thickness, half_y, half_z))]


@cache
def door_occluded_class():
    """robosuite's Door with the slotted wall, a mocap body (its place is in every saved state) moved
    at every reset (registered with robosuite on first use, so that ``suite.make("DoorOccluded", ...)``
    builds it)."""
    from robosuite.environments.manipulation.door import Door

    class DoorOccluded(Door):
        def __init__(self, *args, occlusion: DoorOcclusionConfig | None = None, **kwargs):
            self.occlusion = occlusion or DoorOcclusionConfig()
            super().__init__(*args, **kwargs)

        def _load_model(self):
            super()._load_model()
            o = self.occlusion
            wall = ET.Element("body", {"name": "occluder_wall", "mocap": "true",
                                       "pos": f"{o.slot_x} {o.wall_y} {(o.wall_top + o.wall_bottom) / 2}"})
            for attrs in o.wall():
                wall.append(ET.Element("geom", attrs))
            self.model.worldbody.append(wall)
            for attrs in o.enclosure():
                self.model.worldbody.append(ET.Element("geom", attrs))

        def _reset_internal(self):
            super()._reset_internal()
            o = self.occlusion
            mocap = self.sim.model.body_mocapid[self.sim.model.body_name2id("occluder_wall")]
            self.sim.data.mocap_pos[mocap][0] = o.slot_x + self.rng.uniform(-o.slot_range, o.slot_range)
            self.sim.forward()

    return DoorOccluded
