"""The simulation tasks: scenes that compile and step cleanly, stage checks on hand-placed states,
physics that honours the tolerances, and seeded randomisation within the stated ranges."""

from __future__ import annotations

import asyncio
import math

import mujoco
import numpy as np
import pytest

from copilot.clock import SimClock
from copilot.errors import ConfigError
from sim.mujoco_follower import MujocoFollower
from sim.mujoco_scene import SceneConfig
from sim.tasks import TASKS, make_task
from sim.tasks.base import Placement, Task
from sim.tasks.cubes import COLOURS
from tests.conftest import robot

NAMES = list(TASKS)


def scene(name: str) -> tuple[Task, MujocoFollower]:
    """A task built around the Panda follower, attached, in its rest layout of seed 0."""
    task = make_task(name)
    f = MujocoFollower(robot("panda"), scene=SceneConfig(extend=task), realtime=False, clock=SimClock(start_ns=0))
    asyncio.run(f.connect())
    task.attach(f.model, f.layout)
    task.reset(f.data, np.random.default_rng(0))
    return task, f


def place(task: Task, f: MujocoFollower, **moves: tuple[float, float, float] | Placement) -> None:
    """Put bodies by hand: a Placement (rest on the table) or an (x, y, z) position (a free object,
    upright, at yaw 0); everything else where seed 0 puts it."""
    layout = task.sample(np.random.default_rng(0))
    for name, m in moves.items():
        layout[name] = m if isinstance(m, Placement) else Placement(x=m[0], y=m[1], yaw=0.0)
    task.place(f.data, layout)
    data, model = f.data, f.model
    for name, m in moves.items():
        if not isinstance(m, Placement):
            b = task.body(name)
            adr = model.jnt_qposadr[model.body_jntadr[b]]
            data.qpos[adr : adr + 3] = m
    mujoco.mj_forward(model, data)


def arm_at(task: Task, f: MujocoFollower, tcp: tuple[float, float, float], gripper: float) -> None:
    """The arm with its fingertips at ``tcp`` [m], pointing down, the gripper at ``gripper``."""
    from sim.experiment import Rig, RigConfig

    rig = Rig(task.name, RigConfig(start_tcp=(tcp[0], tcp[1], tcp[2] - task.table_z)))
    f.set_state(rig.start_q, gripper)


def warnings(f: MujocoFollower) -> int:
    return int(f.data.warning.number.sum())


# --------------------------------------------------------------------------------- scenes
@pytest.mark.parametrize("name", NAMES)
def test_scene_compiles_and_steps_without_warning(name: str) -> None:
    task, f = scene(name)
    assert task.gripper is not None and len(task.gripper.fingers) == 2
    assert {"agentview", "wrist"} <= {f.model.camera(i).name for i in range(f.model.ncam)}
    start = {n: task.pos(f.data, n) for n in task.objects}
    state = f.step(1500)  # 1.5 s with the arm holding its pose
    assert state.fault is None
    assert warnings(f) == 0
    for n, p in start.items():
        # Objects rest where they were put: nothing falls through the table or is thrown.
        assert np.linalg.norm(task.pos(f.data, n) - p) < 0.003, n
        assert task.tilt(f.data, n) < 0.05, n
    assert task.stages(f.data) == (False, False)
    extra = task.extra(f.data)
    assert extra.shape == (len(task.extra_names),) and np.all(np.isfinite(extra))


