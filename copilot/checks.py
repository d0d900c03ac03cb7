"""Checks of configuration values shared by the core's sections and the drivers' own sections:
each raises a ConfigError that names the key and says what it must be."""

from __future__ import annotations

import math

import numpy as np

from copilot.errors import ConfigError

__all__ = ["positive", "nonneg", "vector"]


def positive(name: str, value: float) -> None:
    """``value`` is a finite number > 0."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: must be a finite number > 0, got {value!r}")


def nonneg(name: str, value: float) -> None:
    """``value`` is a finite number >= 0."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name}: must be a finite number >= 0, got {value!r}")


def vector(name: str, value: tuple[float, ...] | None, n: int | None = None) -> None:
    """``value`` is None or a flat list of finite numbers (``n`` of them when given)."""
    if value is None:
        return
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1 or (n is not None and a.size != n) or not np.all(np.isfinite(a)):
        want = f"{n} finite numbers" if n else "a list of finite numbers"
        raise ConfigError(f"{name}: must be {want}, got {value!r}")
