"""The physics client's start-up: the first consistent snapshot, a failed start that ends its child,
a cancelled connect, and start/close cycles on a loaded machine.

The first read of the state block can meet the server in the middle of a write (the seqlock's
retries give up); ``start()`` must wait for a consistent snapshot instead of failing, and any
failure must end the physics process before the error reaches the caller.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")

from copilot.errors import DeviceError, DeviceTimeout  # noqa: E402
from copilot.seqlock import SharedBlock  # noqa: E402
from sim.mujoco_follower import MujocoFollower  # noqa: E402
from sim.mujoco_scene import SceneConfig  # noqa: E402
from sim.physics_server import PhysicsClient, ServerSpec  # noqa: E402
from tests.conftest import robot  # noqa: E402

SCENE = SceneConfig(table_top_z=-0.5)  # servos, not contacts
# The release stress (``pytest --stress``) runs 100 cycles (7 minutes beside other work); CI runs a short
# version of the same test (each cycle starts and ends a physics process: about 2-4 s on 2 loaded cores).
STRESS_CYCLES = 100
CI_CYCLES = 6


def _spec() -> ServerSpec:
    arm = robot("panda")
    return ServerSpec(
        name="stress",
        urdf=str(arm.urdf_path),
        ee_frame=arm.ee_frame,
        joint_names=tuple(arm.joint_names),
        posture=tuple(float(v) for v in arm.posture),
        scene=SCENE,
        q0=None,
    )


def _physics_children() -> list[str]:
    return [p.name for p in mp.active_children() if p.name.endswith("-physics")]


def _torn_reads(monkeypatch: pytest.MonkeyPatch, n: int | None) -> dict[str, int]:
    """Make the first ``n`` reads of any block torn (None: every read), as when the server
    writes at the moment of each read."""
    real = SharedBlock.read
    calls = {"torn": 0}

    def read(self: SharedBlock, snap, tries: int = 8) -> bool:  # type: ignore[no-untyped-def]
        if n is None or calls["torn"] < n:
            calls["torn"] += 1
            return False
        return real(self, snap, tries)

    monkeypatch.setattr(SharedBlock, "read", read)
    return calls


def test_start_waits_through_torn_first_reads(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _torn_reads(monkeypatch, 50)
    client = PhysicsClient(_spec())
    client.start()
    try:
        assert calls["torn"] == 50  # it retried rather than failing on the first torn read
        state = client.read()
        assert state.fault is None and state.q.shape == (7,)
    finally:
        client.close()
    assert _physics_children() == []


def test_a_block_that_stays_torn_is_a_device_timeout_and_ends_the_child(monkeypatch: pytest.MonkeyPatch) -> None:
    _torn_reads(monkeypatch, None)
    client = PhysicsClient(_spec())
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="no consistent state snapshot"):
        client.start(timeout=10.0)
    assert time.monotonic() - t0 < 60.0
    assert client.process is not None and not client.process.is_alive()
    assert _physics_children() == []
    with pytest.raises(DeviceError, match="closed physics client"):
        client.read()


def test_a_failed_connect_leaves_no_physics_process(monkeypatch: pytest.MonkeyPatch) -> None:
    _torn_reads(monkeypatch, None)
    monkeypatch.setattr(PhysicsClient.start, "__defaults__", (10.0,))
    follower = MujocoFollower(robot("panda"), scene=SCENE)

    async def main() -> None:
        with pytest.raises(DeviceTimeout):
            await follower.connect()
        assert not follower.connected

    asyncio.run(main())
    assert _physics_children() == []


def test_a_cancelled_connect_leaves_no_physics_process() -> None:
    follower = MujocoFollower(robot("panda"), scene=SCENE)

    async def main() -> None:
        task = asyncio.create_task(follower.connect())
        deadline = time.monotonic() + 60.0
        while not _physics_children():  # cancel once the child exists, mid-start
            assert time.monotonic() < deadline, "the physics process never started"
            await asyncio.sleep(0.005)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not follower.connected

    asyncio.run(main())
    assert _physics_children() == []


def _ordinary() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@pytest.fixture
def cpu_hogs() -> Iterator[None]:
    """Two busy processes beside the test, as a live fine-tune loads a 2-core machine."""
    # Ordinary processes whatever the test process runs at: a hog that inherited a real-time
    # policy would starve the machine instead of loading it.
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_ordinary) for _ in range(2)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()


@pytest.mark.parametrize(
    "cycles", [pytest.param(CI_CYCLES, id="short"), pytest.param(STRESS_CYCLES, id="stress", marks=pytest.mark.stress)]
)
def test_start_close_cycles_under_load_never_fail_nor_leak(cpu_hogs: None, cycles: int) -> None:
    """Start/close cycles with two CPU hogs: only documented errors, never a leaked process."""
    failures: list[str] = []
    for i in range(cycles):
        client = PhysicsClient(_spec())
        try:
            client.start()
            state = client.read()
            assert state.q.shape == (7,)
        except DeviceError as err:  # documented (a timeout on a starved machine): counted, not hidden
            failures.append(f"cycle {i}: {type(err).__name__}: {err}")
        finally:
            try:
                client.close()
            except DeviceError as err:
                failures.append(f"cycle {i} close: {err}")
        assert _physics_children() == [], f"cycle {i} left a physics process"
    # A start-up race is not a documented failure: every cycle must start on this machine.
    assert failures == []
