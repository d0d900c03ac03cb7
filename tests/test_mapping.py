"""Tests of the leader-to-follower workspace map (copilot.mapping)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from copilot.errors import ConfigError, CopilotError, MappingError
from copilot.geometry import Pose, is_rotation, matrix_from_quat
from copilot.mapping import LeaderFollowerMap, OrientationMap, WorkspaceBox, WorkspaceMap

EXACT = 1e-12  # round-trip tolerance [m] / [-]
FIXED = 1e-9  # "the follower target does not move" [m]

# ---------------------------------------------------------------- strategies

_unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(_unit, _unit, _unit).map(np.array)
alphas = st.floats(0.1, 5.0, allow_nan=False, allow_infinity=False)
# Quaternions well away from zero norm, so normalising them is well conditioned.
quats = st.tuples(_unit, _unit, _unit, _unit).filter(lambda q: np.linalg.norm(q) > 0.1)
rotations = quats.map(matrix_from_quat)
angles = st.floats(-math.pi, math.pi, allow_nan=False, allow_infinity=False)
axes = vec3.filter(lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))


def rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` [rad] about unit ``axis``, via a quaternion."""
    return matrix_from_quat(np.r_[math.cos(angle / 2), math.sin(angle / 2) * np.asarray(axis)])


@st.composite
def workspace_maps(draw: st.DrawFn) -> WorkspaceMap:
    return WorkspaceMap(alpha=draw(alphas), c_l=draw(vec3), c_t=draw(vec3), alignment=draw(rotations))


def close(a: object, b: object, atol: float = EXACT) -> None:
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0.0, atol=atol)


REFLECTION = np.diag([1.0, 1.0, -1.0])
SCALED = 2.0 * np.eye(3)
NOT_3X3 = np.zeros((2, 3))
WITH_NAN = np.array([[1.0, 0.0, 0.0], [0.0, np.nan, 0.0], [0.0, 0.0, 1.0]])
BAD_ROTATIONS = {"reflection": REFLECTION, "scaled": SCALED, "2x3": NOT_3X3, "nan": WITH_NAN}

# ---------------------------------------------------------------- position map


@settings(max_examples=200)
@given(m=workspace_maps(), x=vec3)
def test_position_round_trip_both_ways(m: WorkspaceMap, x: np.ndarray) -> None:
    close(m.to_leader(m.to_follower(x)), x)
    close(m.to_follower(m.to_leader(x)), x)


@given(alpha=alphas, c_l=vec3, c_t=vec3, x_l=vec3)
def test_identity_alignment_is_the_papers_map(alpha, c_l, c_t, x_l) -> None:
    m = WorkspaceMap(alpha=alpha, c_l=c_l, c_t=c_t)
    close(m.to_follower(x_l), alpha * (x_l - c_l) + c_t)
    close(m.to_leader(x_l), (x_l - c_t) / alpha + c_l)


@given(m=workspace_maps(), x_l=vec3)
def test_alignment_rotates_the_leader_offset(m: WorkspaceMap, x_l: np.ndarray) -> None:
    close(m.to_follower(x_l), m.alpha * m.alignment @ (x_l - m.c_l) + m.c_t)


