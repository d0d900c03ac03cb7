"""Tower of Hanoi insertion (the paper's real-world task, in simulation): a disk with a 15.6 mm hole
onto a 13.6 mm pole, the tower placed at random along a 3 cm line.

The tower (a base, two larger disks already on it and the pole) is a fixture; the blue disk lies
flat at a random place on the table. The disk is a ring of box segments whose inner faces are
7.8 mm from its axis, so the pole (a cylinder of radius 6.8 mm) passes only within 1 mm of centred:
the tolerance of the paper's disk. Stage 1: the disk is pinched and lifted. Stage 2: the disk is
down on the pole (threaded, resting on the stack).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from copilot.errors import ConfigError
from sim.tasks.base import FloatArray, Placement, Plan, Region, Task

__all__ = ["HanoiConfig", "HanoiTask"]


@dataclass(frozen=True, kw_only=True)
class HanoiConfig:
    """Geometry and randomisation of the insertion.

    Attributes:
        hole_radius: radius of the disk's hole (to its inner faces) [m]: 15.6 mm / 2.
        pole_radius: radius of the pole [m]: 13.6 mm / 2.
        disk_radius: outer radius of the disk [m].
        disk_half: half the disk's thickness [m].
        segments: box segments of the ring.
        disk_mass: mass of the disk [kg].
        pole_height: pole height above the tower's base [m].
        base_half: half the thickness of the tower's base [m].
        stack: (radius, half thickness) of each disk already on the tower, bottom first [m].
        tower_x: the tower's x [m].
        tower_y: the line the tower is drawn on, in y (3 cm long) [m].
        spawn: where the blue disk's centre is drawn [m].
        lift: stage 1 needs the disk this far above where it lay [m].
    """

    hole_radius: float = 0.0078
    pole_radius: float = 0.0068
    disk_radius: float = 0.03
    disk_half: float = 0.008
    segments: int = 16
    disk_mass: float = 0.04
    pole_height: float = 0.09
    base_half: float = 0.006
    stack: tuple[tuple[float, float], ...] = ((0.045, 0.008), (0.038, 0.008))
    tower_x: float = 0.56
    tower_y: tuple[float, float] = (-0.195, -0.165)
    spawn: Region = Region(x=(0.44, 0.6), y=(0.06, 0.2))
    lift: float = 0.03

    def __post_init__(self) -> None:
        if not (0 < self.pole_radius < self.hole_radius < self.disk_radius):
            raise ConfigError(
                f"HanoiConfig: need 0 < pole_radius < hole_radius < disk_radius, got "
                f"{self.pole_radius}, {self.hole_radius}, {self.disk_radius}"
            )
        if self.segments < 8:
            raise ConfigError(f"HanoiConfig.segments must be >= 8, got {self.segments}")
        for name in ("disk_half", "disk_mass", "pole_height", "base_half", "lift"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"HanoiConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.tower_y[1] >= self.tower_y[0]:
            raise ConfigError(f"HanoiConfig.tower_y must be (low, high), got {self.tower_y}")

    @property
    def rest_on_stack(self) -> float:
        """Height of the blue disk's centre above the table when it rests on the stack [m]."""
        return 2 * self.base_half + sum(2 * h for _, h in self.stack) + self.disk_half