@pytest.mark.parametrize("name", NAMES)
def test_relative_state_is_the_way_from_the_fingertips_to_each_tracked_body(name: str) -> None:
    task, f = scene(name)
    arm_at(task, f, (0.45, 0.05, task.table_z + 0.15), 0.0)
    plain, rel = task.observed(f.data, False), task.observed(f.data, True)
    assert np.array_equal(plain, task.extra(f.data)) and task.observed_names(False) == task.extra_names
    assert task.tracked
    names = task.observed_names(True)
    assert rel.shape == (len(names),) == (len(task.extra_names) + 3 * len(task.tracked),)
    tcp = task.tcp(f.data)
    assert np.linalg.norm(tcp - (0.45, 0.05, task.table_z + 0.15)) < 0.002  # where the arm was put
    for i, body in enumerate(task.tracked):
        k = len(task.extra_names) + 3 * i
        assert names[k] == f"{body}_to_tcp_x"
        assert np.allclose(rel[k : k + 3], task.pos(f.data, body) - tcp)
    # The world part is still the task's extra(), and moving the arm changes only the relative part.
    arm_at(task, f, (0.55, -0.05, task.table_z + 0.10), 1.0)
    moved = task.observed(f.data, True)
    assert np.allclose(moved[: len(task.extra_names)], plain)
    assert not np.allclose(moved[len(task.extra_names) :], rel[len(task.extra_names) :])


def test_gripper_is_found_from_the_scene_layout() -> None:
    task, f = scene("can")
    g = task.gripper
    assert g is not None
    # The TCP is midway between the fingertips, ahead of the hand; the palm behind it.
    assert g.tcp[2] > 0.08 and abs(g.tcp[0]) < 1e-6 and abs(g.tcp[1]) < 1e-6
    assert abs(abs(g.closing_axis[1]) - 1.0) < 1e-6
    assert 0.005 < g.reach < 0.02 and 0.02 < g.palm < 0.06


def test_unknown_task_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="can, square, cubes, hanoi"):
        make_task("stack")


def test_attach_to_another_tasks_scene_is_a_clear_error() -> None:
    task = make_task("can")
    _, f = scene("square")
    with pytest.raises(ConfigError, match="no body 'can'.*built with this task"):
        task.attach(f.model, f.layout)


def test_a_scene_built_elsewhere_with_a_preset_layout() -> None:
    # As in a realtime follower: a copy of the task builds the scene in the physics process, with
    # the layout in the model; this process attaches a task of its own to the model it gets back.
    builder = make_task("hanoi")
    layout = builder.sample(np.random.default_rng(4))
    builder.preset(layout)
    f = MujocoFollower(robot("panda"), scene=SceneConfig(extend=builder), realtime=False, clock=SimClock(start_ns=0))
    asyncio.run(f.connect())
    task = make_task("hanoi").attach(f.model, f.layout)
    assert task.objects == ("disk",) and task.fixtures == ("tower",)
    disk = task.pos(f.data, "disk")
    assert disk[:2] == pytest.approx([layout["disk"].x, layout["disk"].y])
    assert task.pos(f.data, "tower")[1] == pytest.approx(layout["tower"].y)
    assert task.stages(f.data) == (False, False)


# --------------------------------------------------------------------------- stage checks
def test_can_stages_on_hand_placed_states() -> None:
    task, f = scene("can")
    c = task.config  # type: ignore[attr-defined]
    z0 = task.table_z + c.half_height
    # In the gripper and 5 cm up: stage 1.
    place(task, f, can=(0.5, 0.1, z0 + 0.05))
    arm_at(task, f, (0.5, 0.1, z0 + 0.05 + 0.01), gripper=(0.04 - c.radius + 0.001) / 0.04)
    assert task.in_gripper(f.data, "can")
    assert task.stages(f.data) == (True, False)
    # In the gripper but on the table: not lifted, not stage 1.
    place(task, f, can=(0.5, 0.1, z0))
    arm_at(task, f, (0.5, 0.1, z0 + 0.01), gripper=(0.04 - c.radius + 0.001) / 0.04)
    assert task.in_gripper(f.data, "can") and not task.stages(f.data)[0]
    # Standing in the bin, let go: stage 2; held over the bin: not yet.
    bx, by = c.bin_xy
    arm_at(task, f, (0.3, 0.3, 0.3), gripper=0.0)
    place(task, f, can=Placement(x=bx + 0.03, y=by - 0.02))
    task.place(f.data, task.sample(np.random.default_rng(0)) | {"can": Placement(x=bx + 0.03, y=by - 0.02)})
    b = task.body("can")
    f.data.qpos[f.model.jnt_qposadr[f.model.body_jntadr[b]] + 2] += c.bin_floor
    mujoco.mj_forward(f.model, f.data)
    assert task.stages(f.data) == (False, True)
    # Beside the bin: no.
    place(task, f, can=Placement(x=bx, y=by + c.bin_inner + 0.05))
    assert task.stages(f.data) == (False, False)