def test_centre_maps_to_centre_and_axes_follow_alignment() -> None:
    yaw90 = rot_about(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    m = WorkspaceMap(alpha=2.0, c_l=[0.1, 0.0, 0.2], c_t=[0.5, 0.0, 0.3], alignment=yaw90)
    close(m.to_follower([0.1, 0.0, 0.2]), [0.5, 0.0, 0.3])
    # 1 cm along leader +x is 2 cm along follower +y when the follower base is yawed by 90 degrees.
    close(m.to_follower([0.11, 0.0, 0.2]), [0.5, 0.02, 0.3])


def test_to_follower_accepts_lists_and_returns_float_vectors() -> None:
    m = WorkspaceMap(alpha=1.5, c_l=[0, 0, 0], c_t=[1, 2, 3])
    out = m.to_follower([1, 1, 1])
    assert out.dtype == np.float64 and out.shape == (3,)
    close(out, [2.5, 3.5, 4.5])


# ---------------------------------------------------------------- alpha change and drift


def test_alpha_2_to_half_to_2_keeps_target_fixed() -> None:
    m = WorkspaceMap(alpha=2.0, c_l=[0.0, 0.0, 0.1], c_t=[0.5, 0.0, 0.4], alignment=rot_about([0, 0, 1], 0.7))
    x1 = np.array([0.03, -0.02, 0.12])
    fine = m.with_alpha(0.5, x1)
    close(fine.to_follower(x1), m.to_follower(x1), FIXED)
    assert fine.alpha == 0.5
    close(fine.c_t_config, m.c_t, 0.0)
    assert fine.drift == pytest.approx(np.linalg.norm(fine.c_t - fine.c_t_config), abs=1e-15)
    assert fine.drift > 1e-3  # the centre really moved
    # Switching back at the same leader position undoes the re-anchoring.
    back_here = fine.with_alpha(2.0, x1)
    close(back_here.to_follower(x1), m.to_follower(x1), FIXED)
    assert back_here.drift < FIXED
    # The operator moves the hand at alpha 0.5, then switches back: the target stays where it is.
    x2 = np.array([-0.01, 0.04, 0.09])
    coarse = fine.with_alpha(2.0, x2)
    close(coarse.to_follower(x2), fine.to_follower(x2), FIXED)
    close(coarse.c_t_config, m.c_t, 0.0)
    assert coarse.drift == pytest.approx(np.linalg.norm(coarse.c_t - m.c_t), abs=1e-15)


@given(m=workspace_maps(), steps=st.lists(st.tuples(alphas, vec3), min_size=1, max_size=6))
def test_any_alpha_sequence_keeps_each_target_fixed(m: WorkspaceMap, steps) -> None:
    c_t_config = m.c_t_config
    for alpha, x_l in steps:
        before = m.to_follower(x_l)
        m = m.with_alpha(alpha, x_l)
        close(m.to_follower(x_l), before, FIXED)
        assert m.alpha == alpha
        close(m.c_t_config, c_t_config, 0.0)
        assert m.drift == pytest.approx(float(np.linalg.norm(m.c_t - c_t_config)), abs=1e-15)
    close(m.to_leader(m.to_follower(steps[-1][1])), steps[-1][1])  # inverse still exact after re-anchoring
    centred = m.recentred()
    assert centred.drift == 0.0
    close(centred.c_t, c_t_config, 0.0)
    assert centred.alpha == m.alpha


def test_with_alpha_keeps_box_and_alignment() -> None:
    box = WorkspaceBox(lo=[-1, -1, 0], hi=[1, 1, 1])
    align = rot_about([1, 0, 0], 0.3)
    m = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0.5], alignment=align, box=box)
    m = m.with_alpha(3.0, [0.1, 0, 0])
    assert m.box is box
    close(m.alignment, align)


def test_c_t_config_defaults_to_c_t_and_can_be_given() -> None:
    m = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0.4, 0.0, 0.2])
    close(m.c_t_config, m.c_t, 0.0)
    assert m.drift == 0.0
    m2 = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0.4, 0.0, 0.2], c_t_config=[0.4, 0.3, 0.2])
    assert m2.drift == pytest.approx(0.3)
    close(m2.recentred().c_t, [0.4, 0.3, 0.2], 0.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_with_alpha_rejects_bad_alpha(bad: float) -> None:
    m = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0])
    with pytest.raises(MappingError, match="alpha"):
        m.with_alpha(bad, [0.0, 0.0, 0.0])


def test_with_alpha_rejects_bad_leader_position() -> None:
    m = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0])
    with pytest.raises(MappingError, match="x_l"):
        m.with_alpha(2.0, [0.0, math.nan, 0.0])
    with pytest.raises(MappingError, match="x_l"):
        m.with_alpha(2.0, [0.0, 0.0])


# ---------------------------------------------------------------- workspace box


def test_box_contains_clamps_and_has_volume() -> None:
    box = WorkspaceBox(lo=[0.0, -0.5, 0.1], hi=[1.0, 0.5, 0.4])
    assert box.volume == pytest.approx(1.0 * 1.0 * 0.3)
    assert box.contains([0.5, 0.0, 0.2])
    assert box.contains([1.0, 0.5, 0.4])  # faces count as inside
    assert not box.contains([1.0 + 1e-6, 0.0, 0.2])
    assert box.contains([1.0 + 1e-6, 0.0, 0.2], tol=1e-5)
    assert not box.contains([0.5, math.nan, 0.2])
    close(box.clamp([0.5, 0.0, 0.2]), [0.5, 0.0, 0.2], 0.0)  # inside: unchanged
    close(box.clamp([0.5, 2.0, 0.2]), [0.5, 0.5, 0.2], 0.0)  # nearest face
    close(box.clamp([-3.0, 2.0, 9.0]), [0.0, 0.5, 0.4], 0.0)  # nearest corner
    close(box.clamp([2.0, -2.0, 0.25]), [1.0, -0.5, 0.25], 0.0)  # nearest edge


