"""The field's formats from a real recording (``copilot run --sim --headless --record``, both cameras):
LeRobotDataset v3.0 (checked from the files: pyarrow schemas, the videos decode to the recorded
frames, the stats agree with the data; and with ``lerobot`` itself when it is importable),
robomimic as its ``SequenceDataset`` reads it with default arguments, the import back into
``copilot train``, and the episode viewer and plot."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")
pd = pytest.importorskip("pandas")

from copilot.cli import main  # noqa: E402
from copilot.recording.dataset import frame_fill  # noqa: E402
from copilot.recording.lerobot import IMAGE_PREFIX, MISSING_PREFIX, QUANTILES, trained_steps  # noqa: E402

CAMERAS = ("agentview", "wrist")
STATS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A few seconds of the scripted headless scenario, recorded: one demo and one takeover clip."""
    # The scenario's takeover lasts 0.15 of the run; on a machine so loaded that the recorder's loop
    # misses that whole window the clip holds no step of its own and is deleted (by design): the
    # run is then made once more, the data being what these tests are about, not the scenario.
    for _attempt in range(2):
        root = tmp_path_factory.mktemp("rec")
        cmd = [
            sys.executable,
            "-c",
            "import sys; from copilot.cli import main; sys.exit(main())",
            "run",
            "--sim",
            "--headless",
            "--duration",
            "8",
            "--record",
            str(root),
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
        assert done.returncode == 0, done.stdout + done.stderr
        kinds = sorted(f.parent.name for f in root.rglob("*.hdf5"))
        if kinds == ["clips", "demos"]:
            return root
    raise AssertionError(f"the recording holds {kinds}, not one demo and one clip:\n{done.stdout}{done.stderr}")


def _sources(recording: Path) -> list[Path]:
    return sorted(recording.rglob("demos/*.hdf5")) + sorted(recording.rglob("clips/*.hdf5"))


def _exported_images(f: Path, cam: str) -> np.ndarray:
    """A file's frames of ``cam`` as every export writes them: a missing frame repeats the last one."""
    with h5py.File(f) as h:
        return h[f"images/{cam}"][:][frame_fill(h[f"frame_seq/{cam}"][:] < 0)]


@pytest.fixture(scope="module")
def lerobot(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lr") / "ds"
    assert main(["dataset", "export", str(recording), "--format", "lerobot", str(out), "--json"]) == 0
    return out


def _column(table, key: str) -> np.ndarray:
    col = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy().reshape(len(col), col.type.list_size)
    return col.to_numpy(zero_copy_only=False)


def _data(root: Path):
    return pa.concat_tables([pq.read_table(f) for f in sorted((root / "data").glob("*/*.parquet"))])


def _episodes(root: Path) -> list[dict]:
    rows = pa.concat_tables([pq.read_table(f) for f in sorted((root / "meta/episodes").glob("*/*.parquet"))]).to_pylist()
    return sorted(rows, key=lambda r: r["episode_index"])


# ------------------------------------------------------------------------------------- LeRobot


def test_lerobot_layout_info_and_schemas(recording: Path, lerobot: Path) -> None:
    info = json.loads((lerobot / "meta/info.json").read_text())
    sources = _sources(recording)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and isinstance(info["fps"], int)
    assert info["total_episodes"] == len(sources) and info["total_tasks"] == 1 and info["robot_type"] == "panda"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["splits"] == {"train": f"0:{len(sources)}"}
    feats = info["features"]
    joints = json.loads(h5py.File(sources[0]).attrs["follower_joint_names"])
    assert feats["observation.state"] == {"dtype": "float32", "shape": [8], "names": [*joints, "gripper"]}
    assert feats["action"]["shape"] == [8] and feats["action"]["names"] == [*joints, "gripper"]
    for cam in CAMERAS:
        ft = feats[IMAGE_PREFIX + cam]
        assert ft["dtype"] == "video" and ft["shape"] == [240, 320, 3] and ft["names"] == ["height", "width", "channels"]
        assert ft["info"]["video.codec"] == "h264" and ft["info"]["video.fps"] == 30
        assert (lerobot / f"videos/{IMAGE_PREFIX}{cam}/chunk-000/file-000.mp4").is_file()
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index", "intervention", "source"):
        assert feats[key]["shape"] == [1]
    for cam in CAMERAS:
        assert feats[MISSING_PREFIX + cam] == {"dtype": "bool", "shape": [1], "names": None}
    # every non-video feature is a parquet column of the type LeRobot's features map to
    schema = pq.read_schema(lerobot / "data/chunk-000/file-000.parquet")
    assert set(schema.names) == {k for k, f in feats.items() if f["dtype"] != "video"}
    for key in ("observation.state", "action", "ee_pose"):
        t = schema.field(key).type
        assert pa.types.is_fixed_size_list(t) and t.list_size == feats[key]["shape"][0] and t.value_type == pa.float32()
    assert schema.field("timestamp").type == pa.float32()
    for key in ("frame_index", "episode_index", "index", "task_index"):
        assert schema.field(key).type == pa.int64()
    assert schema.field("intervention").type == pa.bool_() and schema.field("source").type == pa.string()
    tasks = pd.read_parquet(lerobot / "meta/tasks.parquet")
    assert list(tasks.index) == ["default"] and list(tasks["task_index"]) == [0] and tasks.index.name == "task"

    table = _data(lerobot)
    assert table.num_rows == info["total_frames"]
    np.testing.assert_array_equal(_column(table, "index"), np.arange(table.num_rows))
    episodes = _episodes(lerobot)
    assert [e["episode_index"] for e in episodes] == list(range(len(sources)))
    start = 0
    for ep, src in zip(episodes, sources):
        with h5py.File(src) as h:
            n = h["time_ns"].shape[0]
            assert ep["length"] == n and ep["tasks"] == ["default"]
            assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (start, start + n)
            assert ep["copilot/kind"] == h.attrs["kind"] and ep["data/chunk_index"] == 0 == ep["data/file_index"]
            rows = table.slice(start, n)
            np.testing.assert_array_equal(_column(rows, "episode_index"), ep["episode_index"])
            np.testing.assert_array_equal(_column(rows, "frame_index"), np.arange(n))
            np.testing.assert_allclose(_column(rows, "timestamp"), np.arange(n) / 30, atol=1e-6)
            state = np.concatenate([h["obs/q"][:], h["obs/gripper"][:][:, None]], axis=1).astype(np.float32)
            action = np.concatenate([h["action/q"][:], h["action/gripper"][:][:, None]], axis=1).astype(np.float32)
            np.testing.assert_array_equal(_column(rows, "observation.state"), state)
            np.testing.assert_array_equal(_column(rows, "action"), action)
            np.testing.assert_array_equal(
                _column(rows, "ee_pose"), np.concatenate([h["obs/ee_pos"][:], h["obs/ee_quat"][:]], 1).astype(np.float32)
            )
            np.testing.assert_array_equal(_column(rows, "intervention"), h["intervention"][:].astype(bool))
            np.testing.assert_array_equal(_column(rows, "is_pre_intervention"), h["pre_intervention"][:].astype(bool))
            names = {0: "human", 1: "policy", 2: "hold"}
            assert list(_column(rows, "source")) == [names[int(s)] for s in h["source"][:]]
            for cam in CAMERAS:
                key = f"videos/{IMAGE_PREFIX}{cam}"
                assert ep[f"{key}/from_timestamp"] == pytest.approx(start / 30)
                assert ep[f"{key}/to_timestamp"] == pytest.approx((start + n) / 30)
        start += n
    assert "pre_intervention" not in schema.names and any(_column(table, "is_pre_intervention"))


def _decode_all(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames, ts = [], []
        for f in c.decode(s):
            frames.append(f.to_ndarray(format="rgb24"))
            ts.append(float(f.pts * s.time_base))
    return np.stack(frames), np.array(ts)


def _check_videos(recording: Path, root: Path, mean_tol: float) -> None:
    episodes = _episodes(root)
    for cam in CAMERAS:
        key = IMAGE_PREFIX + cam
        frames, ts = _decode_all(root / f"videos/{key}/chunk-000/file-000.mp4")
        recorded = np.concatenate([_exported_images(f, cam) for f in _sources(recording)])
        rendered = np.concatenate([h5py.File(f)[f"frame_seq/{cam}"][:] for f in _sources(recording)]) >= 0
        assert frames.shape == recorded.shape
        # LeRobot finds frame t of an episode at from_timestamp + t / fps (tolerance 1e-4 s)
        expect = np.concatenate([e[f"videos/{key}/from_timestamp"] + np.arange(e["length"]) / 30 for e in episodes])
        np.testing.assert_allclose(ts, expect, atol=1e-4)
        err = np.abs(frames.astype(np.int16) - recorded.astype(np.int16))
        assert err.mean() < mean_tol, f"{cam}: mean abs error {err.mean():.2f}"
        assert np.percentile(err, 99) < 40
        if rendered.any():  # the rendered frames alone (a busy machine's camera misses some: repeated ones)
            assert err[rendered].mean() < mean_tol, f"{cam}: mean abs error {err[rendered].mean():.2f} on rendered frames"


def test_lerobot_video_decodes_to_the_recorded_frames(recording: Path, lerobot: Path) -> None:
    _check_videos(recording, lerobot, mean_tol=2.0)


def test_lerobot_av1_video_decodes_to_the_recorded_frames(recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "av1"
    assert main(["dataset", "export", str(recording), "--format", "lerobot", str(out), "--codec", "av1", "--crf", "30"]) == 0
    assert json.loads((out / "meta/info.json").read_text())["features"][IMAGE_PREFIX + "wrist"]["info"]["video.codec"] == "av1"
    _check_videos(recording, out, mean_tol=3.0)


def _expected_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    x = x.astype(np.float64).reshape(x.shape[0], -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([x.shape[0]])}
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0)):
        out[f"q{round(q * 100):02d}"] = v
    return out


def test_lerobot_stats_agree_with_the_data(recording: Path, lerobot: Path) -> None:
    stats = json.loads((lerobot / "meta/stats.json").read_text())
    table = _data(lerobot)
    for key in ("observation.state", "action", "ee_pose", "timestamp", "intervention", "frame_index"):
        want = _expected_stats(_column(table, key))
        assert set(stats[key]) == set(STATS)
        for s in STATS:
            np.testing.assert_allclose(stats[key][s], want[s], rtol=1e-5, atol=1e-6, err_msg=f"{key} {s}")
    assert "source" not in stats  # strings have none, as in LeRobot
    for ep in _episodes(lerobot):
        rows = table.slice(ep["dataset_from_index"], ep["length"])
        want = _expected_stats(_column(rows, "action"))
        for s in STATS:
            np.testing.assert_allclose(ep[f"stats/action/{s}"], want[s], rtol=1e-5, atol=1e-6)
    # images: per channel in [0, 1], shape (3, 1, 1), over every frame of these short episodes (under
    # 100 frames each), strided to about 150 px as LeRobot does (320 px wide: every second pixel)
    recorded = np.concatenate([_exported_images(f, "wrist")[:, ::2, ::2] for f in _sources(recording)])
    img = stats[IMAGE_PREFIX + "wrist"]
    assert np.asarray(img["mean"]).shape == (3, 1, 1) and img["count"] == [recorded.shape[0]]
    np.testing.assert_allclose(np.asarray(img["mean"]).ravel(), recorded.reshape(-1, 3).mean(0) / 255, atol=1e-9)
    np.testing.assert_allclose(np.asarray(img["max"]).ravel(), recorded.reshape(-1, 3).max(0) / 255, atol=1e-9)


def test_lerobot_trained_only_keeps_the_trained_steps_as_episodes(recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "trained"
    assert (
        main(
            [
                "dataset",
                "export",
                str(recording),
                "--format",
                "lerobot",
                str(out),
                "--trained-only",
                "--images",
                "--task",
                "reach the can",
            ]
        )
        == 0
    )
    table = _data(out)
    episodes = _episodes(out)
    assert set(_column(table, "source")) == {"human"} and _column(table, "intervention").all()
    expected_runs = []
    for src in _sources(recording):
        with h5py.File(src) as h:
            mask = trained_steps(h.attrs["kind"], h["source"][:], h["intervention"][:])
            edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
            expected_runs += [(src, a, b) for a, b in zip(edges[::2], edges[1::2])]
    assert [(e["copilot/first_step"], e["length"]) for e in episodes] == [(a, b - a) for _, a, b in expected_runs]
    assert pd.read_parquet(out / "meta/tasks.parquet").index.tolist() == ["reach the can"]
    # images mode: PNGs in the parquet file, exactly the recorded frames
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"][IMAGE_PREFIX + "agentview"]["dtype"] == "image" and info["video_path"] is None
    assert not (out / "videos").exists()
    import cv2

    for ep, (src, a, b) in zip(episodes, expected_runs):
        cells = table.slice(ep["dataset_from_index"], ep["length"]).column(IMAGE_PREFIX + "agentview").to_pylist()
        got = np.stack([cv2.imdecode(np.frombuffer(c["bytes"], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1] for c in cells])
        np.testing.assert_array_equal(got, _exported_images(src, "agentview")[a:b])
    # read back for training: every frame is a sample, the PNGs decode to the recorded frames
    from policy.data import read_lerobot_episodes

    back = read_lerobot_episodes(out, cameras=("agentview",), image_hw=(240, 320))
    assert len(back) == len(expected_runs) and all(e.sample.all() for e in back)
    for ep, (src, a, b) in zip(back, expected_runs):
        np.testing.assert_array_equal(ep.images["agentview"], _exported_images(src, "agentview")[a:b])


def test_lerobot_files_roll_over_at_their_size_limit(recording: Path, tmp_path: Path, monkeypatch) -> None:
    """Past data_files_size_in_mb / video_files_size_in_mb an episode starts the next file; the
    episodes' indices point into the right one and the data reads back whole."""
    import copilot.recording.lerobot as lr

    monkeypatch.setattr(lr, "_MB", 1024)  # limits of 1 KiB: every episode after the first opens a new file
    out = tmp_path / "rolled"
    lr.export_lerobot(recording, out, lr.LeRobotExportConfig(data_files_size_in_mb=1, video_files_size_in_mb=1))
    episodes = _episodes(out)
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in episodes] == [(0, 0), (0, 1)]
    for cam in CAMERAS:
        key = f"videos/{IMAGE_PREFIX}{cam}"
        assert [(e[f"{key}/file_index"], e[f"{key}/from_timestamp"]) for e in episodes] == [(0, 0.0), (1, 0.0)]
        assert (out / f"{key}/chunk-000/file-001.mp4").is_file()
    back = list(lr.read_lerobot(out, cameras=CAMERAS))
    for ep, src in zip(back, _sources(recording)):
        with h5py.File(src) as h:
            np.testing.assert_array_equal(ep.action[:, :7], h["action/q"][:].astype(np.float32))
            assert np.abs(ep.images["wrist"].astype(int) - _exported_images(src, "wrist")).mean() < 2.0


def test_lerobot_export_refuses_an_existing_output_and_a_broken_dataset(
    recording: Path, lerobot: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    assert main(["dataset", "export", str(recording), "--format", "lerobot", str(lerobot)]) != 0
    assert "exists" in capsys.readouterr().err
    assert (lerobot / "meta/info.json").is_file()  # untouched
    broken = tmp_path / "broken"
    shutil.copytree(recording, broken)
    f = next(broken.rglob("demos/*.hdf5"))
    with h5py.File(f, "r+") as h:
        del h["action/q"]
    assert main(["dataset", "export", str(broken), "--format", "lerobot", str(tmp_path / "x")]) != 0
    assert "problems" in capsys.readouterr().err and not (tmp_path / "x").exists()
    # a failure half-way leaves nothing behind
    import copilot.recording.lerobot as lr

    def fail(self, frames):
        raise OSError("disk full")

    monkeypatch.setattr(lr._VideoFile, "write", fail)
    with pytest.raises(OSError, match="disk full"):
        lr.export_lerobot(recording, tmp_path / "y")
    assert not (tmp_path / "y").exists() and not (tmp_path / "y.tmp").exists()


def test_lerobot_export_of_an_odd_sized_camera_needs_images(recording: Path, tmp_path: Path) -> None:
    from copilot.errors import DatasetError
    from copilot.recording.lerobot import LeRobotExportConfig, export_lerobot, read_lerobot

    odd = tmp_path / "odd"
    shutil.copytree(recording, odd)
    for f in odd.rglob("*.hdf5"):
        with h5py.File(f, "r+") as h:
            frames = h["images/wrist"][:, :5, :7]
            del h["images/wrist"]
            h.create_dataset("images/wrist", data=frames, chunks=(1, 5, 7, 3), compression="gzip")
    with pytest.raises(DatasetError, match="odd height or width"):
        export_lerobot(odd, tmp_path / "v")
    export_lerobot(odd, tmp_path / "i", LeRobotExportConfig(video=False))
    back = list(read_lerobot(tmp_path / "i", cameras=["wrist"]))
    np.testing.assert_array_equal(back[0].images["wrist"], _exported_images(_sources(odd)[0], "wrist"))


_LEROBOT_CHECK = """
import sys, json
import numpy as np, h5py
from lerobot.datasets import LeRobotDataset

root, src = sys.argv[1], sys.argv[2]
ds = LeRobotDataset("copilot/test", root=root)
fps = ds.fps
assert ds.num_episodes == 2 and fps == 30, (ds.num_episodes, fps)
with h5py.File(src) as h:
    for i in (0, 3, h["time_ns"].shape[0] - 1):
        item = ds[i]
        np.testing.assert_allclose(item["action"].numpy()[:7], h["action/q"][i], rtol=1e-6)
        np.testing.assert_allclose(item["observation.state"].numpy()[7], h["obs/gripper"][i], rtol=1e-6)
        frame = item["observation.images.wrist"].numpy().transpose(1, 2, 0) * 255
        assert np.abs(frame - h["images/wrist"][i]).mean() < 3
        assert item["task"] == "default" and item["source"] in ("human", "policy", "hold")
# ACT-style windows: an action chunk and two frames, padded at the episode's end
ds = LeRobotDataset("copilot/test", root=root, delta_timestamps={
    "action": [k / fps for k in range(10)], "observation.images.agentview": [-1 / fps, 0.0]})
last = ds.meta.episodes[0]["dataset_to_index"] - 1
item = ds[last]
assert tuple(item["action"].shape) == (10, 8) and item["action_is_pad"][1:].all()
assert tuple(item["observation.images.agentview"].shape) == (2, 3, 240, 320)
print("lerobot ok")
"""


def test_lerobot_dataset_loads_in_lerobot_when_installed(recording: Path, lerobot: Path) -> None:
    """With ``lerobot`` itself (Python >= 3.12): importable here, or in the interpreter named by
    COPILOT_LEROBOT_PYTHON (a venv with ``lerobot[dataset]``); skipped otherwise."""
    import importlib.util
    import os

    python = sys.executable if importlib.util.find_spec("lerobot") else os.environ.get("COPILOT_LEROBOT_PYTHON")
    if not python:
        pytest.skip("lerobot is not installed (it needs Python >= 3.12); set COPILOT_LEROBOT_PYTHON to check with it")
    src = _sources(recording)[0]
    done = subprocess.run(
        [python, "-c", _LEROBOT_CHECK, str(lerobot), str(src)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert done.returncode == 0 and "lerobot ok" in done.stdout, done.stdout + done.stderr[-3000:]


# ------------------------------------------------------------------------------ missing frames


def _with_missing_frames(recording: Path, dst: Path, steps: slice) -> tuple[Path, int]:
    """A copy of the recording whose demo lost the agentview frames of ``steps`` as the recorder
    stores a frame that never came (black image, stamp 0, ``frame_seq`` -1)."""
    shutil.copytree(recording, dst)
    (demo,) = dst.rglob("demos/*.hdf5")
    with h5py.File(demo, "r+") as h:
        seq = h["frame_seq/agentview"][:]
        seq[steps] = -1
        h["frame_seq/agentview"][:] = seq
        stamps = h["stamps/agentview"][:]
        stamps[steps] = 0
        h["stamps/agentview"][:] = stamps
        images = h["images/agentview"]
        for i in range(*steps.indices(seq.size)):
            images[i] = 0
        missing = int(np.count_nonzero(seq < 0))
        images.attrs["missing_frames"] = missing
    return demo, missing


def test_every_export_counts_the_missing_frames_and_repeats_the_last_one(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 32: the LeRobot export wrote black frames into the video without a word."""
    root = tmp_path / "rec"
    (orig,) = recording.rglob("demos/*.hdf5")
    with h5py.File(orig) as h:
        have = np.flatnonzero(h["frame_seq/agentview"][:] >= 0)
    assert have.size, "the recording's demo has no agentview frame at all"
    first = int(have[0])  # the frames after the first one that came go missing
    cut = slice(first + 1, first + 7)
    demo, missing = _with_missing_frames(recording, root, cut)
    assert missing >= 6
    assert main(["dataset", "info", str(root), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["cameras"]["agentview"]["missing_frames"] >= missing and info["cameras"]["agentview"]["steps"] == info["steps"]
    assert main(["dataset", "info", str(root)]) == 0
    assert f"missing camera frames: agentview {info['cameras']['agentview']['missing_frames']} of {info['steps']} steps" in (
        capsys.readouterr().out
    )
    with h5py.File(demo) as h:
        seq = h["frame_seq/agentview"][:]
        want = h["images/agentview"][:][frame_fill(seq < 0)]
    assert want[cut].any() and (want[cut] == want[first]).all()  # repeated, not black
    exports = {
        "act": tmp_path / "act",
        "robomimic": tmp_path / "rm.hdf5",
        "lerobot": tmp_path / "lr",
    }
    for fmt, out in exports.items():
        assert main(["dataset", "export", str(root), "--format", fmt, str(out), "--json"]) == 0
        said = capsys.readouterr()
        result = json.loads(said.out.splitlines()[-1])
        assert result["missing_frames"]["agentview"] == info["cameras"]["agentview"]["missing_frames"], fmt
        assert result["missing_frame_policy"] == "repeat-last"
        assert "steps without a camera frame: agentview" in said.err
    with h5py.File(exports["act"] / "episode_0.hdf5") as h:
        np.testing.assert_array_equal(h["observations/images/agentview"][:], want)
        np.testing.assert_array_equal(h["missing_frames/agentview"][:], seq < 0)
    with h5py.File(exports["robomimic"]) as h:
        np.testing.assert_array_equal(h["data/demo_0/obs/agentview_image"][:], want)
        np.testing.assert_array_equal(h["data/demo_0/missing_frames/agentview"][:], seq < 0)
    table = _data(exports["lerobot"])
    flags = _column(table, MISSING_PREFIX + "agentview")[: seq.size]
    np.testing.assert_array_equal(flags, seq < 0)
    frames, _ = _decode_all(exports["lerobot"] / f"videos/{IMAGE_PREFIX}agentview/chunk-000/file-000.mp4")
    assert frames[cut].mean() > 20 and np.abs(frames[cut].astype(int) - frames[first].astype(int)).mean() < 3  # no black


# ------------------------------------------------------------------------------------ robomimic


def test_robomimic_export_loads_with_sequence_datasets_defaults(recording: Path, tmp_path: Path) -> None:
    """Every read robomimic's SequenceDataset makes with its default arguments (load_next_obs=True,
    dataset_keys=("actions", "rewards", "dones"), filter_by_attribute=None)."""
    out = tmp_path / "rm.hdf5"
    assert main(["dataset", "export", str(recording), "--format", "robomimic", str(out)]) == 0
    with h5py.File(out) as f:
        demos = sorted(f["data"].keys(), key=lambda d: int(d[5:]))
        for d in demos:
            g = f[f"data/{d}"]
            n = int(g.attrs["num_samples"])
            assert set(g["next_obs"]) == set(g["obs"])
            for k in g["obs"]:
                obs, nxt = g[f"obs/{k}"][()], g[f"next_obs/{k}"][()]
                assert obs.shape[0] == n and nxt.shape == obs.shape
                np.testing.assert_array_equal(nxt[:-1], obs[1:])
                np.testing.assert_array_equal(nxt[-1], obs[-1])
            for k in ("actions", "rewards", "dones"):
                assert g[k].shape[0] == n
            assert g["dones"][-1] == 1
        assert {f"{c}_image" for c in CAMERAS} <= set(f[f"data/{demos[0]}/next_obs"])
    small = tmp_path / "small.hdf5"
    assert main(["dataset", "export", str(recording), "--format", "robomimic", str(small), "--no-next-obs"]) == 0
    with h5py.File(small) as f:
        assert all("next_obs" not in f[f"data/{d}"] for d in f["data"])
    assert small.stat().st_size < 0.7 * out.stat().st_size


def _strict(name: str) -> None:
    raise AssertionError(f"{name} is not JSON")


def test_the_exports_json_is_strict(recording: Path, lerobot: Path, tmp_path: Path) -> None:
    """Issue 35: robomimic's env_args and LeRobot's meta files parse with any JSON parser (no NaN,
    no Infinity), whatever the recording holds (the policy's proposals are NaN where it had none)."""
    out = tmp_path / "rm.hdf5"
    assert main(["dataset", "export", str(recording), "--format", "robomimic", str(out), "--no-next-obs"]) == 0
    with h5py.File(out) as f:
        env = json.loads(f["data"].attrs["env_args"], parse_constant=_strict)
    assert env["type"] == 0 and env["env_kwargs"]["cameras"] == list(CAMERAS)
    for name in ("info.json", "stats.json"):
        json.loads((lerobot / "meta" / name).read_text(), parse_constant=_strict)


def test_robomimic_export_loads_in_robomimic_when_installed(recording: Path, tmp_path: Path) -> None:
    rm_dataset = pytest.importorskip("robomimic.utils.dataset")  # not a dependency: skipped unless installed
    obs_utils = pytest.importorskip("robomimic.utils.obs_utils")
    out = tmp_path / "rm.hdf5"
    assert main(["dataset", "export", str(recording), "--format", "robomimic", str(out)]) == 0
    with h5py.File(out) as f:
        keys = sorted(f["data/demo_0/obs"])
    obs_utils.initialize_obs_modality_mapping_from_dict(
        {"low_dim": [k for k in keys if not k.endswith("_image")], "rgb": [k for k in keys if k.endswith("_image")]}
    )
    ds = rm_dataset.SequenceDataset(hdf5_path=str(out), obs_keys=keys, dataset_keys=("actions", "rewards", "dones"))
    item = ds[1]
    assert set(item["next_obs"]) == set(keys) and item["actions"].shape[-1] == 8


# ---------------------------------------------------------------------------------- import back


def test_train_accepts_the_lerobot_export(recording: Path, lerobot: Path, tmp_path: Path) -> None:
    from policy.checkpoint import load_checkpoint
    from policy.data import load_episodes

    hw = (48, 64)
    mine = load_episodes([recording], cameras=CAMERAS, image_hw=hw)
    back = load_episodes([lerobot], cameras=CAMERAS, image_hw=hw)
    order = {p.relative_to(recording).as_posix(): i for i, p in enumerate(_sources(recording))}
    mine = sorted(mine, key=lambda e: order[e.name])
    assert [e.kind for e in back] == [e.kind for e in mine]
    for a, b in zip(mine, back):
        assert b.joint_names == a.joint_names and b.rate_hz == a.rate_hz
        np.testing.assert_array_equal(b.state, a.state)
        np.testing.assert_array_equal(b.action, a.action)
        np.testing.assert_array_equal(b.sample, a.sample)
        for cam in CAMERAS:
            # The frames that came (the export repeats the last one where none did; see docs/dataset.md)
            with h5py.File(recording / a.name) as h:
                came = h[f"frame_seq/{cam}"][:] >= 0
            assert np.abs(b.images[cam][came].astype(int) - a.images[cam][came]).mean() < 2.0
    ckpt = tmp_path / "p.safetensors"
    assert (
        main(
            [
                "train",
                "--data",
                str(lerobot),
                "--out",
                str(ckpt),
                "--steps",
                "2",
                "--batch-size",
                "4",
                "--set",
                "model.d_model=32",
                "--set",
                "model.heads=2",
                "--set",
                "model.ff_dim=32",
                "--set",
                "model.enc_layers=1",
                "--set",
                "model.dec_layers=1",
                "--set",
                "model.cvae_layers=1",
                "--set",
                "model.chunk=5",
                "--set",
                "train.val_fraction=0",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    ck = load_checkpoint(ckpt)
    assert ck.rate_hz == 30.0 and list(ck.joint_names) == list(mine[0].joint_names)


# ------------------------------------------------------------------------------- view and plot


def test_plot_draws_frames_traces_and_shades_the_takeover(recording: Path, tmp_path: Path) -> None:
    import cv2

    from copilot.recording.viewer import SHADE, load_episode, plot_layout

    clip = next(recording.rglob("clips/*.hdf5"))
    png = tmp_path / "clip.png"
    assert main(["dataset", "plot", str(clip), "--png", str(png), "--frames", "5"]) == 0
    img = cv2.imread(str(png))
    n = h5py.File(clip)["time_ns"].shape[0]
    picks = np.round(np.linspace(0, n - 1, 5)).astype(int)
    ep = load_episode(clip, frames=picks)
    lay = plot_layout(1200, 2, 5, (240, 320))
    assert img.shape == (lay["size"][1], 1200, 3)
    x0, y0, x1, y1 = lay["joints"]
    tmax = ep.t[-1]
    # at the time of an intervention step, the panel's background is the takeover shade; at a
    # pre-intervention step, the pre-intervention shade
    for flag, shade in ((ep.intervention, SHADE["intervention"]), (ep.pre, SHADE["pre"])):
        i = int(np.flatnonzero(flag)[len(np.flatnonzero(flag)) // 2])
        col = img[y0 + 2 : y1 - 2, int(x0 + ep.t[i] / tmax * (x1 - x0))]
        assert (np.abs(col.astype(int) - shade).sum(axis=1) == 0).mean() > 0.5
    # the contact sheet holds the recorded frames (resized), framed red where the person drove
    cell_w, cell_h = lay["cell"][:2]
    assert list(ep.frames) == list(picks)
    for col, _ in enumerate(picks):
        tile = img[20 + 3 : 20 + cell_h - 3, col * cell_w + 3 : (col + 1) * cell_w - 3]
        want = cv2.resize(
            np.ascontiguousarray(ep.images["agentview"][col][:, :, ::-1]), (cell_w - 6, cell_h - 6), interpolation=cv2.INTER_AREA
        )
        inner = (slice(4, -4), slice(4, -4))  # inside the border
        np.testing.assert_array_equal(tile[inner], want[inner])


def test_view_saves_an_rrd_with_cameras_joints_and_flags(recording: Path, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    rrd = tmp_path / "ep.rrd"
    assert main(["dataset", "view", str(recording), "--episode", "1", "--save", str(rrd)]) == 0
    assert rrd.stat().st_size > 0
    cli = Path(sys.executable).parent / "rerun"
    if not cli.exists():
        pytest.skip("the rerun command line is not installed next to python")
    env = {"RERUN_ANALYTICS": "false", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    assert subprocess.run([str(cli), "rrd", "verify", str(rrd)], capture_output=True, env=env, timeout=60).returncode == 0
    printed = subprocess.run([str(cli), "rrd", "print", str(rrd)], capture_output=True, text=True, env=env, timeout=60).stdout
    for entity in (
        "/cameras/agentview",
        "/cameras/wrist",
        "/joints/panda_joint1/observed",
        "/joints/panda_joint1/command",
        "/gripper/command",
        "/flags/intervention",
        "/flags/mode",
        "/map/alpha",
    ):
        assert entity in printed, entity
    assert main(["dataset", "view", str(recording), "--episode", "9", "--save", str(rrd)]) != 0


def test_image_stats_from_pixel_histograms_equal_numpys() -> None:
    """The global image stats come from per-channel histograms (constant memory); they are numpy's numbers."""
    from copilot.recording.lerobot import feature_stats, histogram_stats, pixel_histogram

    rng = np.random.default_rng(0)
    for shape in [(5, 20, 30, 3), (1, 1, 1, 3), (3, 7, 9, 3)]:
        x = rng.integers(0, 256, shape, dtype=np.uint8)
        x[..., 1] = 7  # a constant channel
        want, got = feature_stats(x, image=True), histogram_stats(pixel_histogram(x), shape[0])
        assert set(got) == set(want) == set(STATS)
        for k in want:
            np.testing.assert_allclose(got[k], want[k], atol=1e-12, err_msg=k)
