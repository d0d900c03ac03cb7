"""Policy checkpoints: one safetensors file with plain-JSON metadata, never a pickle.

A checkpoint holds the model's weights (``model.*``), the normalisation (``norm.*``) and, for resuming,
the optimiser's state (``optim.*``) and the random generators' states (``rng.*``), all as tensors. The
safetensors header carries one metadata entry, ``copilot``, a JSON document with the model config, the
joint order, the recording rate, the data fingerprint, the software versions, the step and the
training figures. Loading parses tensors and JSON only, so a checkpoint from anywhere cannot run
code; a truncated or corrupt file, a checkpoint of another model, or weights whose shapes do not fit
the config give a :class:`~copilot.errors.CheckpointError` that says which.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from copilot.errors import CheckpointError, ConfigError
from copilot.jsonio import dumps
from policy.act import ActConfig, ActModel
from policy.normalize import Normalizer

__all__ = ["FORMAT", "FORMAT_VERSION", "Checkpoint", "save_checkpoint", "load_checkpoint", "peek_checkpoint", "software_version"]

FORMAT = "copilot-act"
FORMAT_VERSION = 1


def software_version() -> str:
    """copilot's installed version."""
    try:
        return importlib.metadata.version("copilot")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True, kw_only=True)
class Checkpoint:
    """A loaded checkpoint.

    Attributes:
        path: where it was read from.
        version: first 12 hex digits of the file's sha256 (identifies the weights).
        config: the model's sizes.
        normalizer: the state and action statistics.
        joint_names: follower joint order of the state and the action.
        rate_hz: recording rate of the training data: one chunk step lasts 1 / rate_hz [Hz].
        step: optimiser steps trained (counting from the start of this run for a fine-tune).
        data_fingerprint: sha256 of the training data (``policy.data.fingerprint``).
        meta: the whole JSON metadata (train config, figures, versions, parent checkpoint).
        model_state: the model's state dict.
        optim_state: tensors of the optimiser's state by flattened name (empty when not saved).
        rng_state: random generators' states by name (empty when not saved).
    """

    path: str
    version: str
    config: ActConfig
    normalizer: Normalizer
    joint_names: tuple[str, ...]
    rate_hz: float
    step: int
    data_fingerprint: str
    meta: dict[str, Any]
    model_state: dict[str, Tensor] = field(repr=False)
    optim_state: dict[str, Tensor] = field(default_factory=dict, repr=False)
    rng_state: dict[str, Tensor] = field(default_factory=dict, repr=False)

    def build_model(self) -> ActModel:
        """A model of this config with these weights, in eval mode."""
        model = ActModel(_without_weights_file(self.config))
        model.load_state_dict(self.model_state)
        return model.eval()

    def optimizer_state_dict(self) -> dict[str, Any] | None:
        """The optimiser's ``state_dict`` rebuilt from tensors and JSON, or None when not saved."""
        groups = self.meta.get("optim_groups")
        if groups is None:
            return None
        state: dict[int, dict[str, Any]] = {}
        for key, t in self.optim_state.items():
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = t
        return {"state": state, "param_groups": groups}


def _without_weights_file(cfg: ActConfig) -> ActConfig:
    # The checkpoint carries the trained backbone; the original weights file is not needed (and
    # may not exist on the machine that deploys the policy).
    d = cfg.to_dict()
    d["backbone_weights"] = ""
    return ActConfig.from_dict(d)


def _flatten_optimizer(state: dict[str, Any]) -> tuple[dict[str, Tensor], list[dict[str, Any]]]:
    tensors: dict[str, Tensor] = {}
    for idx, entry in state["state"].items():
        for name, value in entry.items():
            t = value if isinstance(value, Tensor) else torch.tensor(value)
            tensors[f"optim.{idx}.{name}"] = t.detach().cpu().contiguous().clone()
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in state["param_groups"]]
    return tensors, groups


