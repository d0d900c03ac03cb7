"""Strict JSON: what copilot prints or writes as JSON parses with any JSON parser.

Python's ``json`` writes ``NaN`` and ``Infinity`` for non-finite floats, which JSON does not have;
here they become ``null``. Numpy scalars and arrays become numbers and lists.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["strict", "dumps", "write_json"]


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (recursively, new containers)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    tolist = getattr(obj, "tolist", None)  # numpy scalars and arrays
    if callable(tolist) and type(obj).__module__ == "numpy":
        return strict(tolist())
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`strict` (``obj``), refusing anything non-finite that is left."""
    return json.dumps(strict(obj), allow_nan=False, **kwargs)


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as strict JSON, atomically: a temporary file in the same folder renamed over
    ``path``, so an interrupted write never leaves a half file under the name."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(dumps(obj, indent=indent) + "\n")
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p
