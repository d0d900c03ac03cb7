"""An experiment described by a file: the TOML sections, their validation, the resolved file a run stores.

    [protocol]   what is run: tasks, seeds, warmup, added, rollouts, obs, finetune_every, ...
                 (ExperimentConfig's own fields; ``tasks`` and ``seeds`` list what the file is
                 for, ``--task`` and ``--seed`` pick one)
    [operator]   profile ("fast", "human"), time_scale, and [operator.hand] / [operator.gate]
                 fields that differ from the profile's (sim.operator.HandConfig, GateConfig)
    [rig]        the simulated rig (RigConfig's other fields)
    [model]      ACT's sizes (policy.act.ActConfig; the same section ``copilot train`` reads)
    [train]      the from-scratch trainings (TrainSettings: steps, batch_size, lr, ...)
    [finetune]   the fine-tunes and their recipe (steps, lr, intervention_share, clip_share_mode,
                 holdout_check, holdout_fraction, holdout_rule)
    [recipes]    the recipe study: names
    [alpha]      the alpha study (AlphaConfig: alphas, trials, distance, ...)

A key a section does not have, a value of the wrong type and a value out of range are refused
before any work, in one line naming the file, the section and the key. A key left out takes the
dataclass's default; the resolved file (:func:`resolved_text`) names every setting, and every
``results.json``, ``recipes.json``, ``alpha.json`` and checkpoint of a run carries it, so that
``copilot experiment run results.json --rerun`` runs exactly that again.

The section of a dataclass field is derived from the dataclasses themselves: a field added to
ExperimentConfig is a ``[protocol]`` key, one added to RigConfig a ``[rig]`` key, one added to
TrainSettings a ``[train]`` key (``[finetune]`` when its name starts with ``finetune_``, which
the file drops: ``[finetune] steps`` is ``finetune_steps``).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, get_type_hints

from copilot.configfile import apply_sets, check_type, read_toml, to_toml, typed_table
from copilot.errors import ConfigError
from sim.experiment.config import ExperimentConfig, RigConfig, TrainSettings
from sim.operator import GateConfig, HandConfig, operator_profile
from sim.tasks import TASKS

__all__ = [
    "SECTIONS",
    "ExperimentFile",
    "load_experiment_file",
    "file_from_results",
    "doc_from_config",
    "resolved_doc",
    "resolved_text",
    "rig_sections",
    "alpha_resolved_text",
]

SECTIONS = ("protocol", "operator", "rig", "model", "train", "finetune", "recipes", "alpha")

# ExperimentConfig fields that are not [protocol] keys: the command line picks task and seed from
# the file's lists and names the output folder; rig and train have sections of their own.
_NOT_PROTOCOL = ("task", "seed", "out", "rig", "train")
# RigConfig fields the [operator] section sets (the profile's hand, gate and time scale).
_OPERATOR_FIELDS = ("operator", "time_scale", "hand", "gate")
# TrainSettings fields of the [finetune] section besides its finetune_* fields: what only a
# fine-tune uses (the clips' share, the recipe, what a fine-tune trains on past an episode's end).
_FINETUNE_FIELDS = (
    "intervention_share",
    "clip_share_mode",
    "holdout_check",
    "holdout_fraction",
    "holdout_rule",
    "hold_goal_end",
)
_ALPHA_NOT_KEYS = ("rig", "out")


def _protocol_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(ExperimentConfig) if f.name not in _NOT_PROTOCOL]


def _rig_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(RigConfig) if f.name not in _OPERATOR_FIELDS]


def _train_map() -> dict[str, str]:
    """[train] key -> TrainSettings field."""
    return {
        f.name: f.name
        for f in dataclasses.fields(TrainSettings)
        if f.name != "sizes" and not f.name.startswith("finetune_") and f.name not in _FINETUNE_FIELDS
    }


def _finetune_map() -> dict[str, str]:
    """[finetune] key -> TrainSettings field."""
    names = [f.name for f in dataclasses.fields(TrainSettings)]
    out = {n.removeprefix("finetune_"): n for n in names if n.startswith("finetune_")}
    return out | {k: k for k in _FINETUNE_FIELDS if k in names}


@dataclass(frozen=True)
class ExperimentFile:
    """An experiment file, read and validated (its ``--set`` overrides applied).

    Attributes:
        source: where it was read from (for messages and the resolved file's header).
        doc: the parsed sections.
        tasks: the tasks it is for.
        seeds: the seeds it is for (empty: it names none, and ``--seed`` must).
    """

    source: str
    doc: dict[str, Any]
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]

    def config(
        self, *, task: str | None = None, seed: int | None = None, out: str | None = None, workers: int | None = None
    ) -> ExperimentConfig:
        """The experiment of one task and seed of this file (the only ones where it lists one)."""
        task = self._pick("--task", "tasks", task, self.tasks)
        seed = self._pick("--seed", "seeds", seed, self.seeds)
        cfg = _build(self.doc, self.source, task=task, seed=seed, out=out or f"runs/experiment-{task}-{seed}")
        return cfg if workers is None else replace(cfg, workers=workers)

    def _pick(self, option: str, key: str, value: Any, allowed: tuple[Any, ...]) -> Any:
        listed = ", ".join(map(str, allowed))
        if not allowed:  # the file names none: the command line must
            if value is None:
                raise ConfigError(f"{option}: {self.source} lists no [protocol] {key}: name one with {option}")
            return value
        if value is None:
            if len(allowed) != 1:
                raise ConfigError(f"{option}: {self.source} is for {key} {listed}: name one with {option}")
            return allowed[0]
        if value not in allowed:
            raise ConfigError(
                f"{option} {value}: not one of {self.source}'s [protocol] {key} ({listed}); "
                f"another file, or --set protocol.{key}=[{value}]"
            )
        return value

    @property
    def any_seed(self) -> int:
        """A seed the file is for (its first; 0 where it names none): for what does not depend on it."""
        return self.seeds[0] if self.seeds else 0

    def recipes(self) -> tuple[str, ...] | None:
        """The [recipes] section's names (None: the section names none)."""
        names = self.doc.get("recipes", {}).get("names")
        return None if names is None else tuple(names)

    def alpha_table(self) -> dict[str, Any]:
        """The [alpha] section's AlphaConfig fields (every one; the defaults where it names none)."""
        return _alpha_kwargs(self.doc.get("alpha", {}), self.source)


# ---------------------------------------------------------------------------- reading
def load_experiment_file(path: str | Path, sets: Sequence[str] = ()) -> ExperimentFile:
    """Read, override and validate an experiment file (every section, before any work).

    Raises:
        ConfigError: one line naming the file, the section and the key.
    """
    return from_doc(read_toml(path), str(path), sets)


def from_doc(doc: Mapping[str, Any], source: str, sets: Sequence[str] = ()) -> ExperimentFile:
    """An ExperimentFile from a parsed document (a file's, or one rebuilt from a results.json)."""
    doc = apply_sets(doc, sets)
    unknown = sorted(set(doc) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: [{unknown[0]}]: unknown section; valid sections: {', '.join(SECTIONS)}")
    for name, value in doc.items():
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {name}: must be a table [{name}], got {value!r}")
    proto = doc.get("protocol", {})
    tasks = _list(proto, "tasks", str, source, default=list(TASKS))
    for t in tasks:
        if t not in TASKS:
            raise ConfigError(f"{source}: [protocol] tasks: unknown task {t!r}; known: {', '.join(TASKS)}")
    seeds = _list(proto, "seeds", int, source, default=None)
    if any(s < 0 for s in seeds):
        raise ConfigError(f"{source}: [protocol] seeds: must be integers >= 0, got {seeds!r}")
    f = ExperimentFile(source=source, doc=dict(doc), tasks=tuple(tasks), seeds=tuple(seeds))
    _build(f.doc, source, task=f.tasks[0], seed=f.any_seed, out="runs/experiment")  # every section checked now
    _check_recipes(doc.get("recipes", {}), source)
    _alpha_kwargs(doc.get("alpha", {}), source)
    return f


def _list(table: Mapping[str, Any], key: str, kind: type, source: str, default: list[Any] | None) -> list[Any]:
    if key not in table and default is None:
        return []
    v = table.get(key, default)
    ok = isinstance(v, list) and v and all(isinstance(x, kind) and not isinstance(x, bool) for x in v)
    if not ok:
        what = "names" if kind is str else "integers"
        raise ConfigError(f"{source}: [protocol] {key}: must be a non-empty list of {what}, got {v!r}")
    if len(set(v)) != len(v):
        raise ConfigError(f"{source}: [protocol] {key}: lists an entry twice: {v!r}")
    return list(v)


def _check_recipes(table: Mapping[str, Any], source: str) -> None:
    from sim.experiment.recipes import RECIPES

    unknown = sorted(set(table) - {"names"})
    if unknown:
        raise ConfigError(f"{source}: [recipes] {unknown[0]}: unknown key; valid keys: names")
    names = table.get("names", list(RECIPES))
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise ConfigError(f"{source}: [recipes] names: must be a non-empty list of recipe names, got {names!r}")
    bad = [n for n in names if n not in RECIPES]
    if bad:
        raise ConfigError(f"{source}: [recipes] names: unknown recipe {bad[0]!r}; known: {', '.join(RECIPES)}")


def _alpha_kwargs(table: Mapping[str, Any], source: str) -> dict[str, Any]:
    from sim.experiment.alpha import AlphaConfig

    keys = [f.name for f in dataclasses.fields(AlphaConfig) if f.name not in _ALPHA_NOT_KEYS]
    cfg = typed_table(AlphaConfig, table, f"{source}: [alpha] ", keys=keys)
    return {k: getattr(cfg, k) for k in keys}


def _build(doc: Mapping[str, Any], source: str, *, task: str, seed: int, out: str) -> ExperimentConfig:
    """ExperimentConfig of ``task`` and ``seed`` from the document; each section's errors name it."""
    rig = _rig(doc.get("rig", {}), doc.get("operator", {}), source)
    train = _train(doc, source)
    proto = {k: v for k, v in doc.get("protocol", {}).items() if k not in ("tasks", "seeds")}
    where = f"{source}: [protocol] "
    keys = _protocol_fields()
    typed_table(ExperimentConfig, proto, where, keys=keys, task=task, seed=seed)  # [protocol]'s own errors
    try:
        return typed_table(ExperimentConfig, proto, where, keys=keys, task=task, seed=seed, rig=rig, train=train, out=out)
    except ConfigError as err:  # what only the sections together decide (an image run's image size)
        text = str(err).replace("[protocol] ", "", 1)
        key = text.removeprefix(f"{source}: ").split(":")[0]
        section = "rig" if key in _rig_fields() else "protocol"
        raise ConfigError(text.replace(f"{source}: ", f"{source}: [{section}] ", 1)) from None


def _rig(table: Mapping[str, Any], operator: Mapping[str, Any], source: str) -> RigConfig:
    rig: RigConfig = typed_table(RigConfig, table, f"{source}: [rig] ", keys=_rig_fields())
    where = f"{source}: [operator] "
    unknown = sorted(set(operator) - {"profile", "time_scale", "hand", "gate"})
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key; valid keys: profile, time_scale, hand, gate")
    name = operator.get("profile", rig.operator)
    if not isinstance(name, str):
        raise ConfigError(f"{where}profile: must be a string, got {name!r}")
    try:
        p = operator_profile(name)
    except ConfigError as err:
        raise ConfigError(f"{where}profile: {err}".replace("operator: ", "", 1)) from None
    hand = typed_table(HandConfig, dataclasses.asdict(p.hand) | dict(operator.get("hand", {})), f"{source}: [operator.hand] ")
    gate = typed_table(GateConfig, dataclasses.asdict(p.gate) | dict(operator.get("gate", {})), f"{source}: [operator.gate] ")
    scale = operator.get("time_scale", p.time_scale)
    checked = typed_table(RigConfig, {"time_scale": scale}, where, keys=["time_scale"])
    return replace(rig, operator=p.name, hand=hand, gate=gate, time_scale=checked.time_scale)


def _train(doc: Mapping[str, Any], source: str) -> TrainSettings:
    from policy.settings import model_sizes

    sizes = model_sizes(doc.get("model", {}), f"{source}: [model] ", data_keys=False)
    kwargs: dict[str, Any] = {}
    hints = get_type_hints(TrainSettings)
    for section, mapping in (("train", _train_map()), ("finetune", _finetune_map())):
        table = doc.get(section, {})
        where = f"{source}: [{section}] "
        unknown = sorted(set(table) - set(mapping))
        if unknown:
            raise ConfigError(f"{where}{unknown[0]}: unknown key; valid keys: {', '.join(mapping)}")
        mapped = {mapping[k]: v for k, v in table.items()}
        for k, v in table.items():
            check_type(v, hints[mapping[k]], f"{where}{k}")
        try:  # the ranges: TrainSettings' own, and the TrainConfig each training builds from it
            s = TrainSettings(**mapped)
            s.config(steps=s.steps if section == "train" else s.finetune_steps, seed=0, finetune=section == "finetune")
        except ConfigError as err:
            raise ConfigError(f"{where}{_file_key(str(err), mapping)}") from None
        kwargs |= mapped
    return TrainSettings(**kwargs, sizes=tuple(sizes.items()))


def _file_key(message: str, mapping: Mapping[str, str]) -> str:
    """A TrainSettings message with the field's name as the file's key (finetune_steps -> steps)."""
    for key, name in mapping.items():
        if key != name and message.startswith(name):
            return key + message[len(name) :]
    return message


# ---------------------------------------------------------------------------- writing
def resolved_doc(cfg: ExperimentConfig, *, recipes: Sequence[str] | None = None) -> dict[str, Any]:
    """Every setting of ``cfg`` as the file's sections (``tasks`` and ``seeds`` its own one)."""
    from policy.settings import model_sizes

    train_map, finetune_map = _train_map(), _finetune_map()
    doc: dict[str, Any] = {
        "protocol": {"tasks": [cfg.task], "seeds": [cfg.seed]} | {k: _plain(getattr(cfg, k)) for k in _protocol_fields()},
        **rig_sections(cfg.rig),
        "model": {k: _plain(v) for k, v in model_sizes(dict(cfg.train.sizes), "model: ", data_keys=False).items()},
        "train": {k: _plain(getattr(cfg.train, f)) for k, f in train_map.items()},
        "finetune": {k: _plain(getattr(cfg.train, f)) for k, f in finetune_map.items()},
    }
    if recipes is not None:
        doc["recipes"] = {"names": list(recipes)}
    return doc


def rig_sections(rig: RigConfig) -> dict[str, Any]:
    """The [operator] and [rig] sections of ``rig``, every setting named."""
    return {
        "operator": {
            "profile": rig.operator,
            "time_scale": rig.time_scale,
            "hand": dataclasses.asdict(rig.hand),
            "gate": dataclasses.asdict(rig.gate),
        },
        "rig": {k: _plain(getattr(rig, k)) for k in _rig_fields()},
    }


def alpha_resolved_text(cfg: Any, *, source: str = "") -> str:
    """The resolved file of an alpha study (AlphaConfig): its [operator], [rig] and [alpha]."""
    alpha = {f.name: _plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if f.name not in _ALPHA_NOT_KEYS}
    head = "copilot experiment alpha: every setting of one study" + (f", resolved from {source}" if source else "")
    return to_toml(rig_sections(cfg.rig) | {"alpha": alpha}, header=head)


def resolved_text(cfg: ExperimentConfig, *, source: str = "", recipes: Sequence[str] | None = None) -> str:
    """The resolved file of ``cfg`` as TOML: ``copilot experiment run`` of it runs ``cfg`` again."""
    head = "copilot experiment: every setting of one run" + (f", resolved from {source}" if source else "")
    return to_toml(resolved_doc(cfg, recipes=recipes), header=head)


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {k: _plain(x) for k, x in dataclasses.asdict(v).items()}
    return v


# ---------------------------------------------------------------------- from a results.json
def doc_from_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """A file's sections from a results.json's ``details.config`` (``asdict`` of the run's
    ExperimentConfig): how runs made before the files existed are rerun and compared."""
    rig = dict(config.get("rig", {}))
    train = dict(config.get("train", {}))
    operator = {k: rig.pop(k) for k in ("hand", "gate") if k in rig}
    if "operator" in rig:
        operator["profile"] = rig.pop("operator")
    if "time_scale" in rig:
        operator["time_scale"] = rig.pop("time_scale")
    model = {k: v for k, v in (tuple(kv) for kv in train.pop("sizes", []))}
    train_map, finetune_map = _train_map(), _finetune_map()
    back_train = {k: train.pop(f) for k, f in train_map.items() if f in train}
    back_ft = {k: train.pop(f) for k, f in finetune_map.items() if f in train}
    back_train |= train  # a field that is no longer a setting: the [train] check names it
    proto = {k: v for k, v in config.items() if k not in _NOT_PROTOCOL}
    return {
        "protocol": {"tasks": [config["task"]], "seeds": [config["seed"]]} | proto,
        "operator": operator,
        "rig": {k: v for k, v in rig.items() if v is not None},
        "model": model,
        "train": back_train,
        "finetune": back_ft,
    }


def file_from_results(path: str | Path) -> tuple[ExperimentFile, dict[str, Any]]:
    """The experiment file a results.json (or recipes.json) ran with, and the results.

    The resolved file it carries (``details.experiment_file``, or ``experiment_file`` at the top
    of a study's file) where it has one; else its ``details.config`` (runs made before the files).
    """
    p = Path(path)
    try:
        results = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not a JSON results file: {err}") from None
    details = results.get("details", {}) if isinstance(results, dict) else {}
    text = results.get("experiment_file") or details.get("experiment_file") if isinstance(results, dict) else None
    if text:
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{p}: its experiment_file is not valid TOML: {err}") from None
        return from_doc(doc, str(p)), results
    if "config" in details:
        return from_doc(doc_from_config(details["config"]), str(p)), results
    raise ConfigError(f"{p}: records neither the file it ran with (experiment_file) nor its config: it cannot be rerun")
