"""Looking at one recorded episode: ``copilot dataset view`` (rerun) and ``copilot dataset plot`` (a PNG).

``view`` logs an episode to rerun (the optional ``[viewer]`` extra, ``rerun-sdk``) on two timelines,
``time`` (seconds since the episode's first step) and ``step``: every camera's frames
(``cameras/<cam>``), per follower joint the observed position and the forwarded command
(``joints/<joint>/observed``, ``.../command``) and the policy's proposal where it made one
(``.../policy``), the gripper alike, the mode and source codes, the intervention and
pre-intervention flags (0 / 1) and alpha. It opens the viewer, or writes ``FILE.rrd`` with
``save`` (a headless machine; open the file later with ``rerun FILE.rrd``).

``plot`` draws with OpenCV (no extra needed): a contact sheet, one row per camera of evenly spaced
frames, framed red where the person was in control, orange for a clip's pre-intervention steps; under
it the joint positions (lines) and commands (dots), then the gripper, over time, with the takeover
(intervention) shaded red, the pre-intervention orange and HOLD grey.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from copilot.errors import DatasetError
from copilot.messages import Mode
from copilot.recording.schema import IMAGE_GROUP, MODE_CODES

__all__ = ["EpisodeView", "load_episode", "pick_episode", "plot", "view", "SHADE"]

# BGR colours of the plot's shading and frame borders
SHADE = {"intervention": (200, 200, 255), "pre": (170, 220, 255), "hold": (215, 215, 215)}
_BORDER = {"intervention": (40, 40, 220), "pre": (0, 140, 255)}
_JOINT_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]  # RGB (tab10)
_HOLD = MODE_CODES[Mode.HOLD]


@dataclass(frozen=True, kw_only=True)
class EpisodeView:
    """The arrays of one episode that the viewer and the plot show.

    Attributes:
        path: the file.
        kind: demo or clip.
        t: (N,) seconds since the first step [s].
        joints: follower joint names.
        q, q_cmd, q_policy: (N, n) observed, forwarded, proposed joint positions [rad] (NaN: no proposal).
        gripper, gripper_cmd, gripper_policy: (N,) the same for the gripper [0 open .. 1 closed].
        mode, source: (N,) codes (``docs/dataset.md``).
        intervention, pre: (N,) bool flags.
        alpha: (N,) the map's alpha [-].
        cameras: the recorded cameras.
        frame_hw: (H, W) of their frames [px] ((0, 0) without cameras).
        images: camera -> (len(frames), H, W, 3) uint8 RGB: the frames asked of :func:`load_episode`.
        frames: the steps whose frames ``images`` holds.
    """

    path: Path
    kind: str
    t: NDArray[np.float64]
    joints: tuple[str, ...]
    q: NDArray[np.float64]
    q_cmd: NDArray[np.float64]
    q_policy: NDArray[np.float64]
    gripper: NDArray[np.float64]
    gripper_cmd: NDArray[np.float64]
    gripper_policy: NDArray[np.float64]
    mode: NDArray[np.uint8]
    source: NDArray[np.uint8]
    intervention: NDArray[np.bool_]
    pre: NDArray[np.bool_]
    alpha: NDArray[np.float64]
    cameras: tuple[str, ...]
    frame_hw: tuple[int, int]
    images: dict[str, NDArray[np.uint8]]
    frames: NDArray[np.int64]


def load_episode(path: str | Path, frames: Sequence[int] | None = None) -> EpisodeView:
    """Read one episode file (checked against the schema first), with the camera frames of the
    steps ``frames`` only (None: none), so that a long episode's video is never all in memory.

    Raises:
        DatasetError: the file has problems (``copilot dataset verify`` lists them) or no steps.
    """
    from copilot.recording.dataset import verify_file

    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: no such episode file")
    problems = verify_file(p)
    if problems:
        raise DatasetError(f"{p}: " + "; ".join(problems))
    with h5py.File(p, "r") as h:
        n = int(h["time_ns"].shape[0])
        if n == 0:
            raise DatasetError(f"{p}: no steps")
        t_ns = np.asarray(h["time_ns"])
        cams = json.loads(h.attrs.get("cameras", "[]") or "[]")
        names = json.loads(h.attrs.get("follower_joint_names", "[]") or "[]")
        q = np.asarray(h["obs/q"], dtype=np.float64)
        picks = np.asarray(sorted(set(int(i) for i in (() if frames is None else frames))), dtype=np.int64)
        if picks.size and (picks[0] < 0 or picks[-1] >= n):
            raise DatasetError(f"{p}: frames {picks.tolist()} out of range 0 .. {n - 1}")
        return EpisodeView(
            path=p,
            kind=str(h.attrs.get("kind", "")),
            t=(t_ns - t_ns[0]) / 1e9,
            joints=tuple(names) or tuple(f"joint{i}" for i in range(q.shape[1])),
            q=q,
            q_cmd=np.asarray(h["action/q"], dtype=np.float64),
            q_policy=np.asarray(h["policy/q"], dtype=np.float64),
            gripper=np.asarray(h["obs/gripper"], dtype=np.float64),
            gripper_cmd=np.asarray(h["action/gripper"], dtype=np.float64),
            gripper_policy=np.asarray(h["policy/gripper"], dtype=np.float64),
            mode=np.asarray(h["mode"]),
            source=np.asarray(h["source"]),
            intervention=np.asarray(h["intervention"]).astype(bool),
            pre=np.asarray(h["pre_intervention"]).astype(bool) if "pre_intervention" in h else np.zeros(n, bool),
            alpha=np.asarray(h["map/alpha"], dtype=np.float64),
            cameras=tuple(cams),
            frame_hw=tuple(h[f"{IMAGE_GROUP}/{cams[0]}"].shape[1:3]) if cams else (0, 0),
            images={
                c: np.stack([h[f"{IMAGE_GROUP}/{c}"][int(i)] for i in picks]) if picks.size else np.zeros((0, 0, 0, 3), np.uint8)
                for c in cams
            },
            frames=picks,
        )


def pick_episode(path: str | Path, episode: int) -> Path:
    """The ``episode``-th file under ``path`` (demos first, then clips, each in name order, as the
    exports number them); ``path`` may be one file (episode 0)."""
    from copilot.recording.dataset import find_episodes

    files, _ = find_episodes(path)
    files = sorted(files, key=lambda f: (0 if f.parent.name == "demos" else 1, str(f)))
    if not files:
        raise DatasetError(f"{path}: no episodes")
    if not 0 <= episode < len(files):
        raise DatasetError(f"{path}: episode {episode} out of range: {len(files)} episodes (0 .. {len(files) - 1})")
    return files[episode]


# ------------------------------------------------------------------------------------- rerun


def view(path: str | Path, *, episode: int = 0, save: str | Path | None = None) -> dict[str, Any]:
    """Log one episode to rerun: the viewer opens, or, with ``save``, a ``.rrd`` file is written.

    Returns:
        {"episode", "steps", "cameras", "saved"}.

    Raises:
        DatasetError: no such episode, a broken file, rerun-sdk not installed.
    """
    try:
        import rerun as rr
    except ImportError as err:
        raise DatasetError("the viewer needs rerun: pip install 'copilot[viewer]'") from err
    f = pick_episode(path, episode)
    ep = load_episode(f)
    rec = rr.RecordingStream("copilot_dataset", recording_id=f"{f.stem}")
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    else:
        try:
            rec.spawn()
        except Exception as err:  # noqa: BLE001 - no viewer binary, no display: say so, not a traceback
            raise DatasetError(
                f"could not open the rerun viewer ({type(err).__name__}: {err}); write the episode with --save FILE.rrd instead"
            ) from err
    n = ep.t.size
    steps = np.arange(n)

    def column(entity: str, values: NDArray[Any]) -> None:
        rr.send_columns(
            entity,
            indexes=[rr.TimeColumn("time", duration=ep.t), rr.TimeColumn("step", sequence=steps)],
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
            recording=rec,
        )

    for j, name in enumerate(ep.joints):
        column(f"joints/{name}/observed", ep.q[:, j])
        column(f"joints/{name}/command", ep.q_cmd[:, j])
        column(f"joints/{name}/policy", ep.q_policy[:, j])
    column("gripper/observed", ep.gripper)
    column("gripper/command", ep.gripper_cmd)
    column("gripper/policy", ep.gripper_policy)
    column("flags/mode", ep.mode)
    column("flags/source", ep.source)
    column("flags/intervention", ep.intervention)
    column("flags/pre_intervention", ep.pre)
    column("map/alpha", ep.alpha)
    with h5py.File(f, "r") as h:  # frame by frame: a long episode's video never all in memory
        for i in range(n):
            rec.set_time("time", duration=float(ep.t[i]))
            rec.set_time("step", sequence=i)
            for cam in ep.cameras:
                rec.log(f"cameras/{cam}", rr.Image(h[f"{IMAGE_GROUP}/{cam}"][i]).compress(jpeg_quality=90))
    rec.flush()
    if save is not None:
        rec.disconnect()
    return {"episode": str(f), "steps": n, "cameras": list(ep.cameras), "saved": None if save is None else str(save)}


# -------------------------------------------------------------------------------------- plot


def _shade_runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    e = np.flatnonzero(np.diff(m))
    return list(zip(e[::2].tolist(), e[1::2].tolist()))


def _panel(
    img: NDArray[np.uint8],
    box: tuple[int, int, int, int],
    ep: EpisodeView,
    series: list[tuple[NDArray[Any], NDArray[Any], tuple[int, int, int]]],
    title: str,
    span: tuple[float, float] | None = None,
) -> None:
    """Draw a trace panel in ``box`` (x0, y0, x1, y1): shading first, then each (values, commands, RGB
    colour), over the data's range or at least ``span``."""
    import cv2

    x0, y0, x1, y1 = box
    n = ep.t.size
    tmax = float(ep.t[-1]) if n > 1 and ep.t[-1] > 0 else 1.0

    def px(t: NDArray[np.float64] | float) -> NDArray[np.float64]:
        return x0 + np.asarray(t) / tmax * (x1 - x0)

    half = 0.5 * (x1 - x0) / max(n - 1, 1)
    for mask, colour in ((ep.mode == _HOLD, SHADE["hold"]), (ep.pre, SHADE["pre"]), (ep.intervention, SHADE["intervention"])):
        for a, b in _shade_runs(mask):
            xa = int(max(x0, float(px(ep.t[a]) - half)))
            xb = int(min(x1, float(px(ep.t[b - 1]) + half)))
            cv2.rectangle(img, (xa, y0 + 1), (max(xa, xb), y1 - 1), colour, -1)
    vals = np.concatenate([np.concatenate([v.ravel(), c.ravel()]) for v, c, _ in series])
    vals = vals[np.isfinite(vals)]
    lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
    if span is not None:
        lo, hi = min(lo, span[0]), max(hi, span[1])
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad

    def py(v: NDArray[Any]) -> NDArray[np.float64]:
        return y1 - (np.asarray(v) - lo) / (hi - lo) * (y1 - y0)

    for v, c, rgb in series:
        bgr = rgb[::-1]
        pts = np.stack([px(ep.t), py(v)], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, bgr, 2, lineType=cv2.LINE_AA)
        for x, y in np.stack([px(ep.t), py(c)], 1).astype(np.int32)[:: max(1, n // 80)]:
            cv2.circle(img, (int(x), int(y)), 2, bgr, -1)
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (x0 + 6, y0 + 16), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{hi:.2f}", (4, y0 + 12), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{lo:.2f}", (4, y1), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "0 s", (x0, y1 + 14), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{tmax:.2f} s", (x1 - 50, y1 + 14), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def plot_layout(width: int, cameras: int, frames: int, hw: tuple[int, int]) -> dict[str, tuple[int, int, int, int]]:
    """Where the plot puts things [px]: ``sheet`` and, per panel, (x0, y0, x1, y1)."""
    cell_w = width // max(frames, 1)
    cell_h = int(round(cell_w * hw[0] / hw[1])) if cameras else 0
    sheet_h = cameras * (cell_h + 20)
    left, right = 50, width - 10
    joints = (left, sheet_h + 10, right, sheet_h + 10 + 260)
    gripper = (left, joints[3] + 30, right, joints[3] + 30 + 120)
    return {
        "sheet": (0, 0, width, sheet_h),
        "joints": joints,
        "gripper": gripper,
        "cell": (cell_w, cell_h, 0, 0),
        "size": (width, gripper[3] + 40, 0, 0),
    }


def plot(path: str | Path, png: str | Path, *, frames: int = 6, width: int = 1200) -> dict[str, Any]:
    """Draw one episode file to ``png`` (see the module doc).

    Returns:
        {"png", "steps", "duration_s", "cameras", "frames", "intervention_steps", "width", "height"}.
    """
    import cv2

    if frames < 1:
        raise DatasetError(f"plot: frames must be >= 1, got {frames}")
    ep = load_episode(path)
    n = ep.t.size
    picks = np.round(np.linspace(0, n - 1, min(frames, n))).astype(int)
    with h5py.File(ep.path, "r") as h:
        ep = replace(ep, frames=picks, images={c: np.stack([h[f"{IMAGE_GROUP}/{c}"][int(i)] for i in picks]) for c in ep.cameras})
    hw = ep.frame_hw if ep.cameras else (240, 320)
    lay = plot_layout(width, len(ep.cameras), frames, hw)
    w, h = lay["size"][:2]
    img = np.full((h, w, 3), 255, np.uint8)
    cell_w, cell_h = lay["cell"][:2]
    picks = ep.frames
    font = cv2.FONT_HERSHEY_SIMPLEX
    for row, (cam, stack) in enumerate(ep.images.items()):
        y = row * (cell_h + 20)
        cv2.putText(img, cam, (4, y + 14), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for col, i in enumerate(picks):
            x = col * cell_w
            tile = cv2.resize(
                np.ascontiguousarray(stack[col][:, :, ::-1]), (cell_w - 6, cell_h - 6), interpolation=cv2.INTER_AREA
            )
            img[y + 20 + 3 : y + 20 + cell_h - 3, x + 3 : x + cell_w - 3] = tile
            flag = "intervention" if ep.intervention[i] else "pre" if ep.pre[i] else None
            if flag:
                cv2.rectangle(img, (x + 1, y + 20 + 1), (x + cell_w - 2, y + 20 + cell_h - 2), _BORDER[flag], 3)
            cv2.putText(img, f"{ep.t[i]:.2f} s", (x + cell_w - 60, y + 14), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    series = [(ep.q[:, j], ep.q_cmd[:, j], _JOINT_COLOURS[j % len(_JOINT_COLOURS)]) for j in range(ep.q.shape[1])]
    _panel(img, lay["joints"], ep, series, "joints [rad]: observed (lines), command (dots)")
    _panel(img, lay["gripper"], ep, [(ep.gripper, ep.gripper_cmd, (0, 0, 0))], "gripper [0 open .. 1 closed]", span=(0.0, 1.0))
    legend = "shaded: red takeover (intervention), orange pre-intervention, grey HOLD"
    cv2.putText(img, legend, (50, h - 8), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise DatasetError(f"{out}: OpenCV could not write the PNG")
    return {
        "png": str(out),
        "steps": n,
        "duration_s": round(float(ep.t[-1]), 3),
        "cameras": list(ep.cameras),
        "frames": len(picks),
        "intervention_steps": int(ep.intervention.sum()),
        "width": w,
        "height": h,
    }
