"""Normalisation of the policy's inputs and outputs.

State and action are normalised per dimension with the training data's mean and standard deviation;
the std is floored so that a joint that never moved in the demos (or the gripper of a task that never
grasps) does not blow a small change up into a huge input. The statistics travel in the checkpoint:
a fine-tune keeps the base policy's statistics, since the weights were trained for them.

Images are scaled from uint8 to [0, 1] and normalised with the ImageNet statistics that a
pretrained ResNet-18 expects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from copilot.errors import CheckpointError, ConfigError

__all__ = ["Normalizer", "IMAGENET_MEAN", "IMAGENET_STD", "normalize_images", "DEFAULT_STD_FLOOR"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEFAULT_STD_FLOOR = 1e-2  # [rad] for joints, [-] for the gripper and object state


def _ro(a: NDArray[np.floating]) -> NDArray[np.float32]:
    out = np.ascontiguousarray(a, dtype=np.float32)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, kw_only=True)
class Normalizer:
    """Per-dimension statistics of the state and the action.

    Attributes:
        state_mean: (S,) mean of the state vector (q [rad], gripper [-], extra).
        state_std: (S,) its std, floored.
        action_mean: (A,) mean of the action (q targets [rad], gripper [-]).
        action_std: (A,) its std, floored.
    """

    state_mean: NDArray[np.float32]
    state_std: NDArray[np.float32]
    action_mean: NDArray[np.float32]
    action_std: NDArray[np.float32]
    _t: dict[str, Tensor] = field(init=False, repr=False, compare=False)  # the statistics as tensors

    def __post_init__(self) -> None:
        for name in ("state_mean", "state_std", "action_mean", "action_std"):
            a = np.asarray(getattr(self, name))
            if a.ndim != 1 or not np.all(np.isfinite(a)):
                raise ConfigError(f"{name}: must be a finite 1-D array, got shape {a.shape}")
            object.__setattr__(self, name, _ro(a))
        if self.state_mean.shape != self.state_std.shape or self.action_mean.shape != self.action_std.shape:
            raise ConfigError("mean and std must have the same shape")
        if np.any(self.state_std <= 0) or np.any(self.action_std <= 0):
            raise ConfigError("std must be > 0 in every dimension")
        # Tensor copies made once: the arrays are read-only, which torch.from_numpy warns about.
        cache = {k: torch.tensor(np.array(getattr(self, k))) for k in ("state_mean", "state_std", "action_mean", "action_std")}
        object.__setattr__(self, "_t", cache)

    @staticmethod
    def fit(states: NDArray[np.floating], actions: NDArray[np.floating], std_floor: float = DEFAULT_STD_FLOOR) -> Normalizer:
        """Statistics of (N, S) states and (N, A) actions, with every std at least ``std_floor``."""
        if std_floor <= 0:
            raise ConfigError(f"std_floor: must be > 0, got {std_floor}")
        s = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float64)
        if s.ndim != 2 or a.ndim != 2 or len(s) == 0 or len(a) == 0:
            raise ConfigError(f"need (N, S) states and (N, A) actions with N > 0, got {s.shape} and {a.shape}")
        return Normalizer(
            state_mean=s.mean(0),
            state_std=np.maximum(s.std(0), std_floor),
            action_mean=a.mean(0),
            action_std=np.maximum(a.std(0), std_floor),
        )

    @property
    def state_dim(self) -> int:
        return int(self.state_mean.size)

    @property
    def action_dim(self) -> int:
        return int(self.action_mean.size)

    def state(self, x: Tensor) -> Tensor:
        """Normalise (..., S) states."""
        return (x - self._t["state_mean"]) / self._t["state_std"]

    def action(self, x: Tensor) -> Tensor:
        """Normalise (..., A) actions."""
        return (x - self._t["action_mean"]) / self._t["action_std"]

    def unaction(self, x: Tensor) -> Tensor:
        """(..., A) normalised actions back to joint targets [rad] and gripper [-]."""
        return x * self._t["action_std"] + self._t["action_mean"]

    def tensors(self) -> dict[str, Tensor]:
        """The statistics as named tensors (what a checkpoint stores)."""
        return {f"norm.{k}": v.clone() for k, v in self._t.items()}

    @staticmethod
    def from_tensors(t: dict[str, Tensor]) -> Normalizer:
        """The inverse of :meth:`tensors`."""
        keys = ("state_mean", "state_std", "action_mean", "action_std")
        missing = [k for k in keys if f"norm.{k}" not in t]
        if missing:
            raise CheckpointError(f"normalisation missing: {', '.join(missing)}")
        try:
            return Normalizer(**{k: t[f"norm.{k}"].double().numpy() for k in keys})
        except ConfigError as err:
            raise CheckpointError(f"bad normalisation: {err}") from err


# x / 255 normalised is x * _SCALE - _SHIFT, per channel: one multiply-subtract pass over the pixels.
_SCALE = (1.0 / (255.0 * torch.tensor(IMAGENET_STD, dtype=torch.float64))).to(torch.float32).view(3, 1, 1)
_SHIFT = (
    (torch.tensor(IMAGENET_MEAN, dtype=torch.float64) / torch.tensor(IMAGENET_STD, dtype=torch.float64))
    .to(torch.float32)
    .view(3, 1, 1)
)


def normalize_images(images: Tensor) -> Tensor:
    """(..., H, W, 3) uint8 RGB images -> (..., 3, H, W) float32, scaled and ImageNet-normalised.

    The result is contiguous: the channel move is a view, and converting that view with the default
    ``preserve_format`` would keep its channels-last strides, which makes every convolution of the
    backbone copy or run its slow path (a two-camera batch-1 forward took 34-39 ms instead of 20 ms).
    """
    x = images.movedim(-1, -3).to(torch.float32, memory_format=torch.contiguous_format)
    return x.mul_(_SCALE.to(x.device)).sub_(_SHIFT.to(x.device))
