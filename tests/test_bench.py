"""The benchmark commands print the documented JSON (small sample counts; numbers come from runs)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from copilot.cli import main


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_bench_ik_json(capsys: pytest.CaptureFixture[str]) -> None:
    out = _run(
        capsys, ["bench", "ik", "--urdf", "panda_description/urdf/panda.urdf", "--ee", "panda_hand", "--samples", "40", "--json"]
    )
    assert out["robot"] == "panda" and out["dof"] == 7 and out["samples"] == 40
    for mode in ("tracking", "cold"):
        assert set(out[mode]) == {"success_rate", "pos_err_mm_p99", "rot_err_deg_p99", "time_us_p50", "time_us_p99"}
        assert 0.0 <= out[mode]["success_rate"] <= 1.0
    assert out["tracking"]["success_rate"] >= 0.95
    # The compiled solver runs, loaded from numba's cache or compiled in this process.
    assert out["backend"] == "compiled"
    assert set(out["compile"]) == {"first_solve_us", "load_s", "cache_hits", "compiled"}
    assert out["compile"]["cache_hits"] + out["compile"]["compiled"] >= 4 and out["compile"]["load_s"] > 0.0


def test_bench_ik_on_the_pinocchio_solver(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COPILOT_IK_BACKEND", "pinocchio")
    out = _run(
        capsys,
        [
            "bench",
            "ik",
            "--urdf",
            "so_arm_description/urdf/so101.urdf",
            "--ee",
            "gripper_frame_link",
            "--samples",
            "10",
            "--json",
        ],
    )
    assert out["backend"] == "pinocchio" and set(out["compile"]) == {"first_solve_us"}


def test_bench_ik_on_a_path_outside_example_robot_data(capsys: pytest.CaptureFixture[str]) -> None:
    from copilot.kinematics import reference_leader_urdf

    out = _run(capsys, ["bench", "ik", "--urdf", str(reference_leader_urdf()), "--ee", "handle", "--samples", "10", "--json"])
    assert out["dof"] == 3


def test_bench_ik_bad_frame_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "ik", "--urdf", "panda_description/urdf/panda.urdf", "--ee", "hand"]) == 2
    err = capsys.readouterr().err
    assert "unknown frame 'hand'" in err and "panda_hand" in err


def test_bench_mapping_json(capsys: pytest.CaptureFixture[str]) -> None:
    out = _run(capsys, ["bench", "mapping", "--ticks", "300", "--json"])
    assert {"tick_us_p50", "tick_us_p99", "roundtrip_mm_p99"} <= set(out)
    assert out["roundtrip_mm_p99"] <= 0.1
    assert out["follower_ik_unconverged"] == 0
    assert out["backend"] == "compiled"


def test_bench_leader_json_accounts_for_the_driver_where_its_reader_runs(capsys: pytest.CaptureFixture[str]) -> None:
    out = _run(capsys, ["bench", "leader", "--duration", "0.5", "--json"])
    assert out["reader"] == "process" and out["emulator"] == "process" and out["frames_bad"] == 0
    assert out["states_published"] > 0 and out["commands_sent"] > 0
    assert {"p50", "p99", "max"} == set(out["latency_ms_write_to_bus"])
    # The controller's process pays for the read and the command only; the reader has its own.
    assert out["reader_process_cpu_pct"] > 0
    assert out["driver_cpu_pct"] == pytest.approx(out["command_cpu_pct"] + out["read_cpu_pct"], abs=0.02)


def test_console_script_runs() -> None:
    proc = subprocess.run([sys.executable, "-m", "copilot.cli", "--help"], capture_output=True, text=True, check=True)
    assert "bench" in proc.stdout


def test_bench_soak_reports_memory_descriptors_and_p99_per_minute() -> None:
    """Issue 35: a soak in one process, the recorded scenario once per (here short) minute."""
    from copilot.app.bench_record import SOAK_TARGETS, run_soak

    said: list[str] = []
    out = run_soak(2, minute_s=2.5, progress=said.append)
    assert [r["minute"] for r in out["per_minute"]] == [1, 2] and len(said) == 2
    for row in out["per_minute"]:
        assert row["rss_mb"] > 50 and row["fds"] > 3 and row["steps_recorded"] > 0 and row["recording_error"] == ""
        assert 0.0 <= row["missing_frames_pct"] <= 100.0 and row["period_ms_p99"] > 0
    s = out["summary"]
    assert s["fd_growth_after_first"] == out["per_minute"][1]["fds"] - out["per_minute"][0]["fds"]
    assert set(out["meets"]) == {"rss_growth", "fd_growth", "dropped", "p99_change"} and out["targets"] == SOAK_TARGETS
    json.dumps(out, allow_nan=False)