@pytest.mark.parametrize("name, obj", [("square", "nut"), ("hanoi", "disk")])
def test_an_upright_object_lying_tipped_over_is_reported(name: str, obj: str) -> None:
    task, f = scene(name)
    arm_at(task, f, (0.3, 0.3, 0.3), gripper=0.0)
    assert task.tipped(f.data) is None  # the rest layout: upright
    b = task.body(obj)
    adr = f.model.jnt_qposadr[f.model.body_jntadr[b]]
    tilt = 1.2  # rad about x
    f.data.qpos[adr + 3 : adr + 7] = [math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0]
    mujoco.mj_forward(f.model, f.data)
    assert task.tipped(f.data) == obj
    assert make_task("cubes").upright == ()  # a cube rests on any face
    assert make_task("can").upright == ()  # a can on its side is pinched across its middle


def test_square_nut_counts_only_when_fully_down_on_the_peg() -> None:
    task, f = scene("square")
    c = task.config  # type: ignore[attr-defined]
    px, py = c.peg_xy
    h = task.table_z + 0.5 * c.thickness
    for yaw in (0.0, math.pi / 2, -math.pi / 2):  # a square fits four ways
        place(task, f, nut=Placement(x=px, y=py, yaw=yaw))
        assert task.stages(f.data)[1], yaw
    place(task, f, nut=(px, py, task.table_z + c.peg_height + 0.5 * c.thickness))  # resting on the top
    assert not task.stages(f.data)[1]
    place(task, f, nut=(px, py, h + 0.03))  # on the peg, 3 cm up: not fully down
    assert not task.stages(f.data)[1]
    place(task, f, nut=Placement(x=px + 0.08, y=py))  # beside it
    assert not task.stages(f.data)[1]


def test_square_nut_slides_down_the_peg_when_aligned_and_not_when_turned() -> None:
    task, f = scene("square")
    c = task.config  # type: ignore[attr-defined]
    px, py = c.peg_xy
    top = task.table_z + c.peg_height
    arm_at(task, f, (0.3, 0.3, 0.3), gripper=0.0)
    place(task, f, nut=(px + 0.002, py - 0.002, top + 0.012))
    f.step(1500)
    assert task.stages(f.data)[1] and warnings(f) == 0
    # Turned by 45 degrees the square hole does not pass the square peg.
    layout = task.sample(np.random.default_rng(0)) | {"nut": Placement(x=px, y=py, yaw=math.pi / 4)}
    task.place(f.data, layout)
    adr = f.model.jnt_qposadr[f.model.body_jntadr[task.body("nut")]]
    f.data.qpos[adr + 2] = top + 0.012
    mujoco.mj_forward(f.model, f.data)
    f.step(1500)
    assert not task.stages(f.data)[1]
    assert task.pos(f.data, "nut")[2] > top


