"""``copilot dataset info|verify|export`` on files the recorder wrote, read back with h5py against
the layouts documented in ``docs/dataset.md`` (ours, robomimic's and ACT's)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from copilot.bus import Bus
from copilot.cli import main
from copilot.errors import SchemaVersionError
from copilot.messages import MapState, Mode, OperatorAction, Source, vec
from copilot.recording.dataset import export_robomimic, info, verify, verify_file
from copilot.recording.schema import check_version
from tests.test_recorder import Feeder, make_recorder, run_script, takeover_script


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    """Two demos (the second changes alpha half-way) and two clips with 3 pre-intervention steps."""
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path / "rec", pre_steps=3)

    def alpha(k: int) -> None:
        bus.map_state.publish(MapState(feeder.t(k), 0.5, vec([0.5, 0.0, 0.4]), 0.0))

    script: list = [(0, Source.HUMAN, lambda k: feeder.switch(k, Mode.TELEOP, "resume"))]
    script += [(1, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_START))]
    script += [(k, Source.HUMAN, None) for k in range(2, 8)]
    script += [(8, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_TOGGLE))]  # demo 1: 7 steps
    script += [(9, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_START))]
    script += [(k, Source.HUMAN, alpha if k == 12 else None) for k in range(10, 15)]
    script += [(15, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_STOP))]  # demo 2: 6 steps
    clips = takeover_script(feeder, policy_steps=6, teleop_steps=4) + takeover_script(feeder, policy_steps=5, teleop_steps=2)
    script += [(16 + i, s, e) for i, (_, s, e) in enumerate(clips)]
    run_script(rec, feeder, script)
    assert rec.counters.demos == 2 and rec.counters.clips == 2
    return tmp_path / "rec"


def test_info_counts_demos_clips_steps_cameras_alpha_and_shares(dataset: Path, capsys) -> None:
    r = info(dataset)
    assert (r["demos"], r["clips"], r["files"], r["tasks"]) == (2, 2, 4, ["pick"])
    assert r["steps"] == 7 + 6 + (3 + 4) + (3 + 2)
    assert r["duration_s"] == pytest.approx(r["steps"] / 30.0, rel=0.02)
    assert r["cameras"] == {"cam": {"height": 24, "width": 32, "missing_frames": 0, "steps": r["steps"]}}
    assert r["truncated"] == []
    assert r["alpha_histogram"] == {"0.5": 3 + 12, "2": 7 + 3}  # 0.5 from step 3 of the second demo on
    assert r["share"]["human"] == pytest.approx((7 + 6 + 4 + 2) / r["steps"], abs=1e-4)
    assert r["share"]["policy"] == pytest.approx(6 / r["steps"], abs=1e-4)
    assert (r["intervention_steps"], r["pre_intervention_steps"]) == (19, 6)
    assert main(["dataset", "info", str(dataset), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == r
    assert main(["dataset", "info", str(dataset)]) == 0
    assert "2 demos, 2 clips, 25 steps" in capsys.readouterr().out


def test_verify_passes_a_whole_dataset_and_names_each_broken_file(dataset: Path, capsys) -> None:
    files, problems, incomplete = verify(dataset)
    assert len(files) == 4 and problems == [] and incomplete == []
    assert main(["dataset", "verify", str(dataset)]) == 0
    demo, demo2 = dataset / "pick/demos/demo_000001.hdf5", dataset / "pick/demos/demo_000002.hdf5"
    clip = dataset / "pick/clips/clip_000002.hdf5"
    with h5py.File(demo, "a") as h:
        del h["obs/dq"]
    with h5py.File(demo2, "a") as h:
        h["time_ns"][3] = h["time_ns"][1]
    # Corrupt one compressed image chunk on disk: the zlib checksum catches it.
    with h5py.File(clip, "r") as h:
        offset = h["images/cam"].id.get_chunk_info(1).byte_offset
    with open(clip, "r+b") as f:
        f.seek(offset + 4)
        f.write(b"\xff\x00\xff\x00")
    capsys.readouterr()
    assert main(["dataset", "verify", str(dataset)]) == 1
    out = capsys.readouterr().out
    assert f"FAIL  {demo}: dataset 'obs/dq' missing" in out
    assert f"FAIL  {demo2}: time_ns is not strictly increasing" in out
    assert f"FAIL  {clip}: unreadable" in out
    assert out.count("ok    ") == 1


def test_a_newer_schema_version_is_refused_clearly(dataset: Path, capsys) -> None:
    f = dataset / "pick/demos/demo_000002.hdf5"
    with h5py.File(f, "a") as h:
        h.attrs["schema_version"] = 7
    assert verify_file(f) == ["schema version 7 is newer than this copilot reads (up to 1); upgrade copilot to read it"]
    with h5py.File(f, "r") as h, pytest.raises(SchemaVersionError, match="demo_000002.hdf5: schema version 7 is newer"):
        check_version(h.attrs, f)
    # info names the file and carries on with the others; exit 1 says that one was left out.
    damaged = info(dataset)["damaged"]
    assert [d["path"] for d in damaged] == [str(f)] and "schema version 7 is newer" in damaged[0]["problem"]
    assert main(["dataset", "info", str(dataset)]) == 1
    assert f"damaged (left out): {f}: schema version 7 is newer" in capsys.readouterr().out
    assert main(["dataset", "verify", str(dataset)]) == 1


def test_incomplete_files_are_listed_not_read(dataset: Path, capsys) -> None:
    (dataset / "pick/clips/clip_000003.hdf5.tmp").write_bytes(b"\x89HDF half a file")
    files, problems, incomplete = verify(dataset)
    assert problems == [] and [p.name for p in incomplete] == ["clip_000003.hdf5.tmp"]
    assert info(dataset)["incomplete"] == [str(incomplete[0])]
    assert main(["dataset", "verify", str(dataset)]) == 0
    assert "skip  " in capsys.readouterr().out
    assert main(["dataset", "verify", str(dataset / "nothing-here")]) == 2


def test_robomimic_export_has_the_documented_layout(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "robomimic.hdf5"
    assert main(["dataset", "export", str(dataset), "--format", "robomimic", str(out), "--valid-fraction", "0.25"]) == 0
    sources = sorted((dataset / "pick/demos").iterdir()) + sorted((dataset / "pick/clips").iterdir())
    with h5py.File(out) as h:
        data = h["data"]
        assert sorted(data) == ["demo_0", "demo_1", "demo_2", "demo_3"]
        assert data.attrs["total"] == 25 == sum(int(data[d].attrs["num_samples"]) for d in data)
        env = json.loads(data.attrs["env_args"])
        assert env["env_name"] == "copilot/pick" and isinstance(env["type"], int)
        train = [x.decode() for x in h["mask/train"][:]]
        valid = [x.decode() for x in h["mask/valid"][:]]
        assert sorted(train + valid) == sorted(data) and len(valid) == 1
        for name, src_path in zip(sorted(data), sources):
            demo = data[name]
            with h5py.File(src_path) as src:
                n = src["time_ns"].shape[0]
                assert demo.attrs["num_samples"] == n and demo.attrs["source_file"] == str(src_path)
                np.testing.assert_array_equal(demo["actions"][:, :7], src["action/q"][:])
                np.testing.assert_array_equal(demo["actions"][:, 7], src["action/gripper"][:])
                assert demo["rewards"].shape == (n,) and demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
                np.testing.assert_array_equal(demo["obs/robot0_joint_pos"][:], src["obs/q"][:])
                np.testing.assert_array_equal(demo["obs/robot0_eef_quat"][:], src["obs/ee_quat"][:][:, [1, 2, 3, 0]])
                np.testing.assert_array_equal(demo["obs/cam_image"][:], src["images/cam"][:])
                labels = demo["intv_labels"][:]
                expected = np.where(src["intervention"][:], 1, 0)
                expected[src["pre_intervention"][:]] = -1
                np.testing.assert_array_equal(labels, expected)
        assert (data["demo_2/intv_labels"][:] == -1).sum() == 3  # the first clip's pre-intervention steps


def test_robomimic_export_with_next_obs(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.hdf5"
    export_robomimic(dataset, out, next_obs=True)
    with h5py.File(out) as h:
        obs, nxt = h["data/demo_0/obs/robot0_joint_pos"][:], h["data/demo_0/next_obs/robot0_joint_pos"][:]
        np.testing.assert_array_equal(nxt[:-1], obs[1:])
        np.testing.assert_array_equal(nxt[-1], obs[-1])


def test_act_export_has_acts_episode_layout(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "act"
    assert main(["dataset", "export", str(dataset), "--format", "act", str(out)]) == 0
    episodes = sorted(p.name for p in out.iterdir())
    assert episodes == [f"episode_{i}.hdf5" for i in range(4)]
    with h5py.File(out / "episode_2.hdf5") as h, h5py.File(dataset / "pick/clips/clip_000001.hdf5") as src:
        n = src["time_ns"].shape[0]
        assert "sim" in h.attrs and h.attrs["kind"] == "clip"
        qpos, action = h["/observations/qpos"][:], h["/action"][:]
        assert qpos.shape == action.shape == (n, 8) and h["/observations/qvel"].shape == (n, 8)
        np.testing.assert_array_equal(qpos[:, :7], src["obs/q"][:])
        np.testing.assert_array_equal(qpos[:, 7], src["obs/gripper"][:])
        np.testing.assert_array_equal(action[:, :7], src["action/q"][:])
        np.testing.assert_array_equal(h["/observations/images/cam"][:], src["images/cam"][:])


def test_exports_refuse_a_broken_dataset(dataset: Path, tmp_path: Path, capsys) -> None:
    with h5py.File(dataset / "pick/demos/demo_000001.hdf5", "a") as h:
        del h["action/q"]
    assert main(["dataset", "export", str(dataset), "--format", "act", str(tmp_path / "act")]) == 2
    assert "dataset 'action/q' missing" in capsys.readouterr().err
    assert not (tmp_path / "act").exists()


def test_files_of_the_act_trainers_synthetic_writer_verify(tmp_path: Path) -> None:
    data = pytest.importorskip("policy.data")
    data.write_synthetic_dataset(tmp_path, demos=2, clips=1, steps=12, cameras=("agentview",), image_hw=(24, 32))
    files, problems, _ = verify(tmp_path)
    assert len(files) == 3 and problems == []
    assert info(tmp_path)["clips"] == 1


def test_info_names_a_damaged_file_and_sums_up_the_others(dataset: Path, capsys) -> None:
    f = dataset / "pick/demos/demo_000001.hdf5"
    whole = info(dataset)
    with h5py.File(f, "a") as h:
        steps = int(h["time_ns"].shape[0])
        del h["time_ns"]
    result = info(dataset)
    assert result["damaged"] == [{"path": str(f), "problem": "dataset 'time_ns' missing"}]
    assert result["files"] == whole["files"] and result["demos"] == whole["demos"] - 1
    assert result["steps"] == whole["steps"] - steps
    assert main(["dataset", "info", str(dataset)]) == 1
    out = capsys.readouterr()
    assert f"damaged (left out): {f}: dataset 'time_ns' missing" in out.out and "Traceback" not in out.err
    assert main(["dataset", "info", str(dataset), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["damaged"][0]["path"] == str(f)


def test_verify_on_a_directory_without_episodes_says_so(tmp_path: Path, capsys) -> None:
    assert main(["dataset", "verify", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path}: no episodes (*.hdf5) to verify" in err
    assert "-1" not in err.replace(str(tmp_path), "DIR")  # no negative count (the path may hold "-1")


def test_export_refuses_to_overwrite_without_force(dataset: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rm.hdf5"
    out.write_bytes(b"precious")
    assert main(["dataset", "export", str(dataset), "--format", "robomimic", str(out)]) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == b"precious"
    assert main(["dataset", "export", str(dataset), "--format", "robomimic", str(out), "--force", "--json"]) == 0
    assert h5py.is_hdf5(out)
    act = tmp_path / "act"
    act.mkdir()
    (act / "notes.txt").write_text("mine")
    assert main(["dataset", "export", str(dataset), "--format", "act", str(act)]) == 2
    assert main(["dataset", "export", str(dataset), "--format", "act", str(act), "--force"]) == 0
