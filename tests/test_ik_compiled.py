"""The compiled (numba) FK, Jacobian and IK against Pinocchio and the Pinocchio-based solver.

Pinocchio is the reference: the compiled FK and Jacobians agree with it to 1e-10 on every arm the
tests use, and the compiled IK takes the same iterations to the same solutions as the solver that
runs on Pinocchio (``COPILOT_IK_BACKEND=pinocchio``); the joint limits are never exceeded.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import copilot.ik_compiled as kc
import copilot.kinematics as kin
from copilot.errors import KinematicsError
from copilot.geometry import Pose
from copilot.kinematics import BACKEND_ENV, RobotModel, reference_leader_urdf
from tests.conftest import ARMS, EXTRA_ARMS

ARM_FRAMES = {
    **ARMS,
    **EXTRA_ARMS,
    "panda_tcp": ("panda_description/urdf/panda.urdf", "panda_hand_tcp"),
    "leader": (str(reference_leader_urdf()), "handle"),
}

# Every joint kind the compiled chain models: revolute about each body axis and a tilted one,
# continuous (about a body axis and a negative one), prismatic along a body axis and a tilted one.
MIXED_URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="base"/>
  {links}
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0.3"/><axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.05 0 0.2" rpy="0.2 -0.1 0"/><axis xyz="0.6 0.8 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0.03 0.15" rpy="0 0.4 0"/><axis xyz="0 0 1"/><limit lower="-0.05" upper="0.1" effort="1" velocity="1"/></joint>
  <joint name="j4" type="continuous"><parent link="l3"/><child link="l4"/>
    <origin xyz="0.1 0 0.05" rpy="0 0 0"/><axis xyz="1 0 0"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0 0 0.12" rpy="0.3 0 0.2"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j6" type="prismatic"><parent link="l5"/><child link="l6"/>
    <origin xyz="0.02 0 0.1" rpy="0 0 0"/><axis xyz="0.48 0 0.8"/><limit lower="-0.04" upper="0.04" effort="1" velocity="1"/></joint>
  <joint name="j7" type="continuous"><parent link="l6"/><child link="l7"/>
    <origin xyz="0 0 0.08" rpy="0.1 0.2 0.3"/><axis xyz="0 0 -1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="l7"/><child link="tip"/>
    <origin xyz="0.01 0.02 0.05" rpy="0.5 0 -0.2"/></joint>
  <joint name="side_joint" type="revolute"><parent link="l2"/><child link="side"/>
    <origin xyz="0 0.1 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
""".format(
    links="".join(
        f'<link name="{n}"><inertial><mass value="0.1"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial></link>'
        for n in ["l1", "l2", "l3", "l4", "l5", "l6", "l7", "tip", "side"]
    )
)

_MODELS: dict[tuple[str, str], RobotModel] = {}


def _model(name: str, backend: str, tmp_dir: Path | None = None) -> RobotModel:
    """A cached model on the given backend ("mixed" is the synthetic URDF above)."""
    key = (name, backend)
    if key not in _MODELS:
        if name == "mixed":
            assert tmp_dir is not None
            path = tmp_dir / "mixed.urdf"
            path.write_text(MIXED_URDF)
            urdf, ee = str(path), "tip"
        else:
            urdf, ee = ARM_FRAMES[name]
        old = os.environ.get(BACKEND_ENV)
        os.environ[BACKEND_ENV] = backend
        try:
            _MODELS[key] = RobotModel(urdf, ee)
        finally:
            if old is None:
                del os.environ[BACKEND_ENV]
            else:
                os.environ[BACKEND_ENV] = old
    return _MODELS[key].copy()


@pytest.fixture(scope="module")
def mixed_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mixed")


ALL_NAMES = [*ARM_FRAMES, "mixed"]


def _pair(name: str, mixed_dir: Path) -> tuple[RobotModel, RobotModel]:
    fast, ref = _model(name, "compiled", mixed_dir), _model(name, "pinocchio", mixed_dir)
    assert fast.ik_backend == "compiled" and ref.ik_backend == "pinocchio"
    return fast, ref