def test_cubes_need_every_cube_in_its_own_container() -> None:
    task, f = scene("cubes")
    c = task.config  # type: ignore[attr-defined]
    layout = task.sample(np.random.default_rng(3))
    for k in COLOURS:
        box = layout[f"{k}_box"]
        layout[f"{k}_cube"] = Placement(x=box.x + 0.01, y=box.y - 0.01, yaw=0.3)
    task.place(f.data, layout)
    for k in COLOURS:
        b = task.body(f"{k}_cube")
        f.data.qpos[f.model.jnt_qposadr[f.model.body_jntadr[b]] + 2] += c.box_floor
    mujoco.mj_forward(f.model, f.data)
    assert task.stages(f.data)[1]
    assert task.sorted_cubes(f.data) == [True, True, True]  # type: ignore[attr-defined]
    # Swap red and green: two cubes in the wrong containers.
    pr, pg = task.pos(f.data, "red_cube"), task.pos(f.data, "green_cube")
    for name, p in (("red_cube", pg), ("green_cube", pr)):
        adr = f.model.jnt_qposadr[f.model.body_jntadr[task.body(name)]]
        f.data.qpos[adr : adr + 3] = p
    mujoco.mj_forward(f.model, f.data)
    assert not task.stages(f.data)[1]
    assert task.sorted_cubes(f.data) == [False, False, True]  # type: ignore[attr-defined]


def _pole_penetration(task: Task, f: MujocoFollower) -> float:
    """Deepest penetration between the disk and the tower's pole now [m] (0 when apart)."""
    pole = mujoco.mj_name2id(f.model, mujoco.mjtObj.mjOBJ_GEOM, "tower_pole")
    disk = task.body("disk")
    deepest = 0.0
    for i in range(f.data.ncon):
        g1, g2 = f.data.contact.geom[i]
        bodies = {f.model.geom_bodyid[g1], f.model.geom_bodyid[g2]}
        if pole in (g1, g2) and disk in bodies:
            deepest = max(deepest, -float(f.data.contact.dist[i]))
    return deepest


def test_hanoi_hole_leaves_the_pole_one_millimetre_of_play() -> None:
    task, f = scene("hanoi")
    c = task.config  # type: ignore[attr-defined]
    assert 2 * c.hole_radius == pytest.approx(0.0156) and 2 * c.pole_radius == pytest.approx(0.0136)
    arm_at(task, f, (0.3, 0.3, 0.3), gripper=0.0)
    tower = task.pos(f.data, "tower")
    threaded = task.pole_top - 0.01  # type: ignore[attr-defined]
    for off in (0.0, 0.0005, 0.0009):
        place(task, f, disk=(tower[0] + off, tower[1], threaded))
        assert _pole_penetration(task, f) < 1e-4, off
    for off in (0.0013, 0.002, 0.003):
        # Off by more than the play, the pole would have to be inside the ring's wall.
        place(task, f, disk=(tower[0] + off, tower[1], threaded))
        assert _pole_penetration(task, f) == pytest.approx(off - 0.001, abs=2e-4), off


def test_hanoi_disk_drops_onto_the_stack_when_centred_and_sits_on_the_pole_when_not() -> None:
    task, f = scene("hanoi")
    c = task.config  # type: ignore[attr-defined]
    arm_at(task, f, (0.3, 0.3, 0.3), gripper=0.0)
    tower = task.pos(f.data, "tower")
    above = task.pole_top + c.disk_half + 0.003  # type: ignore[attr-defined]
    place(task, f, disk=(tower[0] + 0.0006, tower[1], above))
    f.step(1500)
    assert task.stages(f.data) == (False, True)
    assert task.pos(f.data, "disk")[2] == pytest.approx(task.table_z + c.rest_on_stack, abs=0.003)
    assert warnings(f) == 0
    place(task, f, disk=(tower[0] + 0.005, tower[1], above))  # on the pole's rim
    f.step(1500)
    assert not task.stages(f.data)[1]
    assert task.pos(f.data, "disk")[2] > task.pole_top  # type: ignore[attr-defined]


def test_hanoi_disk_in_the_gripper_is_stage_one() -> None:
    task, f = scene("hanoi")
    c = task.config  # type: ignore[attr-defined]
    z = task.table_z + c.disk_half + 0.05
    place(task, f, disk=(0.5, 0.12, z))
    arm_at(task, f, (0.5, 0.12, z + 0.004), gripper=(0.04 - c.disk_radius + 0.001) / 0.04)
    assert task.stages(f.data) == (True, False)


