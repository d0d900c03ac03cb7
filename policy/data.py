"""Training data for ACT from recorded datasets (schema v1, ``docs/dataset.md``).

Each HDF5 file is one episode: a demonstration (``kind = demo``) or a takeover clip (``kind = clip``).
A training sample is one step ``t`` of an episode: the state at ``t`` (follower joints, gripper and,
in simulation, the object state ``obs/extra``), the images at ``t``, and the action chunk
``action[t : t + chunk]`` (joint targets and gripper), padded past the episode's end with a mask.

Which steps are samples: in a demo, every step whose forwarded command came from the human; in a
clip, every step of the intervention (the ``pre_steps`` before the takeover are the policy's own
actions, which are what the person corrected, so they are never targets). Clip samples are flagged,
which is what intervention weighting uses.

The split into training and validation is by episode (steps of one episode are strongly correlated)
and is decided per file by a hash of its name, so adding clips never moves a base demo from one side
to the other: a fine-tune validates on the episodes the base policy never trained on.

A LeRobot v3 dataset (a directory with ``meta/info.json``, as ``copilot dataset export --format
lerobot`` writes it) is read too: ``observation.state`` is the joints then the gripper,
``observation.environment_state`` the extra state, and the samples are chosen from its
``source`` / ``intervention`` labels and the episodes' ``copilot/kind`` as above (a LeRobot dataset
without them: every frame of every episode, as demos).

Datasets are loaded into memory (images as uint8, resized to the model's size); batches are
gathered with tensor indexing, which is much faster on a CPU than a per-sample data loader.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from copilot.errors import DatasetError
from copilot.messages import Source
from copilot.recording.dataset import frame_fill, missing_frame_mask
from copilot.recording.schema import FRAME_SEQ_GROUP, SCHEMA_VERSION, SOURCE_CODES, check_version

__all__ = [
    "SCHEMA_VERSION",
    "Episode",
    "Batch",
    "ChunkDataset",
    "find_episode_files",
    "read_episode",
    "read_lerobot_episodes",
    "load_episodes",
    "split_episodes",
    "fingerprint",
    "write_synthetic_dataset",
]

_REQUIRED = ("action/q", "action/gripper", "obs/q", "obs/gripper", "intervention", "source")
_SOURCE_HUMAN = SOURCE_CODES[Source.HUMAN]


@dataclass(frozen=True, kw_only=True)
class Episode:
    """One recorded demo or clip, as training arrays.

    Attributes:
        name: the file's path relative to the directory it was found under.
        kind: "demo" or "clip".
        joint_names: follower joint order of every array.
        rate_hz: recording rate; one chunk step lasts 1 / rate_hz [Hz].
        state: (N, S) float32: follower joints [rad], gripper [-], extra (object state).
        action: (N, A) float32: joint targets [rad], gripper command [-].
        sample: (N,) bool: steps that are training samples (human-driven; see the module doc).
        images: camera -> (N, H, W, 3) uint8, at the size asked for.
        digest: sha256 of the episode's arrays (for the data fingerprint).
        end_reason: why its recording was closed (the file's ``end_reason``: "goal reached",
            "hand back (operator)", "shutdown", ...; "" where not recorded).
    """

    name: str
    kind: str
    joint_names: tuple[str, ...]
    rate_hz: float
    state: NDArray[np.float32]
    action: NDArray[np.float32]
    sample: NDArray[np.bool_]
    images: dict[str, NDArray[np.uint8]] = field(default_factory=dict)
    digest: str = ""
    end_reason: str = ""

    @property
    def steps(self) -> int:
        return int(self.state.shape[0])

    @property
    def extra_dim(self) -> int:
        return int(self.state.shape[1]) - len(self.joint_names) - 1


def find_episode_files(paths: Iterable[str | Path]) -> list[tuple[Path, str]]:
    """Every ``*.hdf5`` file under ``paths`` (files or directories, searched recursively).

    Returns (file, name) pairs sorted by name, the name relative to the directory given. A file
    reached twice (a folder and its subfolder both given) counts once. Two different files with
    the same relative name (two recorders' folders both hold ``demo_000001.hdf5``) are both kept:
    the later one's name is prefixed with its folder's path, so no episode is dropped and the
    names of the first folder (and with them its train/validation split) stay as they were. Files
    still being written (``*.hdf5.tmp``) are not episodes and are skipped.
    """
    found: dict[str, Path] = {}
    seen: set[Path] = set()

    def add(name: str, f: Path, root: Path) -> None:
        real = f.resolve()
        if real in seen:
            return
        seen.add(real)
        if name in found:
            name = f"{root.as_posix().strip('/')}/{name}"
        found.setdefault(name, f)

    for raw in paths:
        p = Path(raw)
        if p.is_file():
            add(p.name, p, p.parent)
        elif p.is_dir():
            for f in sorted(p.rglob("*.hdf5")):
                add(f.relative_to(p).as_posix(), f, p)
        else:
            raise DatasetError(f"{p}: no such file or directory")
    if not found:
        raise DatasetError(f"no *.hdf5 episodes under {', '.join(str(p) for p in paths)}")
    return sorted(((f, n) for n, f in found.items()), key=lambda t: t[1])


def _dataset(h: h5py.File, key: str, path: Path) -> NDArray:
    if key not in h:
        raise DatasetError(f"{path}: dataset {key!r} missing (schema v1, docs/dataset.md)")
    return np.asarray(h[key])


def _filled(h: h5py.File, cam: str, frames: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``frames`` with each step whose frame never came (black in the file) showing the last frame
    that came, as every export writes it (``docs/dataset.md``): training sees what a reader of an
    export sees. A camera with no frame at all in the episode stays black."""
    if f"{FRAME_SEQ_GROUP}/{cam}" not in h:
        return frames
    missing = missing_frame_mask(h, cam)
    if not missing.any() or missing.size != frames.shape[0]:  # a length mismatch is reported below
        return frames
    return frames[frame_fill(missing)]


def _resize(frames: NDArray[np.uint8], hw: tuple[int, int]) -> NDArray[np.uint8]:
    """(N, H, W, 3) uint8 frames resized to ``hw`` (antialiased), a block at a time to bound memory."""
    if frames.shape[1:3] == tuple(hw):
        return np.ascontiguousarray(frames)
    out = np.empty((frames.shape[0], hw[0], hw[1], 3), dtype=np.uint8)
    for i in range(0, frames.shape[0], 64):
        x = torch.from_numpy(np.ascontiguousarray(frames[i : i + 64])).permute(0, 3, 1, 2).float()
        y = F.interpolate(x, size=hw, mode="bilinear", antialias=True, align_corners=False)
        out[i : i + 64] = y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return out


def read_episode(
    path: str | Path, name: str | None = None, *, cameras: Sequence[str] = (), image_hw: tuple[int, int] = (96, 128)
) -> Episode:
    """Read one schema-v1 file.

    Args:
        path: the HDF5 file.
        name: its name in the data set (default: the file name).
        cameras: cameras to load (their images are resized to ``image_hw``).
        image_hw: (H, W) the model's image size [px].

    Raises:
        DatasetError: not HDF5, a newer schema, a missing dataset or camera, inconsistent lengths.
    """
    p = Path(path)
    try:
        h = h5py.File(p, "r")
    except OSError as err:
        raise DatasetError(f"{p}: not a readable HDF5 file: {err}") from err
    with h:
        check_version(h.attrs, p)  # the recorder's own check: a newer schema is refused, clearly
        kind = str(h.attrs.get("kind", ""))
        if kind not in ("demo", "clip"):
            raise DatasetError(f"{p}: kind must be 'demo' or 'clip', got {kind!r}")
        arrays = {k: _dataset(h, k, p) for k in _REQUIRED}
        n = arrays["obs/q"].shape[0]
        extra = np.asarray(h["obs/extra"]) if "obs/extra" in h else np.zeros((n, 0))
        images = {}
        for cam in cameras:
            key = f"images/{cam}"
            if key not in h:
                have = sorted(h["images"].keys()) if "images" in h else []
                raise DatasetError(f"{p}: camera {cam!r} not recorded; cameras in the file: {', '.join(have) or 'none'}")
            images[cam] = _filled(h, cam, _resize(np.asarray(h[key]), image_hw))
        try:
            joints = tuple(json.loads(str(h.attrs.get("follower_joint_names", "[]"))))
        except json.JSONDecodeError as err:
            raise DatasetError(f"{p}: follower_joint_names is not a JSON list: {err}") from err
        rate = float(h.attrs.get("rate_hz", 0.0))
        end_reason = str(h.attrs.get("end_reason", ""))
    lengths = {k: a.shape[0] for k, a in arrays.items()} | {"obs/extra": extra.shape[0]}
    lengths |= {f"images/{c}": a.shape[0] for c, a in images.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"{p}: datasets differ in length: {lengths}")
    if arrays["action/q"].shape[1:] != arrays["obs/q"].shape[1:] or arrays["obs/q"].ndim != 2:
        raise DatasetError(f"{p}: action/q {arrays['action/q'].shape} and obs/q {arrays['obs/q'].shape} must be (N, n)")
    if joints and len(joints) != arrays["obs/q"].shape[1]:
        raise DatasetError(f"{p}: {len(joints)} follower_joint_names for {arrays['obs/q'].shape[1]} joints")
    if not rate > 0:
        raise DatasetError(f"{p}: rate_hz must be > 0, got {rate}")
    nj = arrays["obs/q"].shape[1]
    state = np.concatenate([arrays["obs/q"], arrays["obs/gripper"][:, None], extra.reshape(n, -1)], axis=1).astype(np.float32)
    action = np.concatenate([arrays["action/q"], arrays["action/gripper"][:, None]], axis=1).astype(np.float32)
    if not (np.all(np.isfinite(state)) and np.all(np.isfinite(action))):
        raise DatasetError(f"{p}: NaN or inf in obs or action")
    human = arrays["source"].astype(np.int64) == _SOURCE_HUMAN
    sample = human & arrays["intervention"].astype(bool) if kind == "clip" else human
    digest = hashlib.sha256(state.tobytes() + action.tobytes() + sample.tobytes()).hexdigest()
    return Episode(
        name=name or p.name,
        kind=kind,
        joint_names=joints or tuple(f"joint{i}" for i in range(nj)),
        rate_hz=rate,
        state=state,
        action=action,
        sample=sample,
        images=images,
        digest=digest,
        end_reason=end_reason,
    )


def read_lerobot_episodes(
    root: str | Path, *, cameras: Sequence[str] = (), image_hw: tuple[int, int] = (96, 128)
) -> list[Episode]:
    """The episodes of a LeRobot v3 dataset (see the module doc), named ``<root name>/episode_NNNNNN``.

    Raises:
        DatasetError: not a v3 dataset, a missing feature or camera, an undecodable frame.
    """
    from copilot.recording.lerobot import read_lerobot, trained_steps

    root = Path(root)
    out = []
    for ep in read_lerobot(root, cameras=cameras):
        names = ep.state_names
        nj = ep.state.shape[1] - 1
        joints = tuple(names[:nj]) if len(names) == nj + 1 else tuple(f"joint{i}" for i in range(nj))
        state = np.concatenate([ep.state, ep.env_state], axis=1).astype(np.float32)
        action = ep.action.astype(np.float32)
        if action.shape[1] != nj + 1:
            raise DatasetError(f"{root}: action has {action.shape[1]} dims, observation.state {nj + 1}")
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(action))):
            raise DatasetError(f"{root}: NaN or inf in episode {ep.index}")
        kind = ep.kind if ep.kind in ("demo", "clip") else "demo"
        sample = trained_steps(kind, ep.source, ep.intervention)
        images = {c: _resize(ep.images[c], image_hw) for c in cameras}
        digest = hashlib.sha256(state.tobytes() + action.tobytes() + sample.tobytes()).hexdigest()
        out.append(
            Episode(
                name=f"{root.name}/{ep.name}",
                kind=kind,
                joint_names=joints,
                rate_hz=float(ep.fps),
                state=state,
                action=action,
                sample=sample,
                images=images,
                digest=digest,
            )
        )
    if not out:
        raise DatasetError(f"{root}: the LeRobot dataset has no episodes")
    return out