@given(p=vec3.map(lambda v: 3 * v), q=st.tuples(*[st.floats(0.0, 1.0)] * 3).map(np.array))
def test_box_clamp_is_the_nearest_point_of_the_box(p: np.ndarray, q: np.ndarray) -> None:
    box = WorkspaceBox(lo=[-1.0, 0.0, 0.5], hi=[1.0, 0.5, 2.0])
    c = box.clamp(p)
    assert box.contains(c)
    inside = box.lo + q * (box.hi - box.lo)  # any point of the box is no nearer to p
    assert np.linalg.norm(c - p) <= np.linalg.norm(inside - p) + 1e-12
    if box.contains(p):
        close(c, p, 0.0)


def test_target_is_clamped_and_to_follower_is_not() -> None:
    box = WorkspaceBox(lo=[0.3, -0.3, 0.0], hi=[0.7, 0.3, 0.5])
    m = WorkspaceMap(alpha=2.0, c_l=[0, 0, 0], c_t=[0.5, 0.0, 0.25], box=box)
    close(m.to_follower([0.05, 0.0, 0.0]), [0.6, 0.0, 0.25])
    close(m.target([0.05, 0.0, 0.0]), [0.6, 0.0, 0.25])  # inside: the same
    close(m.to_follower([0.2, 0.5, 0.0]), [0.9, 1.0, 0.25])
    close(m.target([0.2, 0.5, 0.0]), [0.7, 0.3, 0.25])  # outside: clamped onto the edge
    close(m.clamp([0.0, 0.0, 1.0]), [0.3, 0.0, 0.5])


def test_without_box_clamp_is_identity() -> None:
    m = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0])
    close(m.clamp([9.0, -9.0, 9.0]), [9.0, -9.0, 9.0], 0.0)
    close(m.target([9.0, -9.0, 9.0]), [9.0, -9.0, 9.0], 0.0)


# ---------------------------------------------------------------- orientation map


@given(align=rotations, offset=rotations, r=rotations)
def test_orientation_round_trip_both_ways(align, offset, r) -> None:
    o = OrientationMap(alignment=align, offset=offset)
    close(o.to_leader(o.to_follower(r)), r)
    close(o.to_follower(o.to_leader(r)), r)
    close(o.to_follower(r), align @ r @ offset)
    assert is_rotation(o.to_follower(r))


@given(align=rotations, offset=rotations, r_l=rotations, r_f=rotations)
def test_anchored_keeps_the_follower_orientation(align, offset, r_l, r_f) -> None:
    o = OrientationMap(alignment=align, offset=offset).anchored(r_l, r_f)
    close(o.to_follower(r_l), r_f)
    close(o.alignment, align)


@given(align=rotations, r_l=rotations, r_f=rotations, w=axes, angle=angles)
def test_hand_rotation_about_leader_axis_turns_follower_about_aligned_axis(align, r_l, r_f, w, angle) -> None:
    o = OrientationMap(alignment=align).anchored(r_l, r_f)
    turned = o.to_follower(rot_about(w, angle) @ r_l)
    close(turned, rot_about(align @ w, angle) @ r_f)


def test_orientation_is_not_scaled_by_alpha() -> None:
    position = WorkspaceMap(alpha=5.0, c_l=[0, 0, 0], c_t=[0, 0, 0])
    m = LeaderFollowerMap(position=position, orientation=OrientationMap())
    r = rot_about([0, 1, 0], 0.4)
    close(m.to_follower(Pose.of([0, 0, 0], r)).rotation, r)


# ---------------------------------------------------------------- combined pose map


def _pose_map(box: WorkspaceBox | None = None) -> LeaderFollowerMap:
    align = rot_about(np.array([0.0, 0.0, 1.0]), -0.4)
    return LeaderFollowerMap(
        position=WorkspaceMap(alpha=2.0, c_l=[0.0, 0.0, 0.1], c_t=[0.5, 0.0, 0.3], alignment=align, box=box),
        orientation=OrientationMap(alignment=align, offset=rot_about(np.array([1.0, 0.0, 0.0]), 0.2)),
    )


def test_pose_map_round_trip_and_read_only_outputs() -> None:
    m = _pose_map()
    leader = Pose.of([0.02, -0.01, 0.12], rot_about(np.array([0.3, 0.4, 0.5]) / np.sqrt(0.5), 0.9))
    follower = m.to_follower(leader)
    assert isinstance(follower, Pose)
    close(follower.position, m.position.target(leader.position))
    close(follower.rotation, m.orientation.to_follower(leader.rotation))
    back = m.to_leader(follower)
    close(back.position, leader.position)
    close(back.rotation, leader.rotation)
    for a in (follower.position, follower.rotation, back.position, back.rotation):
        assert a.flags.writeable is False


