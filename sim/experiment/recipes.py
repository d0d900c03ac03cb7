"""The fine-tune recipe study (:func:`run_recipe_study`): one base policy, one set of clips, each recipe."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from copilot.errors import ConfigError
from copilot.jsonio import write_json
from sim.experiment.config import ExperimentConfig, TrainSettings
from sim.experiment.jobs import _Jobs, finetune_job, train_from_scratch
from sim.experiment.protocol import (
    CHECKPOINT_SUFFIX,
    _collect_demos,
    _copilot,
    _evaluate,
    _plain,
    _scores,
    provenance,
    refuse_old_recordings,
)
from sim.experiment.rig import Rig
from sim.progress import Progress

__all__ = ["run_recipe_study", "recipe_settings", "RECIPES", "FROZEN_RECIPE"]

# Each recipe names every setting it is made of (``recipe_settings`` applies them all): a recipe
# that named only its clip share once inherited the command line's held-out check, which is on
# since the recipe was frozen, so "fixed" ran as "fixed+holdout" (development seed 100, session 11).
_PLAIN = {"hold_goal_end": False}
RECIPES: dict[str, dict[str, Any]] = {
    "fixed": {"clip_share_mode": "fixed", "holdout_check": False, "holdout_rule": "pooled", **_PLAIN},
    "proportional": {"clip_share_mode": "proportional", "holdout_check": False, "holdout_rule": "pooled", **_PLAIN},
    "loss_weight": {"clip_share_mode": "loss_weight", "holdout_check": False, "holdout_rule": "pooled", **_PLAIN},
    "fixed+holdout": {"clip_share_mode": "fixed", "holdout_check": True, "holdout_rule": "pooled", **_PLAIN},
    "proportional+holdout": {"clip_share_mode": "proportional", "holdout_check": True, "holdout_rule": "pooled", **_PLAIN},
    # Added after the evaluation runs had begun, for the development seeds only: the evaluation
    # runs' fine-tunes that came out below their base policy passed the pooled check.
    "fixed+holdout-each": {"clip_share_mode": "fixed", "holdout_check": True, "holdout_rule": "each", **_PLAIN},
    # Issue 33: the frozen recipe with the goal's last action held past the end of the demos and
    # clips that finished the task (TrainSettings.hold_goal_end).
    "fixed+holdout+hold-end": {
        "clip_share_mode": "fixed",
        "holdout_check": True,
        "holdout_rule": "pooled",
        "hold_goal_end": True,
    },
}

# The recipe the evaluation runs use, chosen on the development seeds 100-102 by the rule written
# down before the last of them was seen (docs/experiment.md, "Fine-tune recipes"): the highest mean
# success over the three seeds (96.0 %, tied with proportional+holdout). ``copilot experiment``
# fine-tunes with it unless --clip-share-mode or --[no-]holdout-check say otherwise.
FROZEN_RECIPE = "fixed+holdout"


def recipe_settings(train: TrainSettings, name: str) -> TrainSettings:
    """``train`` with every setting of recipe ``name``: whatever ``train`` said of the clip share
    and the held-out check, the recipe decides all of it (the rest, steps and sizes, stays)."""
    if name not in RECIPES:
        raise ConfigError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")
    return replace(train, **RECIPES[name])


def run_recipe_study(
    cfg: ExperimentConfig,
    recipes: Sequence[str] = tuple(RECIPES),
    *,
    progress: bool = True,
    reuse: bool = False,
    source: str = "",
) -> dict[str, Any]:
    """Compare fine-tune recipes on the same clips (meant for development seeds only).

    The warm-up demos, the base policy and the copilot rollouts (Algorithm 1 with one fine-tune
    at the end, K = 0: the rollouts run the base policy, so their clips do not depend on the
    recipe) are made once; each recipe then fine-tunes the base policy on them, and the base
    policy and every recipe's deployed policy are evaluated on the same ``rollouts`` seeds.
    Writes ``<out>/recipes.json`` and returns what it holds.

    ``reuse``: ``out`` holds a finished study of the same task, seed and protocol; its demos,
    clips, base policy and base evaluation are kept, only ``recipes`` are fine-tuned and
    evaluated (each a fine-tune of the same base policy on the same clips, as the study's own),
    and merged into its ``recipes.json``, with what was added when in ``"recipes_added"``.

    ``recipes.json`` carries the study's resolved file (``experiment_file``; ``source``: the file
    it was resolved from), which ``copilot experiment recipes recipes.json --rerun`` runs again.
    """
    from sim.experiment.files import resolved_text

    if cfg.finetune_every:
        raise ConfigError("the recipe study compares final fine-tunes: it needs finetune_every = 0")
    unknown = [r for r in recipes if r not in RECIPES]
    if unknown:
        raise ConfigError(f"unknown recipe(s) {', '.join(unknown)}; known: {', '.join(RECIPES)}")
    out = Path(cfg.out)
    data, ckpt = out / "data", out / "checkpoints"
    prior = _prior_study(cfg) if reuse else None
    if prior is not None:
        return _add_recipes(cfg, prior, recipes, progress, resolved_text(cfg, source=source, recipes=recipes))
    refuse_old_recordings(out)
    ckpt.mkdir(parents=True, exist_ok=True)
    rig = Rig(cfg.task, cfg.rig)
    sizes = cfg.policy_sizes()
    log: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    jobs = _Jobs(cfg.workers)
    try:
        with Progress(progress) as bar:
            bar.add("warmup", "warm-up demos", cfg.warmup)
            bar.add("base", "train base policy", 1)
            bar.add("copilot", "copilot rollouts", cfg.added)
            bar.add("finetune", "fine-tune recipes", len(recipes))
            bar.add("eval", f"evaluate base + {len(recipes)} recipes", (1 + len(recipes)) * cfg.rollouts)
            bar.start("warmup")
            _collect_demos(rig, cfg, cfg.warmup, 0, data / "demos" / "warmup", bar, "warmup", log)
            bar.done("warmup")
            bar.start("base")
            base = train_from_scratch(jobs, [data / "demos" / "warmup"], ckpt / f"base{CHECKPOINT_SUFFIX}", cfg, sizes).result()
            bar.done("base", f"loss {base['train_loss']:.3f}")
            copilot_res, _ = _copilot(rig, cfg, base["path"], data, ckpt, jobs, bar, log, final_finetune=False)
            fts = _finetune_recipes(cfg, recipes, base["path"], jobs, bar)
            bar.start("eval")
            evals = _evaluate(cfg, {"base_warmup": base["path"]} | {n: fts[n]["deployed"] for n in recipes}, jobs, bar)
            bar.done("eval")
    except BaseException:
        jobs.abort()  # a signal or a failure: do not wait for a job that is running
        raise
    finally:
        jobs.close()
    result = {
        **_study_identity(cfg),
        **provenance(),
        "clips": sum(len(r.files) for r in copilot_res),
        "corrected": sum(1 for r in copilot_res if r.files),
        "copilot_rollouts": len(copilot_res),
        "base_warmup": _scores(evals["base_warmup"]),
        "recipes": {n: _recipe_scores(evals[n], fts[n]) for n in recipes},
        "seconds": round(time.perf_counter() - t_start, 1),
        "experiment_file": resolved_text(cfg, source=source, recipes=recipes),
    }
    write_json(out / "recipes.json", _plain(result))
    return result


def _study_identity(cfg: ExperimentConfig) -> dict[str, Any]:
    """What a study's ``recipes.json`` records of the protocol, and ``--reuse`` must find the same."""
    return {
        "task": cfg.task,
        "seed": cfg.seed,
        "rollouts": cfg.rollouts,
        "warmup": cfg.warmup,
        "added": cfg.added,
        "operator": cfg.rig.operator,
    }