def load_episodes(
    paths: Iterable[str | Path], *, cameras: Sequence[str] = (), image_hw: tuple[int, int] = (96, 128)
) -> list[Episode]:
    """Every episode under ``paths`` (schema-v1 files and directories, LeRobot v3 dataset
    directories), checked to agree on joints, state size and rate."""
    from copilot.recording.lerobot import is_lerobot_dataset

    paths = list(paths)
    lerobot = [p for p in paths if is_lerobot_dataset(p)]
    others = [p for p in paths if not is_lerobot_dataset(p)]
    episodes = [read_episode(f, n, cameras=cameras, image_hw=image_hw) for f, n in find_episode_files(others)] if others else []
    for root in lerobot:
        episodes += read_lerobot_episodes(root, cameras=cameras, image_hw=image_hw)
    first = episodes[0]
    for ep in episodes[1:]:
        if ep.joint_names != first.joint_names:
            raise DatasetError(f"{ep.name}: joints {list(ep.joint_names)} differ from {first.name}'s {list(first.joint_names)}")
        if ep.state.shape[1] != first.state.shape[1]:
            raise DatasetError(f"{ep.name}: obs/extra has {ep.extra_dim} dims, {first.name} has {first.extra_dim}")
        if abs(ep.rate_hz - first.rate_hz) > 1e-6 * first.rate_hz:
            raise DatasetError(f"{ep.name}: rate_hz {ep.rate_hz} differs from {first.name}'s {first.rate_hz}")
    if not any(ep.sample.any() for ep in episodes):
        raise DatasetError("no human-driven steps to learn from in these episodes")
    return episodes