def _pin_frame(model: RobotModel, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
    m, d = model.pin_model, model.pin_model.createData()
    qp = model._space.to_pin(q)
    jac = pin.computeFrameJacobian(m, d, qp, model._fid, pin.LOCAL_WORLD_ALIGNED)
    return d.oMf[model._fid], np.array(jac)


# ------------------------------------------------------------------------------- FK and Jacobian
def test_mixed_urdf_has_every_joint_kind(mixed_dir: Path) -> None:
    fast, _ = _pair("mixed", mixed_dir)
    kinds = set(fast._chain.topo[:-1, 2])
    assert kinds == {0, 1, 2, 3, 4}  # x, y, z, tilted revolute, prismatic
    assert fast.gripper_joints == ("side_joint",)
    assert fast._space.circ_v.size == 2 and fast.dof == 7


@pytest.mark.parametrize("name", ALL_NAMES)
def test_fk_and_jacobian_match_pinocchio(name: str, mixed_dir: Path, rng: np.random.Generator) -> None:
    fast, ref = _pair(name, mixed_dir)
    c = fast._chain
    lo, hi = fast.limits.sampling_bounds()
    for k in range(60):
        # within the limits, and beyond them (FK does not care), and continuous joints past +-pi
        q = rng.uniform(lo, hi) if k % 2 else rng.uniform(lo - 1.0, hi + 1.0)
        oMf, jac_ref = _pin_frame(fast, q)
        p, r = np.empty(3), np.empty((3, 3))
        kc.fk_into(c.chain, c.topo, np.ascontiguousarray(q), p, r)
        np.testing.assert_allclose(p, oMf.translation, rtol=0, atol=1e-10)
        np.testing.assert_allclose(r, oMf.rotation, rtol=0, atol=1e-10)
        jac = np.empty((6, fast.dof))
        kc.jacobian_into(c.chain, c.topo, np.ascontiguousarray(q), jac)
        np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-10)
        # the public FK runs the compiled code on the compiled model
        pose, pose_ref = fast.fk(q), ref.fk(q)
        np.testing.assert_allclose(pose.position, pose_ref.position, rtol=0, atol=1e-10)
        np.testing.assert_allclose(pose.rotation, pose_ref.rotation, rtol=0, atol=1e-10)
        assert not pose.position.flags.writeable and not pose.rotation.flags.writeable
        for model in (fast, ref):  # the position alone (what an IMU leader's tick asks for)
            position = model.fk_position(q)
            np.testing.assert_allclose(position, pose_ref.position, rtol=0, atol=1e-10)
            assert not position.flags.writeable


def test_log3_matches_pinocchio(rng: np.random.Generator) -> None:
    out = np.empty(3)
    angles = [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, 3.0, np.pi - 1e-3]
    for angle in angles:
        for _ in range(30):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            r = pin.exp3(angle * axis)
            kc.log3_into(np.ascontiguousarray(r), out)
            np.testing.assert_allclose(out, pin.log3(r), rtol=0, atol=1e-10)
            np.testing.assert_allclose(out, angle * axis, rtol=0, atol=1e-9)
    # The half turn: the axis is defined up to its sign, the angle is pi.
    for _ in range(30):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        kc.log3_into(np.ascontiguousarray(pin.exp3(np.pi * axis)), out)
        assert np.linalg.norm(out) == pytest.approx(np.pi, abs=1e-9)
        assert abs(abs(out @ axis) - np.pi) < 1e-9


# ------------------------------------------------------------------------------------ IK agreement
@pytest.mark.parametrize("name", ALL_NAMES)
def test_tracking_ik_matches_pinocchio_solver(name: str, mixed_dir: Path, rng: np.random.Generator) -> None:
    """Same target, same warm start: the same iterations to the same solution."""
    fast, ref = _pair(name, mixed_dir)
    position_only = name == "leader"
    for _ in range(60):
        q = fast.random_q(rng)
        target = ref.fk(q)
        q0 = q + rng.uniform(-0.05, 0.05, fast.dof)
        if position_only:
            a, b = fast.ik_position(target.position, q0), ref.ik_position(target.position, q0)
        else:
            a, b = fast.ik(target, q0), ref.ik(target, q0)
        assert a.converged == b.converged
        assert a.iterations == b.iterations
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-8)
        assert a.pos_err == pytest.approx(b.pos_err, rel=1e-4, abs=1e-9)
        assert a.rot_err == pytest.approx(b.rot_err, rel=1e-4, abs=1e-9)
        assert fast.limits.contains(a.q)


