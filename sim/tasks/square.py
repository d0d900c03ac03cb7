"""Square-nut assembly (robomimic's NutAssembly square, rebuilt): grasp the nut by its handle, put it
fully down on the square peg.

The nut is a square ring with a handle, lying flat at a random place and yaw. Stage 1: the handle is
pinched between the fingers and the nut lifted. Stage 2: the nut is down on the peg (its hole around
the peg, resting near the table). The hole leaves a few millimetres of play around the peg, and the
nut must be turned so that its square lines up with the peg's (any of four ways).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from copilot.errors import ConfigError
from sim.tasks.base import FloatArray, Placement, Plan, Region, Task, wrap_angle

__all__ = ["SquareConfig", "SquareTask"]


@dataclass(frozen=True, kw_only=True)
class SquareConfig:
    """Geometry and randomisation of the nut task.

    Attributes:
        peg_half: half-width of the square peg [m].
        peg_height: peg height above the table [m].
        peg_xy: where the peg stands [m].
        hole_half: half-width of the nut's square hole [m].
        ring_half: half-width of the nut's outside [m].
        thickness: nut thickness [m].
        handle_length: length of the handle beyond the ring [m].
        handle_half_width: half the handle's width (what the fingers pinch) [m].
        mass: nut mass [kg].
        spawn: where the nut's centre is drawn [m].
        yaw_range: the nut's yaw is drawn in +-this [rad].
        lift: stage 1 needs the nut this far above where it lay [m].
        down: stage 2 needs the nut within this of the table [m].
    """

    peg_half: float = 0.0125
    peg_height: float = 0.1
    peg_xy: tuple[float, float] = (0.55, -0.2)
    hole_half: float = 0.0175
    ring_half: float = 0.032
    thickness: float = 0.012
    handle_length: float = 0.055
    handle_half_width: float = 0.008
    mass: float = 0.08
    spawn: Region = Region(x=(0.44, 0.58), y=(0.04, 0.2))
    yaw_range: float = math.pi / 4
    lift: float = 0.03
    down: float = 0.012

    def __post_init__(self) -> None:
        if not (0 < self.peg_half < self.hole_half < self.ring_half):
            raise ConfigError(
                f"SquareConfig: need 0 < peg_half < hole_half < ring_half, got "
                f"{self.peg_half}, {self.hole_half}, {self.ring_half}"
            )
        for name in ("peg_height", "thickness", "handle_length", "handle_half_width", "mass", "lift", "down"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"SquareConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.yaw_range <= math.pi:
            raise ConfigError(f"SquareConfig.yaw_range must be in [0, pi], got {self.yaw_range}")

    @property
    def handle_offset(self) -> float:
        """Distance from the nut's centre to the middle of the handle [m]."""
        return self.ring_half + 0.5 * self.handle_length