# ------------------------------------------------------------------------- randomisation
@pytest.mark.parametrize("name", NAMES)
def test_reset_is_reproducible_from_its_seed(name: str) -> None:
    task, f = scene(name)
    a = task.reset(f.data, np.random.default_rng(11))
    qa = f.data.qpos.copy()
    b = task.reset(f.data, np.random.default_rng(11))
    assert a == b
    np.testing.assert_array_equal(qa, f.data.qpos)
    assert task.reset(f.data, np.random.default_rng(12)) != a


def _draws(name: str, n: int = 300) -> list[dict[str, Placement]]:
    task = make_task(name)
    return [task.sample(np.random.default_rng(s)) for s in range(n)]


def test_cubes_layouts_cover_45_by_35_cm_without_overlap() -> None:
    task = make_task("cubes")
    c = task.config  # type: ignore[attr-defined]
    assert c.area.x[1] - c.area.x[0] == pytest.approx(0.45) and c.area.y[1] - c.area.y[0] == pytest.approx(0.35)
    xs, ys = [], []
    for layout in _draws("cubes"):
        assert set(layout) == {f"{k}_{o}" for k in COLOURS for o in ("cube", "box")}
        for n, p in layout.items():
            assert c.area.contains(p.x, p.y), (n, p)
            xs.append(p.x)
            ys.append(p.y)
        items = list(layout.items())
        for i, (n1, p1) in enumerate(items):
            for n2, p2 in items[i + 1 :]:
                gap = math.hypot(p1.x - p2.x, p1.y - p2.y) - task._footprint(n1) - task._footprint(n2)  # type: ignore[attr-defined]
                assert gap >= c.gap - 1e-9, (n1, n2)
    # The draws do spread over the whole area.
    assert max(xs) - min(xs) > 0.4 and max(ys) - min(ys) > 0.3


def test_hanoi_tower_moves_along_a_3_cm_line() -> None:
    draws = _draws("hanoi")
    tx = {round(d["tower"].x, 9) for d in draws}
    ty = [d["tower"].y for d in draws]
    assert len(tx) == 1
    assert max(ty) - min(ty) == pytest.approx(0.03, abs=0.002) and max(ty) - min(ty) <= 0.03


@pytest.mark.parametrize("name", ["can", "square", "hanoi"])
def test_object_spawn_within_its_region(name: str) -> None:
    task = make_task(name)
    obj = task.config.spawn  # type: ignore[attr-defined]
    key = {"can": "can", "square": "nut", "hanoi": "disk"}[name]
    for layout in _draws(name):
        assert obj.contains(layout[key].x, layout[key].y)
    if name == "square":
        yaws = [d["nut"].yaw for d in _draws(name)]
        assert max(map(abs, yaws)) <= task.config.yaw_range  # type: ignore[attr-defined]


# ----------------------------------------------------------------------------- the plan
@pytest.mark.parametrize("name", NAMES)
def test_expert_plan_starts_with_a_grasp_of_the_right_object(name: str) -> None:
    task, f = scene(name)
    plan = task.plan(f.data)
    assert plan.index == 0 and plan.stage == 0 and plan.key.startswith("grasp:")
    labels = [w.label for w in plan.waypoints]
    assert labels == ["over", "above", "align", "descend", "close", "lift"]
    alphas = {w.label: w.alpha for w in plan.waypoints}
    assert alphas["over"] == 2.0 and alphas["align"] == 0.5  # coarse transport, fine alignment
    target = next(w for w in plan.waypoints if w.label == "close").target
    first = task.objects[0] if name != "cubes" else "red_cube"
    # The grasp is over the object (the nut's is over its handle) and never below the fingertips' floor.
    assert np.linalg.norm(target[:2] - task.pos(f.data, first)[:2]) < (0.07 if name == "square" else 1e-6)
    assert target[2] >= task.lowest_tcp() - 1e-9