def test_pose_map_clamps_position_into_the_box() -> None:
    m = _pose_map(WorkspaceBox(lo=[0.3, -0.2, 0.1], hi=[0.7, 0.2, 0.5]))
    follower = m.to_follower(Pose.of([0.5, 0.5, 0.1]))
    assert m.position.box is not None and m.position.box.contains(follower.position)
    assert not m.position.box.contains(m.position.to_follower([0.5, 0.5, 0.1]))


def test_pose_map_with_alpha_and_anchored() -> None:
    m = _pose_map()
    x_l = np.array([0.01, 0.02, 0.11])
    m2 = m.with_alpha(0.5, x_l)
    assert m2.position.alpha == 0.5
    assert m2.orientation is m.orientation
    close(m2.position.to_follower(x_l), m.position.to_follower(x_l), FIXED)
    r_l, r_f = rot_about([0, 1, 0], 0.5), rot_about([1, 1, 0] / np.sqrt(2), -1.2)
    m3 = m2.anchored(r_l, r_f)
    assert m3.position is m2.position
    close(m3.to_follower(Pose.of(x_l, r_l)).rotation, r_f)


def test_pose_map_rejects_mismatched_alignment() -> None:
    yawed = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0], alignment=rot_about([0, 0, 1], 0.1))
    with pytest.raises(MappingError, match="alignment"):
        LeaderFollowerMap(position=yawed, orientation=OrientationMap())


def test_pose_map_rejects_wrong_part_types() -> None:
    with pytest.raises(MappingError, match="position"):
        LeaderFollowerMap(position=OrientationMap(), orientation=OrientationMap())  # type: ignore[arg-type]
    position = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0])
    with pytest.raises(MappingError, match="orientation"):
        LeaderFollowerMap(position=position, orientation=None)  # type: ignore[arg-type]


# ---------------------------------------------------------------- validation


def test_mapping_error_is_a_value_error_and_a_copilot_error() -> None:
    assert issubclass(MappingError, ValueError)
    assert issubclass(MappingError, ConfigError)
    assert issubclass(MappingError, CopilotError)
    with pytest.raises(ValueError):
        WorkspaceMap(alpha=0.0, c_l=[0, 0, 0], c_t=[0, 0, 0])


@pytest.mark.parametrize("bad", [0, 0.0, -1.0, math.nan, math.inf, -math.inf, "2", None, True])
def test_rejects_bad_alpha(bad: object) -> None:
    with pytest.raises(MappingError, match=r"WorkspaceMap\.alpha.*" + "got"):
        WorkspaceMap(alpha=bad, c_l=[0, 0, 0], c_t=[0, 0, 0])  # type: ignore[arg-type]


def test_accepts_numpy_and_int_alpha() -> None:
    assert WorkspaceMap(alpha=np.float32(0.5), c_l=[0, 0, 0], c_t=[0, 0, 0]).alpha == 0.5
    m = WorkspaceMap(alpha=2, c_l=[0, 0, 0], c_t=[0, 0, 0])
    assert type(m.alpha) is float and m.alpha == 2.0


@pytest.mark.parametrize("name", ["c_l", "c_t", "c_t_config"])
@pytest.mark.parametrize("bad", [[0.0, 0.0], [0.0, math.nan, 0.0], [0.0, 0.0, math.inf], [[0, 0, 0]], "abc"])
def test_rejects_bad_centres(name: str, bad: object) -> None:
    kwargs = {"alpha": 1.0, "c_l": [0, 0, 0], "c_t": [0, 0, 0], name: bad}
    with pytest.raises(MappingError, match=rf"WorkspaceMap\.{name}\b"):
        WorkspaceMap(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", sorted(BAD_ROTATIONS))
def test_rejects_bad_alignment(kind: str) -> None:
    with pytest.raises(MappingError, match=r"WorkspaceMap\.alignment"):
        WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0], alignment=BAD_ROTATIONS[kind])


@pytest.mark.parametrize("name", ["alignment", "offset"])
@pytest.mark.parametrize("kind", sorted(BAD_ROTATIONS))
def test_orientation_rejects_bad_rotations(name: str, kind: str) -> None:
    with pytest.raises(MappingError, match=rf"OrientationMap\.{name}"):
        OrientationMap(**{name: BAD_ROTATIONS[kind]})


@pytest.mark.parametrize("kind", sorted(BAD_ROTATIONS))
def test_anchored_rejects_bad_rotations(kind: str) -> None:
    o = OrientationMap()
    with pytest.raises(MappingError, match="r_l"):
        o.anchored(BAD_ROTATIONS[kind], np.eye(3))
    with pytest.raises(MappingError, match="r_f_current"):
        o.anchored(np.eye(3), BAD_ROTATIONS[kind])