def save_checkpoint(
    path: str | Path,
    *,
    model: torch.nn.Module,
    config: ActConfig,
    normalizer: Normalizer,
    joint_names: tuple[str, ...],
    rate_hz: float,
    step: int,
    data_fingerprint: str,
    extra_meta: dict[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    rng_state: dict[str, Tensor] | None = None,
) -> Path:
    """Write a checkpoint atomically (a temporary file renamed over ``path``); returns the path.

    ``extra_meta`` must be plain JSON data (train config, figures, parent checkpoint).
    """
    from safetensors.torch import save_file

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    tensors |= normalizer.tensors()
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.to_dict(),
        "joint_names": list(joint_names),
        "rate_hz": float(rate_hz),
        "step": int(step),
        "data_fingerprint": data_fingerprint,
        "software_version": software_version(),
        "torch_version": torch.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if optimizer is not None:
        optim_tensors, groups = _flatten_optimizer(optimizer.state_dict())
        tensors |= optim_tensors
        meta["optim_groups"] = groups
    for name, t in (rng_state or {}).items():
        tensors[f"rng.{name}"] = t.detach().cpu().contiguous().clone()
    meta |= extra_meta or {}
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        save_file(tensors, str(tmp), metadata={"copilot": dumps(meta)})  # strict: NaN figures as null
        os.replace(tmp, p)
    except BaseException:  # a full disk, or a stop by signal mid-write: no half file left behind
        tmp.unlink(missing_ok=True)
        raise
    return p


def _parse(raw: bytes, p: Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    from safetensors.torch import load

    try:
        tensors = load(raw)
    except Exception as err:  # safetensors raises its own error type for a bad header or length
        raise CheckpointError(f"{p}: not a valid checkpoint (truncated or corrupt file?): {err}") from err
    header_len = int.from_bytes(raw[:8], "little")
    try:
        header = json.loads(raw[8 : 8 + header_len])
        meta = json.loads(header.get("__metadata__", {}).get("copilot", "null"))
    except (json.JSONDecodeError, AttributeError) as err:
        raise CheckpointError(f"{p}: checkpoint metadata is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a copilot ACT checkpoint (no '{FORMAT}' metadata)")
    return tensors, meta


_MAX_HEADER = 100 * 2**20  # safetensors' own limit on the JSON header [bytes]


def peek_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's metadata, reading only its header, after checking that the file is complete.

    Cheap (no tensors are read): a caller can reject a truncated or foreign file, or one for
    another robot, before it starts a process to load it.

    Raises:
        CheckpointError: missing, truncated or corrupt file, or not a copilot checkpoint.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        with p.open("rb") as f:
            n = int.from_bytes(f.read(8), "little")
            if size < 8 or n > min(size - 8, _MAX_HEADER):
                raise CheckpointError(f"{p}: not a valid checkpoint (truncated or corrupt file?): bad header length")
            header = json.loads(f.read(n))
        end = max((int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"), default=0)
        meta = json.loads(header.get("__metadata__", {}).get("copilot", "null"))
    except CheckpointError:
        raise  # already says what is wrong (a CheckpointError is a ValueError: not wrapped twice)
    except OSError as err:
        raise CheckpointError(f"{p}: cannot read checkpoint: {err.strerror or err}") from err
    except (ValueError, KeyError, TypeError, AttributeError) as err:  # JSON or layout errors
        raise CheckpointError(f"{p}: not a valid checkpoint (truncated or corrupt file?): {err}") from err
    if 8 + n + end != size:
        raise CheckpointError(
            f"{p}: not a valid checkpoint (truncated or corrupt file?): {size} bytes, the header describes {8 + n + end}"
        )
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a copilot ACT checkpoint (no '{FORMAT}' metadata)")
    return meta


def _check_model_state(state: dict[str, Tensor], cfg: ActConfig, p: Path) -> None:
    expected = ActModel(_without_weights_file(cfg)).state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [
        f"{k} {tuple(state[k].shape)} (config wants {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    problems = []
    for label, items in (("wrong shapes", wrong), ("missing weights", missing), ("unexpected weights", unexpected)):
        if items:
            problems.append(f"{label}: {', '.join(items[:4])}{' ...' if len(items) > 4 else ''}")
    if problems:
        raise CheckpointError(f"{p}: weights do not fit the checkpoint's config ({'; '.join(problems)})")


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read and check a checkpoint.

    Raises:
        CheckpointError: missing, truncated or corrupt file; not a copilot checkpoint; a newer
            format; a bad config or normalisation; weights that do not fit the config.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise CheckpointError(f"{p}: cannot read checkpoint: {err.strerror or err}") from err
    tensors, meta = _parse(raw, p)
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format {meta['format_version']} is newer than this copilot reads ({FORMAT_VERSION})"
        )
    try:
        cfg = ActConfig.from_dict(meta["config"])
    except (ConfigError, KeyError, TypeError) as err:
        raise CheckpointError(f"{p}: bad model config in checkpoint: {err}") from err
    norm = Normalizer.from_tensors({k: v for k, v in tensors.items() if k.startswith("norm.")})
    if norm.state_dim != cfg.state_dim or norm.action_dim != cfg.action_dim:
        raise CheckpointError(
            f"{p}: normalisation is for state {norm.state_dim} / action {norm.action_dim}, "
            f"the config for {cfg.state_dim} / {cfg.action_dim}"
        )
    model_state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    _check_model_state(model_state, cfg, p)
    joints = tuple(meta.get("joint_names", ()))
    if len(joints) != cfg.joints:
        raise CheckpointError(f"{p}: {len(joints)} joint names for a model of {cfg.joints} joints")
    if not float(meta.get("rate_hz", 0.0)) > 0:
        raise CheckpointError(f"{p}: rate_hz must be > 0, got {meta.get('rate_hz')!r}")
    return Checkpoint(
        path=str(p),
        version=hashlib.sha256(raw).hexdigest()[:12],
        config=cfg,
        normalizer=norm,
        joint_names=joints,
        rate_hz=float(meta.get("rate_hz", 0.0)),
        step=int(meta.get("step", 0)),
        data_fingerprint=str(meta.get("data_fingerprint", "")),
        meta=meta,
        model_state=model_state,
        optim_state={k: v for k, v in tensors.items() if k.startswith("optim.")},
        rng_state={k[4:]: v for k, v in tensors.items() if k.startswith("rng.")},
    )