def _study_base(out: Path) -> Path | None:
    """A finished study's base checkpoint: ``base.safetensors``, or ``base.pt`` in a study made
    before the experiment's checkpoints took the suffix `copilot train` gives them."""
    for name in (f"base{CHECKPOINT_SUFFIX}", "base.pt"):
        if (out / "checkpoints" / name).is_file():
            return out / "checkpoints" / name
    return None


def _prior_study(cfg: ExperimentConfig) -> dict[str, Any]:
    """The finished study in ``cfg.out`` that ``cfg`` describes (a ConfigError says what differs)."""
    out = Path(cfg.out)
    path = out / "recipes.json"
    if not path.is_file() or _study_base(out) is None or not (out / "data").is_dir():
        raise ConfigError(
            f"--reuse: {out} holds no finished recipe study (recipes.json, checkpoints/base{CHECKPOINT_SUFFIX} and data/)"
        )
    prior: dict[str, Any] = json.loads(path.read_text())
    want = _study_identity(cfg)
    differ = [f"{k} {prior.get(k)!r} there, {v!r} here" for k, v in want.items() if prior.get(k) != v]
    if differ:
        raise ConfigError(f"--reuse: the study in {out} differs: {'; '.join(differ)}")
    return prior


def _add_recipes(
    cfg: ExperimentConfig, prior: dict[str, Any], recipes: Sequence[str], progress: bool, resolved: str
) -> dict[str, Any]:
    """Fine-tune and evaluate ``recipes`` on a finished study's clips; merge them into it."""
    out = Path(cfg.out)
    base = str(_study_base(out))
    t_start = time.perf_counter()
    jobs = _Jobs(cfg.workers)
    try:
        with Progress(progress) as bar:
            bar.add("finetune", "fine-tune recipes", len(recipes))
            bar.add("eval", f"evaluate {len(recipes)} recipes", len(recipes) * cfg.rollouts)
            fts = _finetune_recipes(cfg, recipes, base, jobs, bar)
            bar.start("eval")
            evals = _evaluate(cfg, {n: fts[n]["deployed"] for n in recipes}, jobs, bar)
            bar.done("eval")
    except BaseException:
        jobs.abort()
        raise
    finally:
        jobs.close()
    seconds = round(time.perf_counter() - t_start, 1)
    result = prior | {
        "recipes": prior["recipes"] | {n: _recipe_scores(evals[n], fts[n]) for n in recipes},
        "recipes_added": [
            *prior.get("recipes_added", []),
            {"recipes": list(recipes), **provenance(), "seconds": seconds, "experiment_file": resolved},
        ],
    }
    write_json(out / "recipes.json", _plain(result))
    return result


