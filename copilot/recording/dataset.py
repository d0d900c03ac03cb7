"""Reading recorded datasets: ``copilot dataset info``, ``verify`` and ``export``.

A dataset is a file or a directory searched recursively for ``*.hdf5`` episodes (the recorder's
layout is ``<dir>/<task>/{demos,clips}/``). Files still named ``*.hdf5.tmp`` were never closed (a
crash, or a recording in progress): they are listed as incomplete and never read as episodes.

Exports:

- **robomimic** (one file): ``data/demo_N/{obs/<key>, actions, rewards, dones}``, ``num_samples``
  on each demo, ``total`` and ``env_args`` on ``data``, ``mask/train`` and ``mask/valid``, and the
  intervention labels per step in ``data/demo_N/intv_labels``. See ``docs/dataset.md``.
- **ACT** (a directory): ``episode_N.hdf5`` with ``/observations/qpos``, ``/observations/qvel``,
  ``/observations/images/<cam>``, ``/action`` and the ``sim`` attribute, as ACT's loader reads them.

Missing camera frames (a step whose ``frame_seq/<cam>`` is -1: no frame came in time, the recorder
stored a black image) are **repeated from the last step that has one** (the first one for steps
before it) in every export, never written as black images, and flagged per step:
``missing_frames/<cam>`` (N,) bool in each robomimic demo and ACT episode, ``frame_missing.<cam>``
in LeRobot. Every export's result counts them per camera (``missing_frames``) and names that choice
(``missing_frame_policy``: ``"repeat-last"``). A camera with no frame at all in an episode stays
black there, every step flagged.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from copilot import jsonio
from copilot.errors import DatasetError
from copilot.messages import Source
from copilot.recording.schema import (
    EXTENSION,
    FILE_ATTRS,
    FRAME_SEQ_GROUP,
    IMAGE_GROUP,
    KINDS,
    MODE_CODES,
    OPTIONAL_ATTRS,
    SOURCE_CODES,
    STAMP_GROUP,
    STEP_DATASETS,
    TMP_SUFFIX,
    check_version,
)

__all__ = [
    "Problem",
    "find_episodes",
    "info",
    "verify",
    "verify_file",
    "truncation",
    "export_robomimic",
    "export_act",
    "ROBOMIMIC_OBS",
    "MISSING_FRAME_POLICY",
    "missing_frame_mask",
    "frame_fill",
]

_HUMAN, _POLICY, _HOLD = SOURCE_CODES[Source.HUMAN], SOURCE_CODES[Source.POLICY], SOURCE_CODES[Source.HOLD]
# robomimic observation key <- copilot dataset (the robosuite-style names robomimic configs use).
ROBOMIMIC_OBS = {
    "robot0_joint_pos": "obs/q",
    "robot0_joint_vel": "obs/dq",
    "robot0_gripper_qpos": "obs/gripper",
    "robot0_eef_pos": "obs/ee_pos",
    "robot0_eef_quat": "obs/ee_quat",  # reordered to (x, y, z, w), robosuite's order
    "leader_handle_pos": "leader/handle_pos",
    "map_alpha": "map/alpha",
}
INTV_INTERVENTION, INTV_ROBOT, INTV_PRE = 1, 0, -1  # robomimic intv_labels values
MISSING_FRAME_POLICY = "repeat-last"  # what every export does with a step that has no frame (see above)
MISSING_GROUP = "missing_frames"  # missing_frames/<cam>: (N,) bool in the robomimic and ACT exports


def missing_frame_mask(h: h5py.File, cam: str) -> NDArray[np.bool_]:
    """(N,) True where the episode has no frame of ``cam`` (its ``frame_seq`` is -1)."""
    key = f"{FRAME_SEQ_GROUP}/{cam}"
    if key not in h:
        return np.zeros(int(h["time_ns"].shape[0]), bool)
    return np.asarray(h[key]) < 0


def frame_fill(missing: NDArray[np.bool_]) -> NDArray[np.int64]:
    """For each step, the step whose frame an export writes there: itself, or the last one before
    it that has a frame (before the first frame: the first frame; no frame at all: itself)."""
    n = missing.size
    idx = np.where(~missing, np.arange(n), -1)
    idx = np.maximum.accumulate(idx) if n else idx.astype(np.int64)
    have = np.flatnonzero(~missing)
    if have.size:
        idx[idx < 0] = have[0]
    else:
        idx = np.arange(n)
    return idx.astype(np.int64)


@dataclass(frozen=True, slots=True)
class Problem:
    """One thing wrong with one file.

    Attributes:
        path: the file.
        message: what is wrong.
    """

    path: Path
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


def find_episodes(path: str | Path) -> tuple[list[Path], list[Path]]:
    """(episodes, incomplete): the ``*.hdf5`` files under ``path`` (or ``path`` itself), sorted,
    and the ``*.hdf5.tmp`` files that were never closed.

    Raises:
        DatasetError: ``path`` does not exist.
    """
    p = Path(path)
    if p.is_file():
        return ([], [p]) if p.name.endswith(EXTENSION + TMP_SUFFIX) else ([p], [])
    if not p.is_dir():
        raise DatasetError(f"{p}: no such file or directory")
    episodes = sorted(f for f in p.rglob("*" + EXTENSION) if f.is_file())
    incomplete = sorted(f for f in p.rglob("*" + EXTENSION + TMP_SUFFIX) if f.is_file())
    return episodes, incomplete


def _open(path: Path) -> h5py.File:
    try:
        h = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path}: not a readable HDF5 file ({err})") from err
    try:
        check_version(h.attrs, path)
    except DatasetError:
        h.close()
        raise
    return h


def _attr_str(h: h5py.File, key: str) -> str:
    v = h.attrs.get(key, "")
    return v.decode() if isinstance(v, bytes) else str(v)


def _cameras(h: h5py.File) -> list[str]:
    try:
        names = json.loads(_attr_str(h, "cameras") or "[]")
    except json.JSONDecodeError:
        names = []
    return [str(n) for n in names]


# ---------------------------------------------------------------------------------------- info


def info(path: str | Path) -> dict[str, Any]:
    """Summary of a dataset: demos, clips, steps, duration, cameras, alpha histogram, shares.

    A damaged file (not HDF5, a dataset missing, a corrupt chunk, a newer schema) is left out of
    the figures and listed under ``"damaged"`` with what is wrong, as ``verify`` names it.

    Raises:
        DatasetError: ``path`` is missing or holds no episode.
    """
    episodes, incomplete = find_episodes(path)
    if not episodes:
        raise DatasetError(f"{path}: no *{EXTENSION} episodes (incomplete: {len(incomplete)})")
    kinds: Counter[str] = Counter()
    sources: Counter[int] = Counter()
    alphas: Counter[float] = Counter()
    cameras: dict[str, list[int]] = {}
    tasks: set[str] = set()
    steps = intervention = pre = 0
    duration = 0.0
    damaged: list[dict[str, str]] = []
    missing: dict[str, int] = {}  # camera -> steps without a frame of it
    with_cam: dict[str, int] = {}  # camera -> steps of the episodes that record it
    truncated: list[str] = []  # closed early by a full disk: valid up to their last whole step
    for f in episodes:
        try:
            one = _file_info(f)
        except DatasetError as err:
            damaged.append({"path": str(f), "problem": str(err).removeprefix(f"{f}: ")})
            continue
        kinds[one["kind"]] += 1
        tasks.add(one["task"])
        steps += one["steps"]
        duration += one["duration_s"]
        sources.update(one["sources"])
        intervention += one["intervention"]
        pre += one["pre"]
        alphas.update(one["alphas"])
        cameras.update(one["cameras"])
        if one["truncated"]:
            truncated.append(str(f))
        for cam, n in one["missing"].items():
            missing[cam] = missing.get(cam, 0) + n
            with_cam[cam] = with_cam.get(cam, 0) + one["steps"]
    total = max(1, steps)
    return {
        "path": str(path),
        "files": len(episodes),
        "demos": kinds.get("demo", 0),
        "clips": kinds.get("clip", 0),
        "tasks": sorted(tasks),
        "steps": steps,
        "duration_s": round(duration, 3),
        "cameras": {
            k: {"height": v[0], "width": v[1], "missing_frames": missing.get(k, 0), "steps": with_cam.get(k, 0)}
            for k, v in sorted(cameras.items())
        },
        "alpha_histogram": {f"{k:g}": alphas[k] for k in sorted(alphas)},
        "share": {
            "human": round(sources.get(_HUMAN, 0) / total, 4),
            "policy": round(sources.get(_POLICY, 0) / total, 4),
            "hold": round(sources.get(_HOLD, 0) / total, 4),
        },
        "intervention_steps": intervention,
        "pre_intervention_steps": pre,
        "incomplete": [str(p) for p in incomplete],
        "truncated": truncated,
        "damaged": damaged,
    }


_INFO_DATASETS = ("time_ns", "source", "intervention", "map/alpha")


def _file_info(f: Path) -> dict[str, Any]:
    """One file's figures for :func:`info`.

    Raises:
        DatasetError: the file is damaged (the message names it and what is wrong).
    """
    with _open(f) as h:
        try:
            for key in _INFO_DATASETS:
                if key not in h:
                    raise DatasetError(f"{f}: dataset {key!r} missing")
            t = np.asarray(h["time_ns"])
            n = int(t.size)
            rate = float(h.attrs.get("rate_hz", 0.0)) or 1.0
            a = np.asarray(h["map/alpha"], dtype=np.float64)
            cameras = {}
            missing = {}
            for cam in _cameras(h):
                key = f"{IMAGE_GROUP}/{cam}"
                if key in h:
                    cameras[cam] = list(h[key].shape[1:3])
                    missing[cam] = int(np.count_nonzero(missing_frame_mask(h, cam)))
            return {
                "kind": _attr_str(h, "kind"),
                "task": _attr_str(h, "task"),
                "steps": n,
                "duration_s": ((int(t[-1]) - int(t[0])) * 1e-9 + 1.0 / rate) if n else 0.0,
                "sources": np.asarray(h["source"]).tolist(),
                "intervention": int(np.count_nonzero(h["intervention"])),
                "pre": int(np.count_nonzero(h["pre_intervention"])) if "pre_intervention" in h else 0,
                "alphas": [float(f"{v:.3g}") for v in a[np.isfinite(a)]],
                "cameras": cameras,
                "missing": missing,
                "truncated": bool(h.attrs.get("truncated", False)),
            }
        except DatasetError:
            raise
        except (OSError, KeyError, ValueError, TypeError, RuntimeError) as err:  # a corrupt chunk, a bad type
            raise DatasetError(f"{f}: unreadable: {type(err).__name__}: {err}") from err


# -------------------------------------------------------------------------------------- verify


def verify(path: str | Path) -> tuple[list[Path], list[Problem], list[Path]]:
    """(files checked, problems, incomplete files) for a file or a directory.

    A directory without any episode is a problem; incomplete ``.tmp`` files are reported but are
    not problems (a crash loses the open file by design, and nothing else).
    """
    episodes, incomplete = find_episodes(path)
    problems: list[Problem] = []
    if not episodes:
        problems.append(Problem(Path(path), f"no *{EXTENSION} episodes found"))
    for f in episodes:
        problems += [Problem(f, m) for m in verify_file(f)]
    return episodes, problems, incomplete


def truncation(path: str | Path) -> str:
    """Why an episode was cut short ("disk full at step N"), or "" for a whole one (or an unreadable file)."""
    try:
        with h5py.File(path, "r") as h:
            if not bool(h.attrs.get("truncated", False)):
                return ""
            return f"{_attr_str(h, 'end_reason') or 'cut short'} at step {int(h.attrs.get('steps', 0))}"
    except (OSError, ValueError, TypeError):
        return ""


def verify_file(path: str | Path) -> list[str]:
    """Everything wrong with one episode file against the schema (an empty list when it is whole)."""
    p = Path(path)
    try:
        h = _open(p)
    except DatasetError as err:
        return [str(err).removeprefix(f"{p}: ")]
    with h:
        try:
            return list(_check(h))
        except (OSError, KeyError, ValueError, RuntimeError) as err:  # a corrupt chunk, a broken link
            return [f"unreadable: {type(err).__name__}: {err}"]


def _check(h: h5py.File) -> Iterator[str]:
    yield from _check_attrs(h)
    lengths: dict[str, int] = {}
    n = m = None
    complete = True
    for spec in STEP_DATASETS:
        if spec.name not in h:
            if spec.required:
                complete = False
                yield f"dataset {spec.name!r} missing"
            continue
        ds = h[spec.name]
        if ds.dtype != np.dtype(spec.dtype):
            yield f"{spec.name}: dtype {ds.dtype}, expected {spec.dtype}"
        if ds.ndim != 1 + len(spec.trailing):
            yield f"{spec.name}: shape {ds.shape}, expected (N{''.join(f', {d}' for d in spec.trailing)})"
            continue
        for dim, want in zip(ds.shape[1:], spec.trailing):
            if want == "n":
                n = dim if n is None else n
                want = n
            elif want == "m":
                m = dim if m is None else m
                want = m
            if dim != want:
                yield f"{spec.name}: shape {ds.shape}, expected trailing {spec.trailing} (n={n}, m={m})"
        lengths[spec.name] = ds.shape[0]
        np.asarray(ds)  # reading every chunk checks its checksum
    cams = _cameras(h)
    for cam in cams:
        yield from _check_images(h, cam, lengths)
    for group in (STAMP_GROUP, FRAME_SEQ_GROUP):
        if group in h:
            for key, ds in h[group].items():
                lengths[f"{group}/{key}"] = ds.shape[0]
                np.asarray(ds)
    if len(set(lengths.values())) > 1:
        yield f"datasets differ in length: {dict(sorted(lengths.items()))}"
        return
    if complete and lengths:  # the value checks need every required dataset
        yield from _check_values(h, n, cams)


def _check_attrs(h: h5py.File) -> Iterator[str]:
    for key, typ in FILE_ATTRS.items():
        if key not in h.attrs:
            yield f"attribute {key!r} missing"
            continue
        v = h.attrs[key]
        if typ is str and not isinstance(v, (str, bytes)):
            yield f"attribute {key!r} must be a string, got {v!r}"
        elif typ in (int, float) and not np.issubdtype(np.asarray(v).dtype, np.number):
            yield f"attribute {key!r} must be a number, got {v!r}"
    if _attr_str(h, "kind") not in KINDS:
        yield f"kind must be one of {', '.join(KINDS)}, got {_attr_str(h, 'kind')!r}"
    for key in ("follower_joint_names", "cameras"):
        try:
            if not isinstance(json.loads(_attr_str(h, key) or "null"), list):
                yield f"attribute {key!r} must be a JSON list"
        except json.JSONDecodeError:
            yield f"attribute {key!r} is not valid JSON"
    if "complete" in h.attrs and not bool(h.attrs["complete"]):
        yield "complete = False: the file was never closed (a recovered .tmp?)"
    for key in OPTIONAL_ATTRS:
        if key in h.attrs and OPTIONAL_ATTRS[key] is int and not np.issubdtype(np.asarray(h.attrs[key]).dtype, np.integer):
            yield f"attribute {key!r} must be an integer"


def _check_images(h: h5py.File, cam: str, lengths: dict[str, int]) -> Iterator[str]:
    key = f"{IMAGE_GROUP}/{cam}"
    if key not in h:
        yield f"camera {cam!r} listed in 'cameras' but {key!r} missing"
        return
    ds = h[key]
    if ds.dtype != np.uint8 or ds.ndim != 4 or ds.shape[3] != 3:
        yield f"{key}: must be (N, H, W, 3) uint8, got {ds.shape} {ds.dtype}"
        return
    if ds.chunks is None or ds.compression is None:
        yield f"{key}: must be chunked and compressed (chunks={ds.chunks}, compression={ds.compression})"
    lengths[key] = ds.shape[0]
    for i in range(ds.shape[0]):
        ds[i]  # decompressing each frame checks its zlib checksum


def _check_values(h: h5py.File, n: int | None, cams: list[str]) -> Iterator[str]:
    t = np.asarray(h["time_ns"])
    if t.size and np.any(np.diff(t) <= 0):
        yield f"time_ns is not strictly increasing (first at step {int(np.argmax(np.diff(t) <= 0)) + 1})"
    for name, codes in (("mode", MODE_CODES.values()), ("source", SOURCE_CODES.values())):
        bad = ~np.isin(np.asarray(h[name]), list(codes))
        if bad.any():
            yield f"{name}: code {int(np.asarray(h[name])[bad][0])} at step {int(np.argmax(bad))} is not one of {sorted(codes)}"
    for name in ("action/q", "action/gripper", "obs/q", "obs/gripper"):
        bad = ~np.isfinite(np.asarray(h[name])).reshape(t.size, -1).all(axis=1)
        if bad.any():
            yield f"{name}: NaN or inf at step {int(np.argmax(bad))}"
    intervention = np.asarray(h["intervention"]).astype(bool)
    source = np.asarray(h["source"])
    if np.any(intervention & (source != _HUMAN)):
        yield "intervention is True at a step whose source is not human"
    if "pre_intervention" in h:
        pre = np.asarray(h["pre_intervention"]).astype(bool)
        k = int(np.count_nonzero(pre))
        if k and (not pre[:k].all() or _attr_str(h, "kind") != "clip"):
            yield "pre_intervention steps must be the first steps of a clip"
        if k > int(h.attrs.get("pre_steps", 0)):
            yield f"{k} pre_intervention steps, more than pre_steps = {int(h.attrs.get('pre_steps', 0))}"
    if "steps" in h.attrs and int(h.attrs["steps"]) != t.size:
        yield f"attribute steps = {int(h.attrs['steps'])} but the datasets hold {t.size} steps"
    try:
        joints = json.loads(_attr_str(h, "follower_joint_names") or "[]")
    except json.JSONDecodeError:
        joints = []
    if n is not None and joints and len(joints) != n:
        yield f"{len(joints)} follower_joint_names for {n} joints"


# ------------------------------------------------------------------------------------- exports


def _episodes_for_export(path: str | Path) -> list[Path]:
    """The episodes under ``path``, checked first: an export never carries a broken file."""
    files, problems, _ = verify(path)
    if problems:
        raise DatasetError("cannot export, the dataset has problems:\n  " + "\n  ".join(map(str, problems)))
    # Demos first, then clips, each in name order: the base data before the corrections.
    return sorted(files, key=lambda f: (0 if f.parent.name == "demos" else 1, str(f)))


def _read(h: h5py.File, key: str) -> NDArray[Any]:
    return np.asarray(h[key])


def _actions(h: h5py.File) -> NDArray[np.float64]:
    return np.concatenate([_read(h, "action/q"), _read(h, "action/gripper")[:, None]], axis=1)


def _intv_labels(h: h5py.File) -> NDArray[np.int8]:
    labels = np.where(_read(h, "intervention").astype(bool), INTV_INTERVENTION, INTV_ROBOT).astype(np.int8)
    if "pre_intervention" in h:
        labels[_read(h, "pre_intervention").astype(bool)] = INTV_PRE
    return labels


def _copy_images(src: h5py.Dataset, dst_group: h5py.Group, name: str, shift: NDArray[np.int64] | None = None) -> None:
    """Copy an image dataset chunk by chunk, still compressed (no decode, no re-encode).

    ``shift``: frame i of the copy is frame ``shift[i]`` of ``src`` (one frame per chunk).
    """
    dst = dst_group.create_dataset(
        name,
        shape=src.shape,
        dtype=src.dtype,
        chunks=src.chunks,
        compression=src.compression,
        compression_opts=src.compression_opts,
    )
    for i in range(src.shape[0]):
        j = i if shift is None else int(shift[i])
        mask, data = src.id.read_direct_chunk((j, 0, 0, 0))
        dst.id.write_direct_chunk((i, 0, 0, 0), data, mask)


def _split(names: Sequence[str], valid_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    if not 0.0 <= valid_fraction < 1.0:
        raise DatasetError(f"valid fraction must be in [0, 1), got {valid_fraction}")
    order = list(np.random.default_rng(seed).permutation(len(names)))
    n_valid = int(math.floor(valid_fraction * len(names)))
    if valid_fraction > 0 and len(names) >= 2:
        n_valid = max(1, n_valid)
    valid = sorted((names[i] for i in order[:n_valid]), key=names.index)
    train = [n for n in names if n not in valid]
    return train, valid


def export_robomimic(
    path: str | Path, out: str | Path, *, valid_fraction: float = 0.1, seed: int = 0, next_obs: bool = True
) -> dict[str, Any]:
    """Write the episodes under ``path`` as one robomimic HDF5 file at ``out``.

    Args:
        path: a file or a directory of episodes.
        out: the robomimic file to write (replaced).
        valid_fraction: share of demos in ``mask/valid`` (at least one when there are two or more).
        seed: the split's seed.
        next_obs: write ``next_obs/<key>`` (observations one step later, the last repeated), which
            robomimic's ``SequenceDataset`` reads by default (``load_next_obs=True``); False saves
            the space (images twice) for a reader that passes ``load_next_obs=False``.

    Returns:
        {"demos", "total", "train", "valid", "out", "missing_frames" (camera -> steps without a
        frame), "missing_frame_policy"}.
    """
    files = _episodes_for_export(path)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + TMP_SUFFIX)
    names: list[str] = []
    total = 0
    env_meta: dict[str, Any] = {}
    missing: dict[str, int] = {}
    with h5py.File(tmp, "w") as dst:
        data = dst.create_group("data")
        for i, f in enumerate(files):
            with _open(f) as src:
                name = f"demo_{i}"
                total += _robomimic_demo(src, data.create_group(name), f, next_obs, missing)
                names.append(name)
                env_meta = env_meta or _env_args(src)
        data.attrs["total"] = total
        data.attrs["env_args"] = jsonio.dumps(env_meta)
        train, valid = _split(names, valid_fraction, seed)
        dst.create_dataset("mask/train", data=np.array(train, dtype="S"))
        dst.create_dataset("mask/valid", data=np.array(valid, dtype="S"))
    tmp.replace(out)
    return {
        "out": str(out),
        "demos": len(names),
        "total": total,
        "train": len(train),
        "valid": len(valid),
        "missing_frames": missing,
        "missing_frame_policy": MISSING_FRAME_POLICY,
    }


def _env_args(src: h5py.File) -> dict[str, Any]:
    """robomimic's env metadata: no simulator of robomimic's can replay these, so type is 0."""
    return {
        "env_name": f"copilot/{_attr_str(src, 'task')}",
        "type": 0,
        "env_kwargs": {
            "follower_robot": _attr_str(src, "follower_robot"),
            "leader_robot": _attr_str(src, "leader_robot"),
            "follower_joint_names": json.loads(_attr_str(src, "follower_joint_names") or "[]"),
            "rate_hz": float(src.attrs.get("rate_hz", 0.0)),
            "cameras": _cameras(src),
            "action": "follower joint position targets [rad] then gripper 0 open .. 1 closed",
            "eef_quat": "x, y, z, w",
        },
    }


def _robomimic_demo(src: h5py.File, demo: h5py.Group, f: Path, next_obs: bool, counts: dict[str, int]) -> int:
    n = int(src["time_ns"].shape[0])
    obs = demo.create_group("obs")
    for key, name in ROBOMIMIC_OBS.items():
        a = _read(src, name)
        if name.endswith("quat"):
            a = a[:, [1, 2, 3, 0]]
        obs.create_dataset(key, data=a.reshape(n, -1))
    for cam in _cameras(src):
        missing = missing_frame_mask(src, cam)
        _copy_images(src[f"{IMAGE_GROUP}/{cam}"], obs, f"{cam}_image", shift=frame_fill(missing))
        demo.create_dataset(f"{MISSING_GROUP}/{cam}", data=missing)
        counts[cam] = counts.get(cam, 0) + int(missing.sum())
    if next_obs:
        nxt = demo.create_group("next_obs")
        shift = np.minimum(np.arange(n) + 1, n - 1)
        for key in obs:
            if key.endswith("_image"):
                _copy_images(obs[key], nxt, key, shift=shift)
            else:
                nxt.create_dataset(key, data=np.asarray(obs[key])[shift])
    actions = _actions(src)
    demo.create_dataset("actions", data=actions)
    demo.create_dataset("rewards", data=np.zeros(n))
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    demo.create_dataset("dones", data=dones)
    demo.create_dataset("intv_labels", data=_intv_labels(src))
    policy = np.concatenate([_read(src, "policy/q"), _read(src, "policy/gripper")[:, None]], axis=1)
    demo.create_dataset("policy_actions", data=policy)
    demo.attrs.update({"num_samples": n, "source_file": str(f), "kind": _attr_str(src, "kind")})
    return n


def export_act(path: str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Write each episode under ``path`` as ACT's ``episode_N.hdf5`` in ``out_dir``.

    ``qpos`` and ``action`` are the follower joints then the gripper (ACT's layout); ``qvel``
    likewise, the gripper's rate by finite differences.

    Returns:
        {"out", "episodes", "cameras", "missing_frames" (camera -> steps without a frame),
        "missing_frame_policy"}.
    """
    files = _episodes_for_export(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cameras: list[str] = []
    counts: dict[str, int] = {}
    for i, f in enumerate(files):
        target = out / f"episode_{i}.hdf5"
        tmp = target.with_name(target.name + TMP_SUFFIX)
        with _open(f) as src, h5py.File(tmp, "w") as dst:
            cameras = _cameras(src)
            n = int(src["time_ns"].shape[0])
            rate = float(src.attrs.get("rate_hz", 30.0))
            g = _read(src, "obs/gripper")
            dg = np.gradient(g) * rate if n > 1 else np.zeros(n)
            dst.attrs["sim"] = bool(src.attrs.get("sim", False))
            dst.attrs["source_file"] = str(f)
            dst.attrs["kind"] = _attr_str(src, "kind")
            obs = dst.create_group("observations")
            obs.create_dataset("qpos", data=np.concatenate([_read(src, "obs/q"), g[:, None]], axis=1))
            obs.create_dataset("qvel", data=np.concatenate([_read(src, "obs/dq"), dg[:, None]], axis=1))
            images = obs.create_group("images")
            for cam in cameras:
                missing = missing_frame_mask(src, cam)
                _copy_images(src[f"{IMAGE_GROUP}/{cam}"], images, cam, shift=frame_fill(missing))
                dst.create_dataset(f"{MISSING_GROUP}/{cam}", data=missing)
                counts[cam] = counts.get(cam, 0) + int(missing.sum())
            dst.create_dataset("action", data=_actions(src))
            dst.create_dataset("intervention", data=_intv_labels(src))
        tmp.replace(target)
    return {
        "out": str(out),
        "episodes": len(files),
        "cameras": cameras,
        "missing_frames": counts,
        "missing_frame_policy": MISSING_FRAME_POLICY,
    }
