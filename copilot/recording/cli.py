"""``copilot dataset info|verify|export|view|plot``, ``copilot bench record`` and ``copilot bench soak``.

``register`` only declares parsers (it runs on every ``copilot`` invocation); each command imports
what it needs when it runs.

``bench record`` runs the controller on the simulated devices (as ``bench loop`` does) and
alternates segments without and with the recorder active (two generated cameras and the state, at
30 Hz, into a demo file), so both figures come from one run on one machine under the same load:
``period_ms_p99_without``, ``period_ms_p99_with`` and ``frames_dropped``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from copilot.cliargs import (
    Parser,
    fraction,
    int_range,
    non_negative_int,
    positive_float,
    positive_int,
    writable_dir,
    writable_file,
)
from copilot.errors import ConfigError
from copilot.jsonio import dumps

__all__ = ["register", "run_record_bench"]

_SETTLE_S = 0.5  # after each switch of segment: connects, thread starts (not measured) [s]


def _emit(result: dict[str, Any], as_json: bool) -> None:
    print(dumps(result) if as_json else dumps(result, indent=2))


# ------------------------------------------------------------------------------------- dataset


def _info(args: argparse.Namespace) -> int:
    from copilot.recording.dataset import info

    result = info(args.path)
    # A damaged file is named with what is wrong, the others are summed up; exit 1 says so.
    code = 1 if result["damaged"] else 0
    if args.json:
        _emit(result, True)
        return code
    share = result["share"]
    cams = ", ".join(f"{k} {v['height']}x{v['width']}" for k, v in result["cameras"].items()) or "none"
    hist = ", ".join(f"{a}: {n}" for a, n in result["alpha_histogram"].items()) or "none"
    print(
        f"{result['path']}: {result['demos']} demos, {result['clips']} clips, {result['steps']} steps, "
        f"{result['duration_s']:.1f} s"
    )
    print(f"  tasks: {', '.join(result['tasks'])}; cameras: {cams}")
    print(f"  alpha histogram (steps): {hist}")
    if result["cameras"]:
        missing = ", ".join(
            f"{k} {v['missing_frames']} of {v['steps']} steps"
            + (f" ({100.0 * v['missing_frames'] / v['steps']:.1f} %)" if v["steps"] else "")
            for k, v in result["cameras"].items()
        )
        print(f"  missing camera frames: {missing}")
    print(
        f"  source: human {share['human']:.1%}, policy {share['policy']:.1%}, hold {share['hold']:.1%}; "
        f"intervention steps {result['intervention_steps']}, pre-intervention {result['pre_intervention_steps']}"
    )
    for p in result["incomplete"]:
        print(f"  incomplete (never closed, ignored): {p}")
    for p in result["truncated"]:
        print(f"  cut short by a full disk (valid up to its last whole step, used for training): {p}")
    for d in result["damaged"]:
        print(f"  damaged (left out): {d['path']}: {d['problem']}")
    return code


def _verify(args: argparse.Namespace) -> int:
    from copilot.recording.dataset import verify

    files, problems, incomplete = verify(args.path)
    if not files:
        print(
            f"{args.path}: no episodes (*.hdf5) to verify" + (f"; {len(incomplete)} incomplete" if incomplete else ""),
            file=sys.stderr,
        )
        return 1
    from copilot.recording.dataset import truncation

    bad = {p.path for p in problems}
    cut = 0
    for f in files:
        if f not in bad:
            why = truncation(f)
            cut += bool(why)
            # Valid up to its last whole step, and used for training as such (docs/dataset.md).
            print(f"ok    {f}" + (f" (incomplete: {why}; valid up to there)" if why else ""))
    for p in problems:
        print(f"FAIL  {p}")
    for path in incomplete:
        print(f"skip  {path}: incomplete (never closed: a crash, or still being written)")
    print(
        f"{len(files) - len(bad)} ok"
        + (f" ({cut} cut short by a full disk)" if cut else "")
        + f", {len(bad)} with problems, {len(incomplete)} incomplete",
        file=sys.stderr,
    )
    return 1 if problems else 0


def _export(args: argparse.Namespace) -> int:
    from copilot.recording.dataset import export_act, export_robomimic

    out = Path(args.out)
    if args.format == "robomimic":
        writable_file(out, "out", overwrite=args.force, parents=True)
    elif out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.force:
        raise ConfigError(f"out {str(out)!r}: exists and is not empty (add --force to write into it)")
    elif not out.exists():
        writable_dir(out, "out", create=False)
    if args.format == "robomimic":
        result = export_robomimic(args.path, args.out, valid_fraction=args.valid_fraction, seed=args.seed, next_obs=args.next_obs)
    elif args.format == "lerobot":
        from copilot.recording.lerobot import LeRobotExportConfig, export_lerobot

        cfg = LeRobotExportConfig(
            video=not args.images,
            codec=args.codec,
            crf=args.crf,
            trained_only=args.trained_only,
            task=args.task,
            overwrite=bool(getattr(args, "force", False)),
        )
        result = export_lerobot(args.path, args.out, cfg)
    else:
        result = export_act(args.path, args.out)
    _emit(result, args.json)
    missing = {c: n for c, n in result.get("missing_frames", {}).items() if n}
    if missing:
        print(
            "steps without a camera frame: "
            + ", ".join(f"{c} {n}" for c, n in missing.items())
            + f"; each written as the last frame that came and flagged ({result['missing_frame_policy']}, see docs/dataset.md)",
            file=sys.stderr,
        )
    return 0


def _view(args: argparse.Namespace) -> int:
    from copilot.recording.viewer import view

    _emit(view(args.path, episode=args.episode, save=args.save), True)
    return 0


def _plot(args: argparse.Namespace) -> int:
    from copilot.recording.viewer import plot

    _emit(plot(args.episode, args.png, frames=args.frames), True)
    return 0


def _add_dataset(sub: argparse._SubParsersAction[Parser]) -> None:
    ds = sub.add_parser("dataset", help="inspect, check and export recorded demos and clips")
    dsub = ds.add_subparsers(dest="dataset", required=True)

    p = dsub.add_parser("info", help="demos, clips, steps, duration, cameras, alpha histogram, shares")
    p.add_argument("path", help="an episode file or a directory of them")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_info)

    p = dsub.add_parser("verify", help="check every file against the schema; exit 1 on any problem")
    p.add_argument("path")
    p.set_defaults(func=_verify)

    p = dsub.add_parser("export", help="write the episodes in robomimic's, ACT's or LeRobot's (v3.0) layout")
    p.add_argument("path")
    p.add_argument("--format", required=True, choices=("robomimic", "act", "lerobot"))
    p.add_argument("out", help="robomimic: the output .hdf5 file; act, lerobot: the output directory")
    p.add_argument("--valid-fraction", type=fraction, default=0.1, help="robomimic: share of demos in mask/valid")
    p.add_argument("--seed", type=non_negative_int, default=0, help="robomimic: seed of the train/valid split")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file (or write into a non-empty directory)")
    p.add_argument(
        "--next-obs",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="robomimic: write next_obs/<key>, which robomimic's SequenceDataset loads by default "
        "(--no-next-obs: half the size, load with load_next_obs=False)",
    )
    p.add_argument("--codec", choices=("h264", "av1"), default="h264", help="lerobot: video codec (PyAV)")
    p.add_argument("--crf", type=int_range(0, 63), default=18, help="lerobot: video quality, lower is closer to the frames")
    p.add_argument("--images", action="store_true", help="lerobot: cameras as PNG images in the parquet files, not videos")
    p.add_argument(
        "--trained-only",
        action="store_true",
        help="lerobot: keep only the steps copilot trains on (demo: human; clip: intervention), "
        "each contiguous run as its own episode",
    )
    p.add_argument("--task", default=None, help="lerobot: the task string of every episode (default: the recording's task)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_export)

    p = dsub.add_parser("view", help="open one episode in rerun: cameras, joints, commands, mode, flags, alpha")
    p.add_argument("path", help="an episode file or a directory of them")
    p.add_argument("--episode", type=non_negative_int, default=0, help="which episode: demos first, then clips, in name order")
    p.add_argument("--save", default=None, metavar="FILE.rrd", help="write a .rrd recording instead of opening the viewer")
    p.set_defaults(func=_view)

    p = dsub.add_parser("plot", help="a picture of one episode: camera contact sheet, joint and gripper traces")
    p.add_argument("episode", help="an episode .hdf5 file")
    p.add_argument("--png", required=True, metavar="FILE", help="the PNG to write")
    p.add_argument("--frames", type=positive_int, default=6, help="camera frames per row of the contact sheet")
    p.set_defaults(func=_plot)


# --------------------------------------------------------------------------------------- bench


def run_record_bench(
    duration_s: float = 60.0,
    *,
    cycles: int | None = None,
    cameras: int = 2,
    width: int = 320,
    height: int = 240,
    fps: float = 30.0,
    rate_hz: float = 30.0,
    noise: int = 8,
    out_dir: str | Path | None = None,
) -> dict[str, Any]:
    """The control loop's period without and with the recorder, alternating in one run.

    Args:
        duration_s: total measured time, split into ``2 * cycles`` equal segments [s].
        cycles: how many (without, with) pairs; default one per 20 s, so that a change of the
            machine's load during the run falls on both sides alike.
        cameras, width, height, fps: the generated cameras [px], [Hz].
        rate_hz: recording rate [Hz].
        noise: pixel noise of the generated images (what makes deflating cost) [0..255].
        out_dir: where the demo files go (default: a temporary directory, deleted afterwards).
    """
    import asyncio

    from copilot.app.run import run_headless
    from copilot.config import CopilotConfig, RecordingConfig
    from copilot.errors import ConfigError

    if cycles is None:
        cycles = max(1, round(duration_s / 20.0))
    if not (duration_s > 0 and cycles >= 1 and cameras >= 0):
        raise ConfigError(f"bench record: need duration > 0, cycles >= 1, cameras >= 0 (got {duration_s}, {cycles}, {cameras})")
    segment = duration_s / (2 * cycles)
    if segment <= 2 * _SETTLE_S:
        raise ConfigError(f"bench record: segments of {segment:.2f} s are too short; give a longer --duration")
    tmp = None if out_dir is not None else tempfile.mkdtemp(prefix="copilot-bench-record-")
    root = Path(out_dir if out_dir is not None else tmp)  # type: ignore[arg-type]
    rec_cfg = RecordingConfig(dir=str(root), task="bench", rate_hz=rate_hz, pre_steps=0)
    result: dict[str, Any] = {}
    cam_args = dict(n=cameras, width=width, height=height, fps=fps, noise=noise)

    async def orchestrate(session: Any) -> None:
        try:
            result.update(await _segments(session, rec_cfg, cam_args, segment, cycles))
        finally:
            session.controller.stop()  # the run lasts as long as the segments do

    # The time limit only guards against a hang: set-ups and closes between segments take time too.
    limit = 2.0 * duration_s + 4 * cycles * _SETTLE_S + 60.0
    try:
        asyncio.run(run_headless(CopilotConfig(), limit, scenario=False, log=lambda s: None, extra=orchestrate))
        if not result:
            raise ConfigError("bench record: the run ended before its segments did")
        result.update(_read_back(root / "bench"))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    result.update(
        {
            "duration_s": duration_s,
            "cycles": cycles,
            "cameras": cameras,
            "width": width,
            "height": height,
            "fps": fps,
            "rate_hz": rate_hz,
        }
    )
    return result


async def _segments(session: Any, rec_cfg: Any, cam: dict[str, Any], segment: float, cycles: int) -> dict[str, Any]:
    import asyncio
    import time

    import numpy as np

    from copilot.messages import OperatorAction
    from copilot.recording.recorder import CameraFeed, Recorder
    from drivers.camera import PatternCamera

    controller = session.controller
    meter = controller.meters["control"]
    periods: dict[str, list[np.ndarray]] = {"without": [], "with": []}
    totals: dict[str, Any] = {"steps": 0, "missed": 0, "dropped": 0, "missing": 0, "peak": 0, "files": 0, "errors": []}

    cpu = {"without": [0.0, 0.0], "with": [0.0, 0.0]}  # process CPU time, wall time [s]

    async def measure(kind: str, seconds: float) -> None:
        start, c0, w0 = meter.ticks, time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        periods[kind].append(meter.periods_ms(last=meter.ticks - start))
        cpu[kind][0] += time.process_time() - c0
        cpu[kind][1] += time.monotonic() - w0

    await asyncio.sleep(1.0)  # the controller's start-up and the resume
    for _ in range(cycles):
        await asyncio.sleep(_SETTLE_S)
        await measure("without", segment - _SETTLE_S)
        cams = [
            PatternCamera(f"cam{i}", width=cam["width"], height=cam["height"], fps=cam["fps"], noise=cam["noise"])
            for i in range(cam["n"])
        ]
        feed = CameraFeed(controller.bus, cams)
        rec = Recorder(
            controller.bus,
            rec_cfg,
            follower_model=controller.pipeline.follower,
            leader_model=controller.pipeline.leader,
            cameras=feed.specs,
            sim=True,
        )
        tasks = [asyncio.create_task(feed.run()), asyncio.create_task(rec.run())]
        await asyncio.sleep(_SETTLE_S)
        controller.send(OperatorAction.RECORD_START, origin="bench")
        await measure("with", segment - _SETTLE_S)
        controller.send(OperatorAction.RECORD_STOP, origin="bench")
        await asyncio.sleep(0.1)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        c = rec.counters
        totals["steps"] += c.steps
        totals["missed"] += c.missed
        totals["dropped"] += c.dropped
        totals["missing"] += c.missing_frames
        totals["peak"] = max(totals["peak"], rec.writer.peak_depth)
        totals["files"] += len(c.files)
        if rec.error:
            totals["errors"].append(rec.error)
    out: dict[str, Any] = {}
    for kind, parts in periods.items():
        p = np.concatenate(parts) if parts else np.zeros(0)
        out[f"period_ms_p99_{kind}"] = round(float(np.percentile(p, 99)), 4) if p.size else 0.0
        out[f"period_ms_p50_{kind}"] = round(float(np.percentile(p, 50)), 4) if p.size else 0.0
        out[f"period_ms_max_{kind}"] = round(float(p.max()), 4) if p.size else 0.0
        out[f"ticks_{kind}"] = int(p.size)
        # The process's CPU use: what the recorder costs, whatever else the machine is doing.
        out[f"cpu_percent_{kind}"] = round(100.0 * cpu[kind][0] / cpu[kind][1], 1) if cpu[kind][1] else 0.0
    base = out["period_ms_p99_without"]
    out["p99_increase_pct"] = round(100.0 * (out["period_ms_p99_with"] / base - 1.0), 2) if base else 0.0
    out["steps_recorded"] = totals["steps"]
    out["steps_missed"] = totals["missed"]  # recording ticks the event loop was too late for
    out["steps_dropped"] = totals["dropped"]
    out["missing_frames"] = totals["missing"]
    out["frames_dropped"] = totals["dropped"] * cam["n"] + totals["missing"]
    out["queue_peak"] = totals["peak"]
    out["files"] = totals["files"]
    out["errors"] = totals["errors"]
    return out


def _read_back(root: Path) -> dict[str, Any]:
    """What the files say: frames stored, bytes, and camera frames the 30 Hz sampling skipped or repeated."""
    import h5py
    import numpy as np

    frames = skipped = repeated = 0
    size = 0
    for f in sorted(root.rglob("*.hdf5")):
        size += f.stat().st_size
        with h5py.File(f, "r") as h:
            for ds in h["frame_seq"].values() if "frame_seq" in h else ():
                seq = np.asarray(ds)
                seq = seq[seq >= 0]
                frames += int(seq.size)
                if seq.size > 1:
                    d = np.diff(seq)
                    repeated += int(np.count_nonzero(d == 0))
                    skipped += int(np.sum(np.maximum(d - 1, 0)))
    return {
        "frames_recorded": frames,
        "camera_frames_skipped": skipped,
        "camera_frames_repeated": repeated,
        "bytes_written": size,
    }


def _bench_record(args: argparse.Namespace) -> int:
    if args.load is not None:
        from copilot.app.bench_record import run_record_load_bench

        _emit(run_record_load_bench(args.duration, load=args.load), args.json)
        return 0
    result = run_record_bench(
        args.duration,
        cycles=args.cycles,
        cameras=args.cameras,
        width=args.width,
        height=args.height,
        fps=args.fps,
        rate_hz=args.rate,
        noise=args.noise,
        out_dir=args.dir,
    )
    _emit(result, args.json)
    return 0


def _add_bench(bench: argparse._SubParsersAction[Parser]) -> None:
    p = bench.add_parser("record", help="control-loop period p99 without and with the recorder, in one run")
    p.add_argument(
        "--duration",
        type=positive_float,
        default=60.0,
        help="measured time, all segments together [s]; half of it records (1200: the 10 min soak)",
    )
    p.add_argument("--cycles", type=positive_int, default=None, help="(without, with) segment pairs (default: one per 20 s)")
    p.add_argument("--cameras", type=non_negative_int, default=2, help="generated cameras")
    p.add_argument("--width", type=positive_int, default=320, help="camera image width [px]")
    p.add_argument("--height", type=positive_int, default=240, help="camera image height [px]")
    p.add_argument("--fps", type=positive_float, default=30.0, help="camera frame rate [Hz]")
    p.add_argument("--rate", type=positive_float, default=30.0, help="recording rate [Hz]")
    p.add_argument("--noise", type=int_range(0, 255), default=8, help="pixel noise of the generated images [0..255]")
    p.add_argument("--dir", default=None, help="keep the demo files here (default: a temporary directory)")
    p.add_argument(
        "--load",
        type=non_negative_int,
        default=None,
        metavar="N",
        help="instead: the recorded scripted scenario (both MuJoCo cameras) for --duration, quiet and then beside N "
        "CPU hogs, with the targets (>= 995 Hz, p99 <= 1.3 ms, tracking p99 <= 3 mm, missing frames <= 1 %%) "
        "(default: the alternating segments)",
    )
    p.add_argument("--json", action="store_true", help="print compact JSON on one line")
    p.set_defaults(func=_bench_record)

    s = bench.add_parser(
        "soak", help="the recorded scenario for N minutes: memory, descriptors, drops, missing frames, p99 per minute"
    )
    s.add_argument("--minutes", type=positive_int, default=30, help="minutes of soak, one recorded scenario each (default: 30)")
    s.add_argument("--json", action="store_true", help="print compact JSON on one line")
    s.set_defaults(func=_bench_soak)


def _bench_soak(args: argparse.Namespace) -> int:
    from copilot.app.bench_record import run_soak

    _emit(run_soak(args.minutes, progress=lambda line: print(line, file=sys.stderr)), args.json)
    return 0


def register(sub: argparse._SubParsersAction[Parser], bench: argparse._SubParsersAction[Parser]) -> None:
    """Add ``dataset`` to the top-level commands and ``record`` and ``soak`` to ``bench``."""
    _add_dataset(sub)
    _add_bench(bench)