class HanoiTask(Task):
    """Put the blue disk on the tower's pole."""

    name = "hanoi"
    stage_names = ("grasp", "insert")
    extra_names = ("disk_x", "disk_y", "disk_z", "disk_tilt", "tower_x", "tower_y")
    tracked = ("disk", "tower")
    stage_limits_s = (10.0, 12.0)
    demo_limit_s = 40.0
    upright = ("disk",)

    def __init__(self, config: HanoiConfig | None = None) -> None:
        super().__init__()
        self.config = config or HanoiConfig()

    @property
    def workspace(self) -> Region:
        c = self.config
        return Region(
            x=(min(c.spawn.x[0], c.tower_x), max(c.spawn.x[1], c.tower_x)),
            y=(min(c.spawn.y[0], c.tower_y[0]), max(c.spawn.y[1], c.tower_y[1])),
        )

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        disk = self.add_object(spec, "disk", c.disk_half)
        # Segments sized for the outer rim overlap at the inside; their inner faces stay at
        # hole_radius from the axis, so the hole is a regular polygon of that inradius.
        half_w = c.disk_radius * math.tan(math.pi / c.segments)
        radial = 0.5 * (c.disk_radius - c.hole_radius)
        mid = 0.5 * (c.disk_radius + c.hole_radius)
        for i in range(c.segments):
            a = 2 * math.pi * i / c.segments
            self.object_geom(
                disk,
                name=f"disk_seg{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[radial, half_w, c.disk_half],
                pos=[mid * math.cos(a), mid * math.sin(a), 0.0],
                quat=[math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)],
                mass=c.disk_mass / c.segments,
                rgba=[0.15, 0.35, 0.85, 1.0],
            )
        tower = self.add_fixture(spec, "tower")
        cyl = mujoco.mjtGeom.mjGEOM_CYLINDER
        self.fixture_geom(
            tower,
            name="tower_base",
            type=cyl,
            size=[0.06, c.base_half, 0.0],
            pos=[0.0, 0.0, c.base_half],
            rgba=[0.55, 0.4, 0.25, 1.0],
        )
        z = 2 * c.base_half
        for k, (r, h) in enumerate(c.stack):
            self.fixture_geom(
                tower,
                name=f"tower_disk{k}",
                type=cyl,
                size=[r, h, 0.0],
                pos=[0.0, 0.0, z + h],
                rgba=[[0.85, 0.2, 0.2, 1.0], [0.95, 0.75, 0.15, 1.0]][k % 2],
            )
            z += 2 * h
        self.fixture_geom(
            tower,
            name="tower_pole",
            type=cyl,
            size=[c.pole_radius, 0.5 * c.pole_height, 0.0],
            pos=[0.0, 0.0, 2 * c.base_half + 0.5 * c.pole_height],
            rgba=[0.55, 0.4, 0.25, 1.0],
        )

    def sample(self, rng: np.random.Generator) -> dict[str, Placement]:
        c = self.config
        x, y = c.spawn.draw(rng)
        yaw = float(rng.uniform(-math.pi, math.pi))
        ty = float(rng.uniform(*c.tower_y))
        return {"disk": Placement(x=x, y=y, yaw=yaw), "tower": Placement(x=c.tower_x, y=ty)}

    # ------------------------------------------------------------------ checks
    @property
    def pole_top(self) -> float:
        """Height of the pole's top [m]."""
        c = self.config
        return self.table_z + 2 * c.base_half + c.pole_height

    def off_axis(self, data: mujoco.MjData) -> float:
        """Horizontal distance of the disk's centre from the pole's axis [m]."""
        return float(np.linalg.norm(self.pos(data, "disk")[:2] - self.pos(data, "tower")[:2]))

    def threaded(self, data: mujoco.MjData, depth: float) -> bool:
        """The pole passes through the disk's hole and the disk is ``depth`` [m] below the pole's top."""
        c = self.config
        play = (c.hole_radius - c.pole_radius) / math.cos(math.pi / c.segments) + 0.002
        return self.off_axis(data) <= play and self.pos(data, "disk")[2] + c.disk_half <= self.pole_top - depth

    def stages(self, data: mujoco.MjData) -> tuple[bool, bool]:
        c = self.config
        down = self.pos(data, "disk")[2] <= self.table_z + c.rest_on_stack + 0.01
        return (
            self.grasped_and_lifted(data, "disk", c.lift),
            self.threaded(data, 0.02) and down and not self.in_gripper(data, "disk"),
        )

    def extra(self, data: mujoco.MjData) -> FloatArray:
        return np.concatenate([self.pos(data, "disk"), [self.tilt(data, "disk")], self.pos(data, "tower")[:2]])

    # ------------------------------------------------------------------ the expert
    def plan(self, data: mujoco.MjData) -> Plan:
        c = self.config
        if self.stages(data)[1]:
            return Plan(key="done", index=2, stage=1)
        holding = self.carried(data, "disk")
        if holding or self.threaded(data, 0.0):
            t = self.pos(data, "tower")
            # Align with the disk's bottom 3 mm above the pole's top, thread it 1.5 cm onto the pole,
            # then let go: it slides down the pole.
            z = self.pole_top - 0.015 + c.disk_half
            return Plan(
                key="place:disk",
                index=1,
                stage=1,
                waypoints=self.put("disk", t[0], t[1], z, fine=0.0006, clearance=0.03, align=0.018),
            )
        d = self.grounded(data, "disk")
        z = self.grasp_height(d[2], d[2] + c.disk_half)
        return Plan(key="grasp:disk", index=0, stage=0, waypoints=self.pick(d[0], d[1], z))