@pytest.mark.parametrize("name", ["panda_tcp", "ur10", "xarm7", "kinova", "z1", "so101", "mixed"])
def test_cold_ik_with_restarts_matches_pinocchio_solver(name: str, mixed_dir: Path, rng: np.random.Generator) -> None:
    """Restarts draw the same random starts; long solves may part ways by rounding, rarely."""
    fast, ref = _pair(name, mixed_dir)
    n, same, ok_fast, ok_ref = 40, 0, 0, 0
    for i in range(n):
        target = ref.fk(fast.random_q(rng))
        a = fast.ik(target, fast.limits.middle(), restarts=300, iter_budget=300, seed=i)
        b = ref.ik(target, ref.limits.middle(), restarts=300, iter_budget=300, seed=i)
        assert a.iterations <= 300 and fast.limits.contains(a.q)
        same += a.converged == b.converged and a.iterations == b.iterations and np.allclose(a.q, b.q, atol=1e-6)
        ok_fast += a.converged
        ok_ref += b.converged
    assert same >= 0.9 * n
    assert abs(ok_fast - ok_ref) <= 2


def test_restart_starts_are_the_reference_stream() -> None:
    """Batches of starts drawn at once are, row by row, one random_q per restart."""
    panda = _model("panda", "compiled")
    lo, hi = panda.limits.sampling_bounds()
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    batch = np.vstack([rng_a.uniform(lo, hi, size=(16, panda.dof)), rng_a.uniform(lo, hi, size=(5, panda.dof))])
    one_by_one = np.array([panda.random_q(rng_b) for _ in range(21)])
    np.testing.assert_array_equal(batch, one_by_one)


@pytest.mark.parametrize("name", ALL_NAMES)
def test_compiled_ik_never_leaves_the_limits(name: str, mixed_dir: Path, rng: np.random.Generator) -> None:
    """Far targets, warm starts outside the limits, cold starts: every solution within limits."""
    fast, _ = _pair(name, mixed_dir)
    lo, hi = fast.limits.sampling_bounds()
    for k in range(40):
        target = Pose.of(rng.uniform(-2.0, 2.0, 3), pin.exp3(rng.uniform(-3, 3, 3))) if k % 2 else fast.fk(fast.random_q(rng))
        q0 = rng.uniform(lo - 2.0, hi + 2.0)
        for res in (
            fast.ik(target, q0),
            fast.ik_position(target.position, q0),
            fast.ik(target, q0, restarts=5, iter_budget=120, seed=k),
        ):
            assert fast.limits.contains(res.q), (res.q, fast.limits.lower, fast.limits.upper)
            assert np.all(np.isfinite(res.q))


def test_iteration_budget_and_options_are_honoured() -> None:
    fast, ref = _model("panda_tcp", "compiled"), _model("panda_tcp", "pinocchio")
    far = Pose.of([2.0, 0.0, 0.5])
    for opts, kwargs in [
        (kin.IKOptions(max_iters=7), {}),
        (kin.IKOptions(), {"restarts": 10, "iter_budget": 33}),
        (kin.IKOptions(posture_gain=0.0, rot_weight=0.0, stall_iters=2), {"restarts": 3}),
        (kin.IKOptions(restart_candidates=1), {"restarts": 20, "iter_budget": 200, "seed": 4}),
        (kin.IKOptions(restart_candidates=5), {"restarts": 40, "iter_budget": 300, "seed": 5}),
    ]:
        a, b = fast.ik(far, fast.limits.middle(), opts, **kwargs), ref.ik(far, ref.limits.middle(), opts, **kwargs)
        assert a.iterations == b.iterations
        assert not a.converged and not b.converged
        np.testing.assert_allclose(a.q, b.q, atol=1e-8)
    assert fast.ik(far, fast.limits.middle(), kin.IKOptions(max_iters=7)).iterations == 7
    assert fast.ik(far, fast.limits.middle(), restarts=10, iter_budget=33).iterations <= 33
    with pytest.raises(KinematicsError, match="restart_candidates"):
        kin.IKOptions(restart_candidates=0)