def test_reflection_message_gives_the_determinant() -> None:
    with pytest.raises(MappingError, match=r"det=-1"):
        WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0], alignment=REFLECTION)


def test_nearly_orthonormal_alignment_is_snapped_to_an_exact_rotation() -> None:
    rounded = np.round(rot_about(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0), 0.8), 7)  # a config's 7 digits
    m = WorkspaceMap(alpha=0.5, c_l=[0, 0, 0], c_t=[0, 0, 0], alignment=rounded)
    close(m.alignment.T @ m.alignment, np.eye(3), 1e-14)
    close(m.alignment, rounded, 1e-6)
    x = np.array([0.3, -0.2, 0.1])
    close(m.to_leader(m.to_follower(x)), x)


@pytest.mark.parametrize(
    ("lo", "hi", "field"),
    [
        ([0, 0, 0], [1, 0, 1], "hi"),  # lo == hi on y: no volume
        ([0, 0, 0], [1, 1, -1], "hi"),  # lo > hi on z
        ([0, math.nan, 0], [1, 1, 1], "lo"),
        ([0, 0, 0], [1, 1, math.nan], "hi"),
        ([0, 0, 0], [1, math.inf, 1], "hi"),
        ([0, 0], [1, 1, 1], "lo"),
        ([0, 0, 0], [[1, 1, 1]], "hi"),
    ],
)
def test_rejects_bad_box(lo, hi, field: str) -> None:
    with pytest.raises(MappingError, match=rf"WorkspaceBox.*\b{field}\b"):
        WorkspaceBox(lo=lo, hi=hi)


def test_box_no_volume_message_names_the_axis() -> None:
    with pytest.raises(MappingError, match=r"lo\[1\]=0\.0 and hi\[1\]=0\.0 on axis y"):
        WorkspaceBox(lo=[0, 0, 0], hi=[1, 0, 1])


def test_rejects_a_box_that_is_not_a_workspace_box() -> None:
    with pytest.raises(MappingError, match=r"WorkspaceMap\.box"):
        WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0], box=([0, 0, 0], [1, 1, 1]))  # type: ignore


def test_fields_are_keyword_only() -> None:
    with pytest.raises(TypeError):
        WorkspaceBox([0, 0, 0], [1, 1, 1])  # type: ignore[misc]
    with pytest.raises(TypeError):
        WorkspaceMap(1.0, [0, 0, 0], [0, 0, 0])  # type: ignore[misc]


# ---------------------------------------------------------------- read-only values


def test_held_arrays_are_read_only_copies() -> None:
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])
    c_l, c_t = np.array([0.0, 0.0, 0.1]), np.array([0.5, 0.0, 0.3])
    align = rot_about(np.array([0.0, 0.0, 1.0]), 0.3)
    offset = rot_about(np.array([0.0, 1.0, 0.0]), -0.2)
    box = WorkspaceBox(lo=lo, hi=hi)
    m = WorkspaceMap(alpha=2.0, c_l=c_l, c_t=c_t, alignment=align, box=box)
    o = OrientationMap(alignment=align, offset=offset)
    x = np.array([0.05, 0.02, 0.12])
    before, before_r = m.target(x), o.to_follower(np.eye(3))

    held = [box.lo, box.hi, m.c_l, m.c_t, m.c_t_config, m.alignment, o.alignment, o.offset]
    held += [m.with_alpha(0.5, x).c_t, o.anchored(align, offset).offset]
    for a in held:
        assert a.flags.writeable is False
        with pytest.raises(ValueError):
            a[0] = 42.0

    for a in (lo, hi, c_l, c_t, align, offset):
        a[...] = 7.0  # the caller reuses its buffers
    close(box.lo, [-1.0, -1.0, 0.0], 0.0)
    close(m.c_l, [0.0, 0.0, 0.1], 0.0)
    close(m.c_t, [0.5, 0.0, 0.3], 0.0)
    close(m.target(x), before, 0.0)
    close(o.to_follower(np.eye(3)), before_r, 0.0)


def test_maps_are_frozen() -> None:
    m = WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.alpha = 2.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        OrientationMap().offset = np.eye(3)  # type: ignore[misc]


def test_repr_hides_precomputed_fields() -> None:
    text = repr(WorkspaceMap(alpha=1.0, c_l=[0, 0, 0], c_t=[0, 0, 0]))
    assert "alpha=1.0" in text and "_fwd" not in text and "_inv" not in text
