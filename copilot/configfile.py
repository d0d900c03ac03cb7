"""What the files that describe a run share: reading the TOML, ``--set`` overrides, typed tables, writing it back.

An experiment file or a training file is a TOML document of sections (``[protocol]``, ``[model]``,
``[train]`` ...), each the fields of one frozen dataclass. This module knows no section: it reads
the document (:func:`read_toml`), applies ``--set section.key=value`` overrides
(:func:`apply_sets`), builds one dataclass from its table with errors that name the file, the
section and the key (:func:`typed_table`), and writes a document back as TOML (:func:`to_toml`), so
that what a run resolved can be stored beside its results and run again.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from copilot.config import section_from_table
from copilot.errors import ConfigError

__all__ = ["read_toml", "parse_set", "apply_sets", "check_type", "typed_table", "to_toml"]


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed document; ConfigError (one line, naming the file) when it is missing or not TOML."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, not a file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file") from None


def parse_set(text: str) -> tuple[tuple[str, ...], Any]:
    """``section.key=value`` -> ((section, key), value). The value is read as a TOML value
    (``3``, ``2.5``, ``true``, ``[2, 2]``, ``"x"``); anything that is not one is a plain string,
    so ``--set operator.profile=fast`` needs no quotes."""
    path, sep, value = text.partition("=")
    keys = tuple(k.strip() for k in path.split("."))
    if not sep or len(keys) < 2 or not all(keys):
        raise ConfigError(f"--set {text!r}: must be section.key=value (for example protocol.rollouts=10)")
    raw = value.strip()
    try:
        parsed: Any = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = raw
    return keys, parsed


def apply_sets(doc: Mapping[str, Any], sets: Iterable[str]) -> dict[str, Any]:
    """A copy of ``doc`` with each ``section.key=value`` written in (tables made where missing;
    the sections' own checks then decide whether the key exists)."""
    out: dict[str, Any] = copy.deepcopy(dict(doc))
    for text in sets:
        keys, value = parse_set(text)
        table = out
        for k in keys[:-1]:
            table = table.setdefault(k, {})
            if not isinstance(table, dict):
                raise ConfigError(f"--set {text!r}: {k} is a value, not a table")
        table[keys[-1]] = value
    return out


def check_type(value: Any, hint: Any, key: str) -> None:
    """The scalar types TOML keeps apart and a dataclass would not check: bool, int, float, str."""
    args = get_args(hint)
    if get_origin(hint) is not None and type(None) in args:
        if value is None:
            return
        hint = next(a for a in args if a is not type(None))
    if hint is bool and not isinstance(value, bool):
        raise ConfigError(f"{key}: must be true or false, got {value!r}")
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"{key}: must be an integer, got {value!r}")
    if hint is float and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ConfigError(f"{key}: must be a number, got {value!r}")
    if hint is str and not isinstance(value, str):
        raise ConfigError(f"{key}: must be a string, got {value!r}")


def typed_table(cls: type, table: Mapping[str, Any], where: str, *, keys: Iterable[str] | None = None, **fixed: Any) -> Any:
    """``cls`` built from ``table`` (and the ``fixed`` fields, which the table may not name).

    Args:
        where: the prefix of every message, ``"exp.toml: [rig] "``.
        keys: the fields the table may name (default: all but ``fixed``).

    Raises:
        ConfigError: an unknown key (the valid ones listed), a value of the wrong type, or one the
            dataclass refuses, each naming the key.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where.rstrip()}: must be a table, got {table!r}")
    hints = get_type_hints(cls)
    allowed = list(keys) if keys is not None else [f.name for f in dataclasses.fields(cls) if f.name not in fixed]
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key; valid keys: {', '.join(allowed)}")
    for k, v in table.items():
        check_type(v, hints[k], f"{where}{k}")
    try:
        return section_from_table(cls, dict(table) | fixed, where)
    except ConfigError as err:  # "RigConfig.control_hz must ..." names the key as the file does
        raise ConfigError(str(err).replace(f"{where}{cls.__name__}.", where, 1)) from None


# ------------------------------------------------------------------------------ writing
def _value(v: Any, key: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        text = repr(v)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x, key) for x in v) + "]"
    raise ConfigError(f"{key}: {v!r} cannot be written as TOML")


def to_toml(doc: Mapping[str, Any], header: str = "") -> str:
    """``doc`` (sections of keys, sub-tables as nested dicts) as TOML; keys whose value is None
    are left out (TOML has no null: the reader takes the field's default, which is None)."""
    lines = [f"# {ln}" if ln else "#" for ln in header.splitlines()]

    def table(name: str, t: Mapping[str, Any]) -> None:
        if lines:
            lines.append("")
        lines.append(f"[{name}]")
        subs = []
        for k, v in t.items():
            if isinstance(v, Mapping):
                subs.append((k, v))
            elif v is not None:
                lines.append(f"{k} = {_value(v, f'[{name}] {k}')}")
        for k, v in subs:
            table(f"{name}.{k}", v)

    for name, t in doc.items():
        table(name, t)
    return "\n".join(lines) + "\n"