def test_restarts_start_from_the_nearest_candidate() -> None:
    """Each restart starts from the draw nearest the target: with more candidates, cold solves
    need fewer restarts (the same draws; 1 candidate is a plain random restart)."""
    ur10 = _model("ur10", "compiled")
    rng = np.random.default_rng(11)
    iters = {1: 0, 16: 0}
    for i in range(60):
        target = ur10.fk(ur10.random_q(rng))
        for k in iters:
            res = ur10.ik(
                target, ur10.limits.middle(), kin.IKOptions(restart_candidates=k), restarts=300, iter_budget=300, seed=i
            )
            iters[k] += res.iterations
    assert iters[16] < iters[1]


def test_posture_drives_the_compiled_null_space_pull() -> None:
    """Setting the posture changes where the redundant arm drifts, as on the Pinocchio solver."""
    fast, ref = _model("panda", "compiled"), _model("panda", "pinocchio")
    posture = fast.limits.middle() + np.array([0.3, 0.0, -0.3, 0.0, 0.2, 0.0, 0.1])
    fast.posture = posture
    ref.posture = posture
    assert not fast.posture.flags.writeable
    home = fast.fk(fast.limits.middle())
    qa = qb = fast.limits.middle()
    for k in range(200):
        a = 2 * np.pi * k / 100
        target = Pose.of(home.position + 0.01 * np.array([np.cos(a) - 1, np.sin(a), 0.0]), home.rotation)
        ra, rb = fast.ik(target, qa), ref.ik(target, qb)
        qa, qb = ra.q, rb.q
    np.testing.assert_allclose(qa, qb, atol=1e-7)
    assert np.linalg.norm(qa - posture) < np.linalg.norm(fast.limits.middle() - posture)
    with pytest.raises(KinematicsError, match="posture"):
        fast.posture = np.zeros(3)


def test_errors_are_the_same_on_both_backends() -> None:
    for backend in ("compiled", "pinocchio"):
        panda = _model("panda", backend)
        with pytest.raises(KinematicsError, match="target must be finite"):
            panda.ik(Pose(np.array([np.nan, 0.0, 0.0]), np.eye(3)), panda.limits.middle())
        with pytest.raises(KinematicsError, match="target must be finite"):
            panda.ik(Pose(np.zeros(3), np.full((3, 3), np.inf)), panda.limits.middle())
        with pytest.raises(KinematicsError, match="warm start must be finite"):
            panda.ik_position([0.3, 0.0, 0.5], np.full(7, np.nan))
        with pytest.raises(KinematicsError, match="finite"):
            panda.ik_position([0.3, 0.0], panda.limits.middle())
        with pytest.raises(KinematicsError, match="7 joint values"):
            panda.ik(panda.fk(panda.limits.middle()), np.zeros(6))
        for fk in (panda.fk, panda.fk_position):
            with pytest.raises(KinematicsError, match="7 joint values"):
                fk(np.zeros(6))
            with pytest.raises(KinematicsError, match="7 joint values"):
                fk(0.0)  # a scalar is not broadcast into the joint buffer


def test_inputs_of_any_layout_and_flags(rng: np.random.Generator) -> None:
    """Read-only, strided, integer and list inputs are copied into the solver's buffers."""
    panda = _model("panda", "compiled")
    q = panda.random_q(rng)
    target = panda.fk(q)
    wide = np.zeros(14)
    wide[::2] = q
    r_t = np.asfortranarray(target.rotation)
    for q0 in (q, wide[::2], list(q), tuple(q)):
        res = panda.ik(Pose(target.position, r_t), q0)
        assert res.converged and res.iterations == 1
    assert panda.fk(wide[::2]).position == pytest.approx(target.position, abs=1e-12)
    assert panda.fk_position(list(q)) == pytest.approx(target.position, abs=1e-12)
    leader = _model("leader", "compiled")
    assert leader.ik_position([0, 0, 0], np.array([0, 0, 0])).q.shape == (3,)