def fingerprint(episodes: Iterable[Episode]) -> str:
    """sha256 over the episodes' names and contents: identifies the data a checkpoint was trained on."""
    h = hashlib.sha256()
    for ep in sorted(episodes, key=lambda e: e.name):
        h.update(f"{ep.name}:{ep.digest};".encode())
    return h.hexdigest()


def _val_score(seed: int, name: str) -> float:
    d = hashlib.sha256(f"{seed}:{name}".encode()).digest()
    return int.from_bytes(d[:8], "big") / 2.0**64


def split_episodes(episodes: Sequence[Episode], val_fraction: float, seed: int = 0) -> tuple[list[Episode], list[Episode]]:
    """(train, validation) by episode, per kind, decided by a hash of each episode's name.

    A kind with at least two episodes keeps at least one in each part when ``val_fraction > 0``.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise DatasetError(f"val_fraction: must be in [0, 1), got {val_fraction}")
    train: list[Episode] = []
    val: list[Episode] = []
    for kind in ("demo", "clip"):
        eps = sorted((e for e in episodes if e.kind == kind), key=lambda e: _val_score(seed, e.name))
        if val_fraction == 0.0 or len(eps) < 2:
            train += eps
            continue
        n_val = sum(_val_score(seed, e.name) < val_fraction for e in eps)
        n_val = min(max(n_val, 1), len(eps) - 1)
        val += eps[:n_val]
        train += eps[n_val:]
    return train, val


@dataclass(frozen=True, slots=True)
class Batch:
    """A batch of training samples (raw units; the trainer normalises).

    Attributes:
        state: (B, S) float32.
        actions: (B, chunk, A) float32.
        pad: (B, chunk) bool, True past the episode's end.
        clip: (B,) bool, True for intervention samples of clips.
        images: (B, C, H, W, 3) uint8, or None for state only.
    """

    state: torch.Tensor
    actions: torch.Tensor
    pad: torch.Tensor
    clip: torch.Tensor
    images: torch.Tensor | None


class ChunkDataset:
    """The samples of a list of episodes, gathered into batches by index.

    Args:
        episodes: the episodes (all with the same joints and cameras).
        chunk: actions per sample [steps].
        cameras: the cameras whose images each sample carries, in this order.
        relative_joints: the first this many action dimensions of a chunk are given relative to
            the sample's state, whose first dimensions are the joints (``ActConfig.action_frame``).
        hold_end: end reasons (``Episode.end_reason``) of episodes that ended at their goal: past
            such an episode's end a chunk holds its last action as a target instead of being
            padding (the person holds still, the fingers opening, once the goal is reached). The
            recording stops 0.3 s after the goal, so the descent and the opening are the last
            second of every demo and of every clip that finished the task; masked, their chunks
            teach it from a few steps' targets, while the hovering before it fills whole chunks.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        chunk: int,
        cameras: Sequence[str] = (),
        relative_joints: int = 0,
        hold_end: Collection[str] = (),
    ) -> None:
        if not episodes:
            raise DatasetError("no episodes")
        self.chunk = chunk
        self.relative_joints = relative_joints
        self.cameras = tuple(cameras)
        self.episodes = list(episodes)
        self.state = torch.from_numpy(np.concatenate([e.state for e in episodes]))
        self.action = torch.from_numpy(np.concatenate([e.action for e in episodes]))
        lengths = np.array([e.steps for e in episodes])
        ends = np.cumsum(lengths)
        self._end = torch.from_numpy(np.repeat(ends, lengths)).long()  # per step: its episode's end
        held = np.array([e.end_reason in hold_end for e in episodes])
        self._hold = torch.from_numpy(np.repeat(held, lengths))  # per step: its episode's end is held
        is_clip = np.concatenate([np.full(e.steps, e.kind == "clip") for e in episodes])
        sample = np.concatenate([e.sample for e in episodes])
        self.starts = torch.from_numpy(np.flatnonzero(sample)).long()
        self.is_clip = torch.from_numpy(is_clip[sample.nonzero()[0]])
        self.images = [torch.from_numpy(np.concatenate([e.images[c] for e in episodes])) for c in self.cameras]
        self._offsets = torch.arange(chunk)

    def __len__(self) -> int:
        return int(self.starts.numel())

    @property
    def clip_indices(self) -> torch.Tensor:
        """Sample indices of clip (intervention) samples."""
        return torch.nonzero(self.is_clip).flatten()

    @property
    def demo_indices(self) -> torch.Tensor:
        """Sample indices of demo samples."""
        return torch.nonzero(~self.is_clip).flatten()

    def batch(self, index: torch.Tensor) -> Batch:
        """The samples at ``index`` (B,) (sample indices, not step indices)."""
        t0 = self.starts[index]
        actions, pad = self._chunks(t0)
        images = torch.stack([im[t0] for im in self.images], dim=1) if self.images else None
        return Batch(self.state[t0], actions, pad, self.is_clip[index], images)

    def _chunks(self, t0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The action chunks (B, chunk, A) starting at steps ``t0`` (B,), in the training frame,
        and their padding mask (B, chunk)."""
        steps = t0[:, None] + self._offsets
        end = self._end[t0][:, None]
        pad = (steps >= end) & ~self._hold[t0][:, None]
        steps = torch.minimum(steps, end - 1)  # past the end: the last action (masked in the loss unless held)
        actions = self.action[steps]
        if n := self.relative_joints:
            actions = torch.cat([actions[..., :n] - self.state[t0][:, None, :n], actions[..., n:]], dim=-1)
        return actions, pad

    def sample_arrays(self, block: int = 4096) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(states, actions) of every sample step, for fitting the normalisation. Relative
        actions are those of every step of every chunk (they grow along it), padding left out."""
        states = self.state[self.starts].numpy()
        if not self.relative_joints:
            return states, self.action[self.starts].numpy()
        parts = []
        for i in range(0, len(self), block):
            actions, pad = self._chunks(self.starts[i : i + block])  # no images: only the actions are fitted
            parts.append(actions[~pad].numpy())
        return states, np.concatenate(parts)


# ---------------------------------------------------------------------------------------------
# A synthetic data set in the same schema, for tests and benchmarks that must not depend on the
# recorder or on a simulated task.


def _expert_episode(
    rng: np.random.Generator, *, steps: int, home: NDArray, weights: NDArray, extra_dim: int, start_noise: float
) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray]:
    """A closed-loop expert: joints move towards a goal set by the object state, then grip."""
    n = home.size
    obj = rng.uniform(-1.0, 1.0, extra_dim)
    goal = home + (weights @ obj if extra_dim else 0.3)
    q = home + rng.normal(0.0, start_noise, n)
    qs, gs, aq, ag = [], [], [], []
    g = 0.0
    for _ in range(steps):
        err = goal - q
        a = q + np.clip(0.08 * err, -0.02, 0.02)  # [rad] per step: a velocity-limited approach
        close = float(np.linalg.norm(err) < 0.1)
        qs.append(q.copy())
        gs.append(g)
        aq.append(a)
        ag.append(close)
        q = q + 0.7 * (a - q)  # the follower lags its command
        g = g + 0.5 * (close - g)
    return np.array(qs), np.array(gs), np.array(aq), np.array(ag), np.tile(obj, (steps, 1)), goal


