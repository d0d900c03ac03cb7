"""The ``[model]`` and ``[train]`` sections of a run's file, read the same by ``copilot train``,
``copilot finetune`` and ``copilot experiment``.

- ``[model]``: the sizes of ACT (:class:`policy.act.ActConfig`'s fields but ``joints`` and
  ``extra_dim``, which come from the data). A file that names none gets ACT's defaults; the
  resolved file (:func:`model_sizes`) names every one.
- ``[train]`` (``copilot train``) and ``[finetune]`` (``copilot finetune``): the fields of
  :class:`policy.train.TrainConfig`. The experiment reads its own subset of these keys
  (:mod:`sim.experiment.files`), with the same meaning.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from copilot.configfile import apply_sets, read_toml, to_toml, typed_table
from copilot.errors import ConfigError

__all__ = ["DATA_KEYS", "EXPERIMENT_ONLY", "model_sizes", "TrainFile", "load_train_file"]

# Sizes the data or the rig decide: the experiment's cameras and image size follow its [protocol]
# obs and its [rig]; ``copilot train`` takes them from the file's [model] or its flags.
DATA_KEYS = ("cameras", "image_hw")
# An experiment's [finetune] keys that copilot finetune has no use for: the experiment's held-out
# check of the final fine-tune (sim.experiment.jobs); copilot finetune validates with val_fraction
# and keeps the best weights with keep_best.
EXPERIMENT_ONLY = ("holdout_check", "holdout_fraction", "holdout_rule")
# The experiment's switch for TrainConfig.hold_end_reasons: left out when off, refused when on (the
# reasons it stands for are the experiment's episodes').
EXPERIMENT_HOLD_END = "hold_goal_end"


def _act_fields() -> list[str]:
    from policy.act import ActConfig

    return [f.name for f in dataclasses.fields(ActConfig) if f.name not in ("joints", "extra_dim")]


def model_sizes(table: Mapping[str, Any], where: str, *, data_keys: bool = True) -> dict[str, Any]:
    """Every ACT size, in ActConfig's order: the table's, and ActConfig's default for the rest.

    Args:
        where: the message prefix (``"exp.toml: [model] "``).
        data_keys: whether the table may name ``cameras`` and ``image_hw`` (False for the
            experiment, whose rig decides them); they are then left out of the result.

    Raises:
        ConfigError: an unknown key or a bad value, naming it.
    """
    from policy.act import ActConfig

    keys = [k for k in _act_fields() if data_keys or k not in DATA_KEYS]
    if not data_keys:
        for k in DATA_KEYS:
            if k in table:
                raise ConfigError(f"{where}{k}: set by the experiment ([protocol] obs and [rig] cameras, image_size)")
    cfg = typed_table(ActConfig, table, where, keys=keys, joints=1)
    return {k: getattr(cfg, k) for k in keys}


@dataclasses.dataclass(frozen=True)
class TrainFile:
    """A training's file, resolved: the ACT sizes and the training settings.

    Attributes:
        source: the file's path (for messages).
        sizes: every ACT size (:func:`model_sizes`).
        train: the ``[train]`` or ``[finetune]`` table's TrainConfig.
        text: the resolved file, written back as TOML (stored in the checkpoint).
    """

    source: str
    sizes: dict[str, Any]
    train: Any
    text: str


def load_train_file(path: str | None, sets: list[str], *, section: str, defaults: Mapping[str, Any] | None = None) -> TrainFile:
    """``copilot train --config FILE`` (``section="train"``) or ``copilot finetune --config FILE``
    (``"finetune"``): the file's ``[model]`` and that section, with the ``--set`` overrides.

    Sections other than model, train and finetune (an experiment file's protocol, rig ...) are
    not this command's and are not read. A key of the section that TrainConfig lacks is refused,
    but for an experiment's own (its held-out check: ``EXPERIMENT_ONLY``), which this command
    does not do and leaves out. ``path`` None: the defaults and the ``--set`` keys alone.
    """
    from policy.train import TrainConfig

    source = path or "--set"
    doc = apply_sets(read_toml(path) if path else {}, sets)
    for name in ("model", "train", "finetune"):
        if name in doc and not isinstance(doc[name], Mapping):
            raise ConfigError(f"{source}: {name}: must be a table [{name}]")
    sizes = model_sizes(doc.get("model", {}), f"{source}: [model] ")
    table = doc.get(section, {})
    # The experiment's hold_goal_end names its own episodes' end reasons (a rollout's clip that
    # closes at shutdown ended at the goal); copilot finetune takes them as hold_end_reasons.
    if table.get(EXPERIMENT_HOLD_END) is True and "hold_end_reasons" not in table:
        raise ConfigError(
            f"{source}: [{section}] {EXPERIMENT_HOLD_END}: the experiment's; for copilot finetune set "
            f'hold_end_reasons (the end reasons whose last action is held, e.g. ["goal reached"])'
        )
    own = {k: v for k, v in table.items() if k not in EXPERIMENT_ONLY and k != EXPERIMENT_HOLD_END}
    train = typed_table(TrainConfig, dict(defaults or {}) | own, f"{source}: [{section}] ")
    # A fine-tune's model is its policy's: the file's [model] is checked, not used, nor written back.
    resolved = ({"model": sizes} if section == "train" else {}) | {section: dataclasses.asdict(train)}
    text = to_toml(resolved, header=f"copilot {section}: every setting of this training" + (f", from {path}" if path else ""))
    return TrainFile(source=source, sizes=sizes, train=train, text=text)