class SquareTask(Task):
    """Put the square nut on the square peg."""

    name = "square"
    stage_names = ("grasp", "insert")
    extra_names = ("nut_x", "nut_y", "nut_z", "nut_cos", "nut_sin", "nut_tilt", "peg_x", "peg_y")
    tracked = ("nut", "peg")
    stage_limits_s = (12.0, 12.0)
    demo_limit_s = 35.0
    upright = ("nut",)

    def __init__(self, config: SquareConfig | None = None) -> None:
        super().__init__()
        self.config = config or SquareConfig()

    @property
    def workspace(self) -> Region:
        c = self.config
        px, py = c.peg_xy
        r = c.handle_offset + c.ring_half
        return Region(
            x=(min(c.spawn.x[0], px) - r, max(c.spawn.x[1], px) + r), y=(min(c.spawn.y[0], py) - r, max(c.spawn.y[1], py) + r)
        )

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        h = 0.5 * c.thickness
        nut = self.add_object(spec, "nut", h)
        colour = [0.72, 0.55, 0.2, 1.0]
        box = mujoco.mjtGeom.mjGEOM_BOX
        wall = 0.5 * (c.ring_half - c.hole_half)
        mid = 0.5 * (c.ring_half + c.hole_half)
        m = c.mass / 6.0  # six boxes; the handle counts double (it is longer)
        for i, (x, y, sx, sy) in enumerate(
            (
                (mid, 0.0, wall, c.ring_half),
                (-mid, 0.0, wall, c.ring_half),
                (0.0, mid, c.hole_half, wall),
                (0.0, -mid, c.hole_half, wall),
            )
        ):
            self.object_geom(nut, name=f"nut_side{i}", type=box, size=[sx, sy, h], pos=[x, y, 0.0], mass=m, rgba=colour)
        self.object_geom(
            nut,
            name="nut_handle",
            type=box,
            size=[0.5 * c.handle_length, c.handle_half_width, h],
            pos=[c.handle_offset, 0.0, 0.0],
            mass=2 * m,
            rgba=colour,
        )
        peg = self.add_fixture(spec, "peg", 0.5 * c.peg_height)
        self.fixture_geom(
            peg, name="peg_geom", type=box, size=[c.peg_half, c.peg_half, 0.5 * c.peg_height], rgba=[0.45, 0.45, 0.5, 1.0]
        )

    def sample(self, rng: np.random.Generator) -> dict[str, Placement]:
        c = self.config
        x, y = c.spawn.draw(rng)
        yaw = float(rng.uniform(-c.yaw_range, c.yaw_range))
        return {"nut": Placement(x=x, y=y, yaw=yaw), "peg": Placement(x=c.peg_xy[0], y=c.peg_xy[1])}

    # ------------------------------------------------------------------ checks
    def _handle(self, data: mujoco.MjData) -> FloatArray:
        """The middle of the handle, at most as high as when the nut lies on the table [m]."""
        m = data.xmat[self.body("nut")].reshape(3, 3)
        return self.grounded(data, "nut") + m[:, 0] * self.config.handle_offset

    def _on_peg(self, data: mujoco.MjData, height: float) -> bool:
        """The nut's centre is within the hole's play of the peg's axis and below ``height`` [m]."""
        c = self.config
        nut, peg = self.pos(data, "nut"), self.pos(data, "peg")
        play = (c.hole_half - c.peg_half) * math.sqrt(2) + 0.002
        return float(np.linalg.norm(nut[:2] - peg[:2])) <= play and nut[2] <= self.table_z + height

    def stages(self, data: mujoco.MjData) -> tuple[bool, bool]:
        c = self.config
        return (self.grasped_and_lifted(data, "nut", c.lift), self._on_peg(data, 0.5 * c.thickness + c.down))

    def extra(self, data: mujoco.MjData) -> FloatArray:
        yaw = self.yaw(data, "nut")
        peg = self.pos(data, "peg")
        return np.concatenate([self.pos(data, "nut"), [math.cos(yaw), math.sin(yaw), self.tilt(data, "nut")], peg[:2]])

    # ------------------------------------------------------------------ the expert
    def plan(self, data: mujoco.MjData) -> Plan:
        c = self.config
        if self.stages(data)[1]:
            return Plan(key="done", index=2, stage=1)
        nut_yaw = self.yaw(data, "nut")
        holding = self.carried(data, "nut")
        peg = self.pos(data, "peg")
        top = self.table_z + c.peg_height
        if holding or self._on_peg(data, c.peg_height + 0.03):
            # Turn the gripper so that the nut's square lines up with the peg's (the nearest of four).
            turn = wrap_angle(-nut_yaw, math.pi / 2)
            yaw = self.closing_yaw(data) + turn
            return Plan(
                key="place:nut",
                index=1,
                stage=1,
                waypoints=self.put(
                    "nut",
                    peg[0],
                    peg[1],
                    top - 0.015,
                    yaw=yaw,
                    fine=0.0025,
                    clearance=0.04,
                    align=0.015 + 0.5 * c.thickness + 0.004,
                ),
            )
        handle = self._handle(data)
        # The fingers close across the handle: the closing axis is the nut's y axis.
        yaw = nut_yaw + math.pi / 2
        z = self.grasp_height(handle[2], handle[2] + 0.5 * c.thickness)
        return Plan(key="grasp:nut", index=0, stage=0, waypoints=self.pick(handle[0], handle[1], z, yaw=yaw))
