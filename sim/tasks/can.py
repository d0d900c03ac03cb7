"""Can pick-and-place (robomimic's PickPlaceCan, rebuilt): grasp a can, place it in the target bin.

The can stands upright somewhere in a rectangle beside the bin. Stage 1: the can is pinched between
the fingers and lifted. Stage 2: the can is inside the bin and let go. A cylinder gripped off its
axis turns in the fingers while it is carried, which is where the policy's stage-2 failures come
from, as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from copilot.errors import ConfigError
from sim.tasks.base import FloatArray, Placement, Plan, Region, Task, add_open_box, inside_box

__all__ = ["CanConfig", "CanTask"]


@dataclass(frozen=True, kw_only=True)
class CanConfig:
    """Geometry and randomisation of the can task.

    Attributes:
        radius: can radius [m].
        half_height: half the can's height [m].
        mass: can mass [kg].
        spawn: where the can's centre is drawn, uniformly [m].
        bin_xy: centre of the target bin [m].
        bin_inner: half-width of the bin's inside [m].
        bin_wall: wall thickness [m].
        bin_height: wall height above the table [m].
        bin_floor: floor thickness [m].
        lift: stage 1 needs the can this far above where it stood [m].
    """

    radius: float = 0.031
    half_height: float = 0.045
    mass: float = 0.12
    spawn: Region = Region(x=(0.40, 0.64), y=(0.02, 0.26))
    bin_xy: tuple[float, float] = (0.52, -0.22)
    bin_inner: float = 0.08
    bin_wall: float = 0.01
    bin_height: float = 0.07
    bin_floor: float = 0.01
    lift: float = 0.03

    def __post_init__(self) -> None:
        for name in ("radius", "half_height", "mass", "bin_inner", "bin_wall", "bin_height", "bin_floor", "lift"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"CanConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.bin_inner <= self.radius:
            raise ConfigError(f"CanConfig.bin_inner ({self.bin_inner}) must exceed the can radius ({self.radius})")


class CanTask(Task):
    """Pick the can and place it in the bin."""

    name = "can"
    stage_names = ("grasp", "place")
    extra_names = ("can_x", "can_y", "can_z", "can_axis_x", "can_axis_y", "can_axis_z", "bin_x", "bin_y")
    tracked = ("can", "bin")
    stage_limits_s = (10.0, 10.0)
    demo_limit_s = 30.0
    upright = ()  # a can lying on its side is still pinched across its middle

    def __init__(self, config: CanConfig | None = None) -> None:
        super().__init__()
        self.config = config or CanConfig()

    @property
    def workspace(self) -> Region:
        c = self.config
        bx, by = c.bin_xy
        r = c.bin_inner + c.bin_wall
        return Region(
            x=(min(c.spawn.x[0], bx - r), max(c.spawn.x[1], bx + r)), y=(min(c.spawn.y[0], by - r), max(c.spawn.y[1], by + r))
        )

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        can = self.add_object(spec, "can", c.half_height)
        self.object_geom(
            can,
            name="can_geom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[c.radius, c.half_height, 0.0],
            mass=c.mass,
            rgba=[0.75, 0.12, 0.1, 1.0],
        )
        bin_ = self.add_fixture(spec, "bin")
        add_open_box(
            self, bin_, inner=c.bin_inner, wall=c.bin_wall, height=c.bin_height, floor=c.bin_floor, rgba=[0.3, 0.45, 0.7, 1.0]
        )

    def sample(self, rng: np.random.Generator) -> dict[str, Placement]:
        x, y = self.config.spawn.draw(rng)
        yaw = float(rng.uniform(-math.pi, math.pi))
        bx, by = self.config.bin_xy
        return {"can": Placement(x=x, y=y, yaw=yaw), "bin": Placement(x=bx, y=by)}

    # ------------------------------------------------------------------ checks
    def _in_bin(self, data: mujoco.MjData, margin: float, above: float) -> bool:
        """The can's centre is over the bin's inside, less than ``above`` [m] higher than when it
        stands on the bin's floor (lying down it is lower still)."""
        c = self.config
        top = self.table_z + c.bin_floor + c.half_height + above
        return inside_box(self.pos(data, "can"), self.pos(data, "bin"), c.bin_inner, margin, top)

    def stages(self, data: mujoco.MjData) -> tuple[bool, bool]:
        grasped = self.grasped_and_lifted(data, "can", self.config.lift)
        placed = self._in_bin(data, margin=0.5 * self.config.radius, above=0.02) and not self.in_gripper(data, "can")
        return grasped, placed

    def extra(self, data: mujoco.MjData) -> FloatArray:
        axis = data.xmat[self.body("can")].reshape(3, 3)[:, 2]
        b = self.pos(data, "bin")
        return np.concatenate([self.pos(data, "can"), axis, b[:2]])

    # ------------------------------------------------------------------ the expert
    def plan(self, data: mujoco.MjData) -> Plan:
        c = self.config
        can, b = self.grounded(data, "can"), self.pos(data, "bin")
        if self.stages(data)[1]:
            return Plan(key="done", index=2, stage=1)
        holding = self.carried(data, "can")
        # Over the bin (released or about to be) the place phase goes on, so a can falling into
        # the bin after the gripper opened is not taken for a can to grasp again.
        if holding or self._in_bin(data, margin=0.0, above=0.15):
            # The bin is wide: the placement is coarse work at alpha 2.0.
            low = self.table_z + c.bin_floor + c.half_height + 0.025
            return Plan(
                key="place:can", index=1, stage=1, waypoints=self.put("can", b[0], b[1], low, clearance=c.bin_height + 0.02)
            )
        if self.tilt(data, "can") > math.pi / 4:
            # Knocked over: grasp across the lying can, the fingers closing across its axis.
            axis = data.xmat[self.body("can")].reshape(3, 3)[:, 2]
            yaw = math.atan2(axis[1], axis[0]) + math.pi / 2
            z = self.grasp_height(can[2], can[2] + c.radius)
            return Plan(key="grasp:can", index=0, stage=0, waypoints=self.pick(can[0], can[1], z, yaw=yaw))
        z = self.grasp_height(can[2], can[2] + c.half_height)
        return Plan(key="grasp:can", index=0, stage=0, waypoints=self.pick(can[0], can[1], z))