def _finetune_recipes(
    cfg: ExperimentConfig, recipes: Sequence[str], base: str, jobs: _Jobs, bar: Progress
) -> dict[str, dict[str, Any]]:
    """Each recipe's fine-tune of ``base`` on the study's clips, in the worker processes."""
    out = Path(cfg.out)
    bar.start("finetune")
    futures = {
        n: jobs.submit(
            _recipe_job,
            replace(cfg, train=recipe_settings(cfg.train, n)),
            str(out / "data"),
            str(out / "checkpoints" / f"copilot-{n}{CHECKPOINT_SUFFIX}"),
            base,
        )
        for n in recipes
    }
    fts = {}
    for name, f in futures.items():
        fts[name] = f.result()
        bar.advance("finetune", info=f"{name}: {fts[name]['verdict']}")
    bar.done("finetune")
    return fts


def _recipe_scores(evals: list[Any], ft: dict[str, Any]) -> dict[str, Any]:
    return _scores(evals) | {k: ft.get(k) for k in ("verdict", "val_loss", "val_loss_before", "val_parts", "val_parts_before")}


def _recipe_job(cfg: ExperimentConfig, data: str, out: str, start: str) -> dict[str, Any]:
    """One recipe's fine-tune, in a worker process (it runs the training inline)."""
    return finetune_job(cfg, Path(data), Path(data) / "clips", Path(out), start, 1, _Jobs(1))