def test_a_pickled_model_solves_the_same(rng: np.random.Generator) -> None:
    """Models travel to other processes: the compiled buffers are rebuilt, the posture kept."""
    import pickle

    for backend in ("compiled", "pinocchio"):
        panda = _model("panda", backend)
        panda.posture = panda.limits.middle() + 0.1
        twin = pickle.loads(pickle.dumps(panda))
        assert twin.ik_backend == backend
        np.testing.assert_array_equal(twin.posture, panda.posture)
        for _ in range(5):
            q = panda.random_q(rng)
            target = panda.fk(q)
            a, b = panda.ik(target, q + 0.03), twin.ik(target, q + 0.03)
            np.testing.assert_array_equal(a.q, b.q)
            assert a.iterations == b.iterations


# -------------------------------------------------------------------------------- backend selection
def test_backend_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    urdf, ee = ARMS["so101"]
    monkeypatch.setenv(BACKEND_ENV, "pinocchio")
    model = RobotModel(urdf, ee)
    assert model.ik_backend == "pinocchio" and "pinocchio" in model.ik_backend_reason
    assert model.copy().ik_backend == "pinocchio"
    monkeypatch.setenv(BACKEND_ENV, "compiled")
    assert RobotModel(urdf, ee).ik_backend == "compiled"
    monkeypatch.setenv(BACKEND_ENV, "fast")
    with pytest.raises(KinematicsError, match="COPILOT_IK_BACKEND"):
        RobotModel(urdf, ee)


def test_numba_unavailable_falls_back_with_a_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    """auto: one warning and the Pinocchio solver; compiled: an error naming the reason."""
    monkeypatch.setattr(kin, "_COMPILED", None)
    monkeypatch.setattr(kin, "_COMPILED_FAILURE", "")
    import builtins

    real_import = builtins.__import__

    def no_numba(name: str, *args: object, **kwargs: object) -> object:
        if name == "copilot.ik_compiled":
            raise ImportError("No module named 'numba'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_numba)
    urdf, ee = ARMS["so101"]
    monkeypatch.setenv(BACKEND_ENV, "auto")
    with pytest.warns(RuntimeWarning, match="Pinocchio solver.*numba"):
        model = RobotModel(urdf, ee)
    assert model.ik_backend == "pinocchio" and "numba" in model.ik_backend_reason
    q = model.limits.middle()
    assert model.ik(model.fk(q), q + 0.02).converged
    monkeypatch.setenv(BACKEND_ENV, "compiled")
    with pytest.raises(KinematicsError, match="compiled IK is unavailable.*numba"):
        RobotModel(urdf, ee)


def test_uncompilable_joint_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """A joint the compiled chain does not model (a helical one) is refused by name; the model
    then runs on Pinocchio."""
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelHZ(0.01), pin.SE3.Identity(), "screw")
    model.addJointFrame(jid)
    fid = model.addFrame(pin.Frame("tip", jid, pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0])), pin.FrameType.OP_FRAME))
    with pytest.raises(kc.NotCompilable, match="screw"):
        kc.CompiledChain.of(model, fid, np.array([-1.0]), np.array([1.0]))

    def refuse(*args: object) -> kc.CompiledChain:
        raise kc.NotCompilable("joint 'screw' (JointModelHZ) has motion subspace [...]")

    monkeypatch.setattr(kc.CompiledChain, "of", staticmethod(refuse))
    urdf, ee = ARMS["so101"]
    monkeypatch.setenv(BACKEND_ENV, "auto")
    with pytest.warns(RuntimeWarning, match="screw"):
        fallback = RobotModel(urdf, ee)
    assert fallback.ik_backend == "pinocchio"
    monkeypatch.setenv(BACKEND_ENV, "compiled")
    with pytest.raises(KinematicsError, match="screw"):
        RobotModel(urdf, ee)


def test_a_second_process_loads_the_compiled_code_from_the_cache() -> None:
    """This process compiled or loaded the kernels, so the cache is written: another one loads it."""
    code = "import copilot.ik_compiled as k; h, m = k.cache_hits(); print(h, m)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    hits, misses = map(int, out.stdout.split())
    assert misses == 0 and hits == len(kc._KERNELS)
