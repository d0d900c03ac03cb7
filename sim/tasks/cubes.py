"""Cube sorting (the paper's real-world task, in simulation): three coloured cubes into the three
containers of their colours, all six objects placed at random over a 45 x 35 cm area.

Stage 1: the first cube (red) is pinched and lifted. Stage 2: every cube is in its container. The
wide randomisation is the point: the policy meets layouts the demonstrations seldom covered. The
expert sorts red, green, blue in that order, always the first cube not yet in its container.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from copilot.errors import ConfigError
from sim.tasks.base import FloatArray, Placement, Plan, Region, Task, add_open_box, inside_box, wrap_angle

__all__ = ["CubesConfig", "CubesTask", "COLOURS"]

COLOURS: dict[str, list[float]] = {
    "red": [0.85, 0.15, 0.12, 1.0],
    "green": [0.15, 0.7, 0.2, 1.0],
    "blue": [0.15, 0.3, 0.85, 1.0],
}


@dataclass(frozen=True, kw_only=True)
class CubesConfig:
    """Geometry and randomisation of cube sorting.

    Attributes:
        area: where the centres of all six objects are drawn (45 x 35 cm) [m].
        cube_half: half the cube's edge [m].
        cube_mass: mass of a cube [kg].
        box_inner: half-width of a container's inside [m].
        box_wall: wall thickness [m].
        box_height: wall height [m].
        box_floor: floor thickness [m].
        gap: least free distance between the footprints of two objects [m] (room for the fingers).
        max_draws: draws of a layout before giving up (a fixed bound keeps resets reproducible).
        lift: stage 1 needs the cube this far above where it lay [m].
    """

    area: Region = Region(x=(0.30, 0.75), y=(-0.175, 0.175))
    cube_half: float = 0.02
    cube_mass: float = 0.06
    box_inner: float = 0.045
    box_wall: float = 0.006
    box_height: float = 0.04
    box_floor: float = 0.006
    gap: float = 0.025
    max_draws: int = 10_000
    lift: float = 0.03

    def __post_init__(self) -> None:
        for name in ("cube_half", "cube_mass", "box_inner", "box_wall", "box_height", "box_floor", "gap", "lift"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"CubesConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.box_inner <= self.cube_half * math.sqrt(2):
            raise ConfigError("CubesConfig.box_inner must fit a cube turned by 45 degrees")
        if self.max_draws < 1:
            raise ConfigError(f"CubesConfig.max_draws must be >= 1, got {self.max_draws}")


class CubesTask(Task):
    """Sort three cubes into the containers of their colours."""

    name = "cubes"
    stage_names = ("grasp", "sort")
    extra_names = tuple(
        [f"{c}_cube_{k}" for c in COLOURS for k in ("x", "y", "z", "c4", "s4")]
        + [f"{c}_box_{k}" for c in COLOURS for k in ("x", "y")]
    )
    tracked = tuple(f"{c}_cube" for c in COLOURS) + tuple(f"{c}_box" for c in COLOURS)
    stage_limits_s = (10.0, 40.0)
    demo_limit_s = 75.0

    def __init__(self, config: CubesConfig | None = None) -> None:
        super().__init__()
        self.config = config or CubesConfig()

    @property
    def workspace(self) -> Region:
        return self.config.area

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        for colour, rgba in COLOURS.items():
            cube = self.add_object(spec, f"{colour}_cube", c.cube_half)
            self.object_geom(
                cube,
                name=f"{colour}_cube_geom",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[c.cube_half] * 3,
                mass=c.cube_mass,
                rgba=rgba,
            )
            box = self.add_fixture(spec, f"{colour}_box")
            add_open_box(
                self,
                box,
                inner=c.box_inner,
                wall=c.box_wall,
                height=c.box_height,
                floor=c.box_floor,
                rgba=[0.5 * v for v in rgba[:3]] + [1.0],
            )

    def _footprint(self, name: str) -> float:
        """Radius of a circle around an object's footprint [m]."""
        c = self.config
        if name.endswith("_box"):
            return (c.box_inner + c.box_wall) * math.sqrt(2)
        return c.cube_half * math.sqrt(2)

    def sample(self, rng: np.random.Generator) -> dict[str, Placement]:
        """Containers first, then cubes, each drawn until it clears everything placed before it."""
        c = self.config
        names = [f"{k}_box" for k in COLOURS] + [f"{k}_cube" for k in COLOURS]
        for _ in range(c.max_draws):
            placed: dict[str, Placement] = {}
            for n in names:
                x, y = c.area.draw(rng)
                ok = all(
                    math.hypot(x - p.x, y - p.y) >= self._footprint(n) + self._footprint(m) + c.gap for m, p in placed.items()
                )
                if not ok:
                    break
                yaw = float(rng.uniform(-math.pi / 4, math.pi / 4)) if n.endswith("_cube") else 0.0
                placed[n] = Placement(x=x, y=y, yaw=yaw)
            if len(placed) == len(names):
                return placed
        raise ConfigError(f"cubes: no layout with {c.gap} m gaps found in {c.max_draws} draws; widen the area")

    # ------------------------------------------------------------------ checks
    def _in_box(self, data: mujoco.MjData, colour: str, above: float) -> bool:
        c = self.config
        top = self.table_z + c.box_floor + c.cube_half + above
        return inside_box(self.pos(data, f"{colour}_cube"), self.pos(data, f"{colour}_box"), c.box_inner, 0.5 * c.cube_half, top)

    def sorted_cubes(self, data: mujoco.MjData) -> list[bool]:
        """For each colour in order: its cube is in its container and let go."""
        return [self._in_box(data, k, 0.01) and not self.in_gripper(data, f"{k}_cube") for k in COLOURS]

    def stages(self, data: mujoco.MjData) -> tuple[bool, bool]:
        return (self.grasped_and_lifted(data, "red_cube", self.config.lift), all(self.sorted_cubes(data)))

    def extra(self, data: mujoco.MjData) -> FloatArray:
        out = []
        for k in COLOURS:
            yaw = self.yaw(data, f"{k}_cube")
            out += [*self.pos(data, f"{k}_cube"), math.cos(4 * yaw), math.sin(4 * yaw)]
        for k in COLOURS:
            out += list(self.pos(data, f"{k}_box")[:2])
        return np.asarray(out, dtype=np.float64)

    # ------------------------------------------------------------------ the expert
    def plan(self, data: mujoco.MjData) -> Plan:
        c = self.config
        done = self.sorted_cubes(data)
        if all(done):
            return Plan(key="done", index=2 * len(done), stage=1)
        i = done.index(False)
        colour = list(COLOURS)[i]
        cube = f"{colour}_cube"
        p = self.grounded(data, cube)
        holding = self.carried(data, cube)
        stage = 0 if i == 0 and not holding and not self._in_box(data, colour, 0.1) else 1
        if holding or self._in_box(data, colour, 0.1):
            b = self.pos(data, f"{colour}_box")
            low = self.table_z + c.box_floor + c.cube_half + 0.01
            return Plan(
                key=f"place:{colour}",
                index=2 * i + 1,
                stage=stage,
                waypoints=self.put(cube, b[0], b[1], low, clearance=c.box_height + 0.02),
            )
        # Close across two faces: the nearest of the cube's four face directions.
        face = self.yaw(data, cube) + math.pi / 2
        yaw = self.closing_yaw(data) + wrap_angle(face - self.closing_yaw(data), math.pi / 2)
        z = self.grasp_height(p[2], p[2] + c.cube_half)
        return Plan(key=f"grasp:{colour}", index=2 * i, stage=stage, waypoints=self.pick(p[0], p[1], z, yaw=yaw))