def _render(obj: NDArray, steps: int, hw: tuple[int, int], rng: np.random.Generator) -> NDArray[np.uint8]:
    """Frames with a bright square where the object is (its first two coordinates)."""
    h, w = hw
    base = rng.integers(0, 60, (h, w, 3), dtype=np.uint8)
    x = obj[0] if obj.size > 0 else 0.0
    y = obj[1] if obj.size > 1 else 0.0
    r, c = int((y + 1) / 2 * (h - 12)), int((x + 1) / 2 * (w - 12))
    base[r : r + 12, c : c + 12] = (230, 200, 40)
    return np.repeat(base[None], steps, axis=0)


def write_synthetic_dataset(
    root: str | Path,
    *,
    task: str = "synthetic",
    demos: int = 4,
    clips: int = 2,
    steps: int = 80,
    clip_steps: int | None = None,
    joints: int = 7,
    extra_dim: int = 3,
    cameras: Sequence[str] = (),
    image_hw: tuple[int, int] = (96, 128),
    rate_hz: float = 50.0,
    pre_steps: int = 10,
    home: Sequence[float] | None = None,
    seed: int = 0,
    joint_names: Sequence[str] | None = None,
) -> list[Path]:
    """Write ``demos`` demos and ``clips`` clips of a synthetic reaching task in schema v1.

    The joints are named ``joint_names`` (a real arm's, for a policy that must fit it), else
    ``joint1`` ... ``jointN``.

    Files go to ``root/<task>/demos`` and ``root/<task>/clips``, written under a ``.tmp`` name
    and renamed, as the recorder does. Clips start further from home (the states a policy drifts
    into), with ``pre_steps`` policy steps before the takeover. Returns the files written.
    """
    rng = np.random.default_rng(seed)
    q_home = np.zeros(joints) if home is None else np.asarray(home, dtype=np.float64)
    weights = np.random.default_rng(12345).normal(0.0, 0.25, (joints, extra_dim))
    written = []
    for kind, count, folder in (("demo", demos, "demos"), ("clip", clips, "clips")):
        d = Path(root) / task / folder
        d.mkdir(parents=True, exist_ok=True)
        for i in range(count):
            n = steps if kind == "demo" else (clip_steps or steps // 2) + pre_steps
            noise = 0.05 if kind == "demo" else 0.25
            ep = _expert_episode(rng, steps=n, home=q_home, weights=weights, extra_dim=extra_dim, start_noise=noise)
            path = d / f"{kind}_{i + 1:06d}.hdf5"
            _write_file(path, kind, task, ep, cameras, image_hw, rate_hz, pre_steps if kind == "clip" else 0, rng, joint_names)
            written.append(path)
    return written


def _write_file(
    path: Path,
    kind: str,
    task: str,
    ep: tuple,
    cameras: Sequence[str],
    hw: tuple[int, int],
    rate_hz: float,
    pre: int,
    rng: np.random.Generator,
    joint_names: Sequence[str] | None = None,
) -> None:
    q, g, aq, ag, extra, _ = ep
    n, nj = q.shape
    names = list(joint_names) if joint_names is not None else [f"joint{i + 1}" for i in range(nj)]
    if len(names) != nj:
        raise ValueError(f"joint_names: {len(names)} names for {nj} joints")
    intervention = np.ones(n, dtype=bool) if kind == "demo" else np.arange(n) >= pre
    source = np.where(intervention, 0, 1).astype(np.uint8)
    mode = np.where(intervention, 0, 1).astype(np.uint8)
    t = (np.arange(n) * (1e9 / rate_hz)).astype(np.int64) + 10**12
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as h:
        attrs = {
            "schema_version": SCHEMA_VERSION,
            "kind": kind,
            "task": task,
            "leader_robot": "reference_leader",
            "follower_robot": "synthetic",
            "leader_urdf_sha256": "",
            "follower_urdf_sha256": "",
            "follower_joint_names": json.dumps(names),
            "alpha": 2.0,
            "session_id": "synthetic",
            "start_time": "1970-01-01T00:00:00Z",
            "software_version": "synthetic",
            "rate_hz": float(rate_hz),
            "pre_steps": int(pre),
            "cameras": json.dumps(list(cameras)),
        }
        h.attrs.update(attrs)
        h["time_ns"], h["mode"], h["source"], h["intervention"] = t, mode, source, intervention
        h["action/q"], h["action/gripper"] = aq, ag
        h["obs/q"], h["obs/dq"], h["obs/gripper"] = q, np.gradient(q, axis=0) * rate_hz, g
        h["obs/ee_pos"], h["obs/ee_quat"] = np.zeros((n, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        if extra.shape[1]:
            h["obs/extra"] = extra
        h["leader/q"], h["leader/handle_pos"] = np.zeros((n, 3)), np.zeros((n, 3))
        h["leader/handle_quat"] = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        h["map/alpha"], h["map/c_t"] = np.full(n, 2.0), np.zeros((n, 3))
        h["policy/q"] = np.where(intervention[:, None], np.nan, aq)
        h["policy/gripper"] = np.where(intervention, np.nan, ag)
        for cam in cameras:
            h.create_dataset(f"images/{cam}", data=_render(extra[0], n, hw, rng), chunks=(1, hw[0], hw[1], 3), compression="gzip")
            h[f"stamps/{cam}"] = t
        h["stamps/leader_state"], h["stamps/follower_state"] = t, t
    tmp.rename(path)
