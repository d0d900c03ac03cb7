"""``copilot experiment report DIR``: the experiment's results aggregated over seeds.

Every ``results.json`` under DIR (what :func:`sim.experiment.run_experiment` writes; the layout
``results/<task>/seed<k>/results.json`` is usual, the search is recursive) is one seed of one task.
Runs are grouped by task and observation (image runs are keyed ``<task>-image``) and printed in the
layout of the paper's Table I (success of base(warm-up), base(warm-up + added) and copilot per stage,
mean over seeds with a 95 % interval) and Table III (operator collection time, mean over seeds, and
the copilot / base ratio), plus the paired difference copilot minus base(warm-up + added).

Two intervals are implemented (:func:`wilson_interval`, :func:`bootstrap_interval`):

- ``bootstrap`` (the default): a two-level percentile bootstrap. Each resample draws the seeds with
  replacement and then, within each drawn seed, its rollouts as Bernoulli draws from that seed's
  measured rate; the statistic is the mean over seeds of the rates. It carries both the
  seed-to-seed variance (training, demos and operator differ by seed) and the rollout noise.
  10 000 resamples from a fixed RNG seed, so the output is deterministic.
- ``wilson``: the Wilson score interval of the successes pooled over all seeds' rollouts
  (n = rollouts x seeds). It treats every rollout as independent, so it ignores the variance between
  seeds and is narrower when seeds disagree; it stays informative at 0 % and 100 %, where the
  percentile bootstrap of a seed set that is 100 % everywhere collapses to a zero-width interval.

The paired comparison always uses the bootstrap (seeds resampled together for both policies).
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from copilot.errors import ConfigError, DatasetError

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "CONFIDENCE",
    "INTERVALS",
    "POLICIES",
    "STAGES",
    "Interval",
    "Loaded",
    "SeedRun",
    "TaskGroup",
    "bootstrap_draws",
    "bootstrap_interval",
    "build_report",
    "find_results",
    "format_report",
    "group_runs",
    "load_results",
    "load_run",
    "plot_report",
    "policy_labels",
    "report_command",
    "wilson_interval",
]

POLICIES: tuple[str, ...] = ("base_warmup", "base_full", "copilot")
STAGES: tuple[str, ...] = ("stage1", "stage2", "total")
INTERVALS: tuple[str, ...] = ("bootstrap", "wilson")
CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 14  # fixed: the same files give the same intervals on every run
_TASK_ORDER = ("can", "square", "cubes", "hanoi")  # the paper's order; others follow by name


# ------------------------------------------------------------------------------------ the data
@dataclass(frozen=True)
class SeedRun:
    """One ``results.json``: one seed of one task.

    ``successes[policy][stage]`` counts the successful evaluation rollouts (a whole number out of
    ``rollouts``), recovered from the file's percentages, which are rounded to 0.1 %.
    ``collection_s`` is the operator's time [s] for the added demos (``base_full``) and for the
    copilot rollouts (``copilot``).
    """

    path: str
    task: str
    obs: str
    seed: int
    rollouts: int
    warmup: int
    added: int
    successes: Mapping[str, Mapping[str, int]]
    collection_s: Mapping[str, float]

    @property
    def key(self) -> str:
        """The report's name of the group this run belongs to: ``can``, ``can-image``, ..."""
        return self.task if self.obs == "state" else f"{self.task}-{self.obs}"

    def rate(self, policy: str, stage: str) -> float:
        """Success rate [%] of ``policy`` at ``stage``."""
        return 100.0 * self.successes[policy][stage] / self.rollouts


@dataclass(frozen=True)
class Interval:
    """A point estimate with a 95 % interval, all in percent (success) or percentage points (a difference)."""

    mean: float
    ci_lo: float
    ci_hi: float

    def to_dict(self) -> dict[str, float | None]:
        return {"mean": _num(self.mean), "ci_lo": _num(self.ci_lo), "ci_hi": _num(self.ci_hi)}


@dataclass(frozen=True)
class TaskGroup:
    """The seeds of one (task, observation), sorted by seed."""

    key: str
    task: str
    obs: str
    runs: tuple[SeedRun, ...]

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]


@dataclass(frozen=True)
class Loaded:
    """What :func:`load_results` found: the runs it read and, per skipped file, why it was skipped."""

    runs: tuple[SeedRun, ...]
    skipped: tuple[tuple[str, str], ...]


def find_results(root: str | Path) -> list[Path]:
    """Every ``results.json`` under ``root`` (recursively), sorted by path.

    Raises :class:`DatasetError` when ``root`` is not a directory or holds none.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    files = sorted(p for p in root.rglob("results.json") if p.is_file())
    if not files:
        raise DatasetError(f"{root}: no results.json under it (expected <task>/seed<k>/results.json)")
    return files


def _get(d: Any, dotted: str, path: Path) -> Any:
    cur = d
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise DatasetError(f"{path}: missing key {dotted!r}")
        cur = cur[part]
    return cur


def _number(d: Any, dotted: str, path: Path) -> float:
    v = _get(d, dotted, path)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DatasetError(f"{path}: key {dotted!r} is {v!r}, not a finite number")
    return float(v)


def _integer(d: Any, dotted: str, path: Path, minimum: int) -> int:
    v = _get(d, dotted, path)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise DatasetError(f"{path}: key {dotted!r} is {v!r}, not an integer >= {minimum}")
    return v


def load_run(path: str | Path) -> SeedRun:
    """Read one ``results.json``; :class:`DatasetError` names the file and the missing or bad key."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: cannot be read ({err})") from err
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: not a JSON object")
    task, obs = _get(raw, "task", path), _get(raw, "obs", path)
    if not isinstance(task, str) or not task or not isinstance(obs, str) or not obs:
        raise DatasetError(f"{path}: keys 'task' and 'obs' must be non-empty strings")
    rollouts = _integer(raw, "rollouts", path, 1)
    successes: dict[str, dict[str, int]] = {}
    for policy in POLICIES:
        successes[policy] = {}
        for stage in STAGES:
            key = f"{policy}.{stage}"
            pct = _number(raw, key, path)
            if not 0.0 <= pct <= 100.0:
                raise DatasetError(f"{path}: key {key!r} is {pct} %, outside 0..100")
            k = round(pct * rollouts / 100.0)
            # The file rounds to 0.1 %: anything further off is not a whole number of rollouts.
            if abs(pct * rollouts / 100.0 - k) > 0.05 * rollouts / 100.0 + 1e-6:
                raise DatasetError(f"{path}: key {key!r} is {pct} %, not a whole number of {rollouts} rollouts")
            successes[policy][stage] = int(k)
    collection = {name: _number(raw, f"collection_s.{name}", path) for name in ("base_full", "copilot")}
    if min(collection.values()) < 0:
        raise DatasetError(f"{path}: a collection time in 'collection_s' is negative")
    return SeedRun(
        path=str(path),
        task=task,
        obs=obs,
        seed=_integer(raw, "seed", path, 0),
        rollouts=rollouts,
        warmup=_integer(raw, "warmup", path, 0),
        added=_integer(raw, "added", path, 0),
        successes=successes,
        collection_s=collection,
    )


def load_results(root: str | Path, warn: Callable[[str], None] | None = None) -> Loaded:
    """Every readable run under ``root``; a damaged file is skipped and ``warn`` is told why.

    A second file for a (task, obs, seed) already read is skipped too (it would count a seed twice).
    Raises :class:`DatasetError` when no file is readable.
    """
    runs: list[SeedRun] = []
    skipped: list[tuple[str, str]] = []
    seen: dict[tuple[str, int], str] = {}
    for path in find_results(root):
        try:
            run = load_run(path)
        except DatasetError as err:
            reason = str(err)
        else:
            first = seen.get((run.key, run.seed))
            if first is None:
                seen[(run.key, run.seed)] = run.path
                runs.append(run)
                continue
            reason = f"{path}: {run.key} seed {run.seed} is already read from {first}"
        skipped.append((str(path), reason))
        if warn is not None:
            warn(f"skipped {reason}")
    if not runs:
        raise DatasetError(f"{root}: none of its {len(skipped)} results.json could be read")
    return Loaded(runs=tuple(runs), skipped=tuple(skipped))


def _task_order(key: tuple[str, str]) -> tuple[int, str, int, str]:
    task, obs = key
    rank = _TASK_ORDER.index(task) if task in _TASK_ORDER else len(_TASK_ORDER)
    return (rank, task, 0 if obs == "state" else 1, obs)


def group_runs(runs: Iterable[SeedRun]) -> list[TaskGroup]:
    """Runs grouped by (task, obs), in the paper's task order, each group sorted by seed."""
    groups: dict[tuple[str, str], list[SeedRun]] = {}
    for r in runs:
        groups.setdefault((r.task, r.obs), []).append(r)
    out = []
    for key in sorted(groups, key=_task_order):
        rs = tuple(sorted(groups[key], key=lambda r: r.seed))
        out.append(TaskGroup(key=rs[0].key, task=key[0], obs=key[1], runs=rs))
    return out


# ------------------------------------------------------------------------------- the intervals
def _z(confidence: float) -> float:
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of ``successes`` out of ``n`` Bernoulli trials, as rates in [0, 1]."""
    if n <= 0 or not 0 <= successes <= n:
        raise ConfigError(f"Wilson interval needs 0 <= successes <= n and n > 0, got {successes} of {n}")
    z = _z(confidence)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    # At 0 and n the bound is exactly 0 or 1; rounding must not move it past.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def bootstrap_draws(
    successes: Sequence[Sequence[int]],
    rollouts: Sequence[int],
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> list[np.ndarray]:
    """The two-level bootstrap distribution of the mean success rate over seeds [%].

    ``successes`` holds one sequence per policy (the successes of each seed, aligned with
    ``rollouts``); all policies share the seeds drawn in each resample, so the draws of two
    policies can be subtracted (a paired comparison). Each resample draws the seeds with
    replacement, then each drawn seed's rollouts as Bernoulli draws from its measured rate.
    Returns one array of ``resamples`` means per policy.
    """
    n = np.asarray(rollouts, dtype=np.int64)
    if n.ndim != 1 or len(n) == 0 or np.any(n <= 0):
        raise ConfigError("the bootstrap needs at least one seed with rollouts > 0")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(n), size=(resamples, len(n)))
    out = []
    for ks in successes:
        k = np.asarray(ks, dtype=np.int64)
        if k.shape != n.shape or np.any(k < 0) or np.any(k > n):
            raise ConfigError("the bootstrap needs 0 <= successes <= rollouts for every seed")
        drawn = rng.binomial(n[idx], k[idx] / n[idx])
        out.append(100.0 * (drawn / n[idx]).mean(axis=1))
    return out


def _percentile_ci(draws: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    tail = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(draws, [tail, 100.0 - tail])
    return float(lo), float(hi)


def bootstrap_interval(
    successes: Sequence[int],
    rollouts: Sequence[int],
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> Interval:
    """Mean success rate over seeds [%] and its two-level percentile bootstrap interval [%]."""
    mean = float(np.mean([100.0 * k / n for k, n in zip(successes, rollouts, strict=True)]))
    lo, hi = _percentile_ci(bootstrap_draws([successes], rollouts, resamples=resamples, seed=seed)[0], confidence)
    # Percentile bounds may sit a rounding error off the mean when every draw is the same.
    return Interval(mean, min(lo, mean), max(hi, mean))


def _interval(method: str, successes: Sequence[int], rollouts: Sequence[int]) -> Interval:
    if method == "bootstrap":
        return bootstrap_interval(successes, rollouts)
    mean = float(np.mean([100.0 * k / n for k, n in zip(successes, rollouts, strict=True)]))
    lo, hi = wilson_interval(int(sum(successes)), int(sum(rollouts)))
    return Interval(mean, 100.0 * lo, 100.0 * hi)


# ---------------------------------------------------------------------------------- the report
def _num(x: float | None) -> float | None:
    """A finite float for JSON, ``None`` otherwise (strict JSON never holds NaN or inf)."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def _uniform(values: Sequence[int]) -> int | None:
    return values[0] if len(set(values)) == 1 else None


def build_report(loaded: Loaded, interval: str = "bootstrap") -> dict[str, Any]:
    """The report as one JSON-ready object (see ``docs/experiment.md``, "The report")."""
    if interval not in INTERVALS:
        raise ConfigError(f"interval must be one of {', '.join(INTERVALS)}, got {interval!r}")
    tasks: dict[str, Any] = {}
    for g in group_runs(loaded.runs):
        n = [r.rollouts for r in g.runs]
        entry: dict[str, Any] = {
            "task": g.task,
            "obs": g.obs,
            "seeds": g.seeds,
            "rollouts": n,
            "warmup": _uniform([r.warmup for r in g.runs]),
            "added": _uniform([r.added for r in g.runs]),
        }
        for policy in POLICIES:
            stages = {s: _interval(interval, [r.successes[policy][s] for r in g.runs], n).to_dict() for s in STAGES}
            entry[policy] = dict(stages["total"]) | {
                "stages": stages,
                "per_seed": [r.rate(policy, "total") for r in g.runs],
            }
        diff_a, diff_b = bootstrap_draws(
            [[r.successes["copilot"]["total"] for r in g.runs], [r.successes["base_full"]["total"] for r in g.runs]], n
        )
        per_seed = [r.rate("copilot", "total") - r.rate("base_full", "total") for r in g.runs]
        d_mean = float(np.mean(per_seed))
        d_lo, d_hi = _percentile_ci(diff_a - diff_b)
        entry["copilot_minus_base_full"] = Interval(d_mean, min(d_lo, d_mean), max(d_hi, d_mean)).to_dict() | {
            "per_seed": per_seed,
            "seeds_won": sum(d > 0 for d in per_seed),
            "seeds_lost": sum(d < 0 for d in per_seed),
            "interval": "bootstrap",
        }
        base_t = [r.collection_s["base_full"] for r in g.runs]
        cop_t = [r.collection_s["copilot"] for r in g.runs]
        base_m, cop_m = float(np.mean(base_t)), float(np.mean(cop_t))
        entry["collection_s"] = {
            "base_full": base_m,
            "copilot": cop_m,
            "ratio": _num(cop_m / base_m) if base_m > 0 else None,
            "per_seed": {"base_full": base_t, "copilot": cop_t},
        }
        entry["files"] = [r.path for r in g.runs]
        tasks[g.key] = entry
    return {
        "interval": interval,
        "confidence": CONFIDENCE,
        "bootstrap": {"resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED},
        "tasks": tasks,
        "skipped": [{"path": p, "reason": why} for p, why in loaded.skipped],
    }


def _caption(interval: str) -> str:
    if interval == "bootstrap":
        return (
            f"Mean over seeds; [95 % interval]: two-level bootstrap (seeds resampled, then each seed's rollouts "
            f"as Bernoulli draws from its rate; {BOOTSTRAP_RESAMPLES} resamples, RNG seed {BOOTSTRAP_SEED}), "
            f"so it includes the seed-to-seed variance. A rate of 0 or 100 % on every seed gives a zero-width "
            f"interval: see --interval wilson."
        )
    return (
        "Mean over seeds; [95 % interval]: Wilson score interval of the successes pooled over all seeds' "
        "rollouts (n = rollouts x seeds); it ignores the variance between seeds."
    )


def _cell(d: Mapping[str, Any]) -> str:
    return f"{d['mean']:.1f}\n[{d['ci_lo']:.1f}, {d['ci_hi']:.1f}]"


def format_report(report: Mapping[str, Any], width: int = 140) -> str:
    """The report as text: Table I (success, %), Table III (collection time, s) and the paired difference."""
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    t1 = Table(title="Success rate (%) over seeds (paper's Table I)", caption=_caption(report["interval"]), show_lines=True)
    t1.add_column("Task")
    t1.add_column("Seeds", justify="right")
    t1.add_column("Num of Traj")
    for head in ("Base S1", "Base S2", "Base Total", "Proposed S1", "Proposed S2", "Proposed Total"):
        t1.add_column(head, justify="right")
    labels = policy_labels(list(report["tasks"].values()))
    t3 = Table(
        title="Data collection time (s), mean over seeds (paper's Table III)",
        min_width=72,
        caption="Prop./Base: mean copilot time over the mean time of the added demos.",
    )
    for head in ("Task", "Seeds", "Added", "Base", "Prop.", "Prop./Base"):
        t3.add_column(head, justify="left" if head == "Task" else "right")
    t4 = Table(
        title=f"Copilot minus {labels['base_full']}, Total success (percentage points)",
        min_width=72,
        caption="Paired over seeds; two-level bootstrap interval of the mean difference.",
    )
    for head in ("Task", "Seeds", "Mean", "95 % interval", "Per seed", "Seeds won / lost"):
        t4.add_column(head, justify="left" if head == "Task" else "right")
    for key, e in report["tasks"].items():
        seeds = f"{len(e['seeds'])}\n({', '.join(str(s) for s in e['seeds'])})"
        w, a = e["warmup"], e["added"]
        rollouts = sorted(set(e["rollouts"]))
        label = f"{key}\n{'/'.join(str(r) for r in rollouts)} rollouts"
        warm = f"{w} (warmup)" if w is not None else "mixed (warmup)"
        full = f"{w + a}" if w is not None and a is not None else "mixed"
        b0, b1, c = e["base_warmup"]["stages"], e["base_full"]["stages"], e["copilot"]["stages"]
        t1.add_row(label, seeds, warm, *(_cell(b0[s]) for s in STAGES), "--", "--", "--")
        t1.add_row("", "", full, *(_cell(b1[s]) for s in STAGES), *(_cell(c[s]) for s in STAGES))
        cs = e["collection_s"]
        ratio = f"{cs['ratio']:.2f}" if cs["ratio"] is not None else "--"
        t3.add_row(
            key,
            str(len(e["seeds"])),
            str(a) if a is not None else "mixed",
            f"{cs['base_full']:.1f}",
            f"{cs['copilot']:.1f}",
            ratio,
        )
        d = e["copilot_minus_base_full"]
        t4.add_row(
            key,
            str(len(e["seeds"])),
            f"{d['mean']:+.1f}",
            f"[{d['ci_lo']:+.1f}, {d['ci_hi']:+.1f}]",
            ", ".join(f"{x:+.0f}" for x in d["per_seed"]),
            f"{d['seeds_won']} / {d['seeds_lost']}",
        )
    buf = StringIO()
    console = Console(file=buf, width=width, force_terminal=False, color_system=None)
    for t in (t1, t3, t4):
        console.print(t)
    return buf.getvalue()


def policy_labels(tasks: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    """The paper's names, base(20) and base(40), where every task ran the same protocol."""
    warm = {t["warmup"] for t in tasks}
    full = {t["warmup"] + t["added"] if t["warmup"] is not None and t["added"] is not None else None for t in tasks}
    w = warm.pop() if len(warm) == 1 else None
    f = full.pop() if len(full) == 1 else None
    return {
        "base_warmup": f"base({w})" if w is not None else "base(warm-up)",
        "base_full": f"base({f})" if f is not None else "base(all)",
        "copilot": "copilot",
    }


def plot_report(report: Mapping[str, Any], path: str | Path) -> Path:
    """The figure: Total success per method per task with its interval (left), operator time per task (right).

    Needs matplotlib (the ``[plot]`` extra); raises :class:`ConfigError` naming the extra without it.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ConfigError("--png needs matplotlib: pip install 'copilot[plot]'") from exc
    keys = list(report["tasks"])
    tasks = [report["tasks"][k] for k in keys]
    labels = policy_labels(tasks)
    x = np.arange(len(keys), dtype=float)
    fig, (left, right) = plt.subplots(1, 2, figsize=(max(9.0, 2.6 * len(keys) + 4.0), 4.2))
    width = 0.26
    colours = {"base_warmup": "tab:gray", "base_full": "tab:blue", "copilot": "tab:green"}
    for i, policy in enumerate(POLICIES):
        means = np.array([t[policy]["mean"] for t in tasks])
        err = np.array(
            [[m - t[policy]["ci_lo"] for t, m in zip(tasks, means)], [t[policy]["ci_hi"] - m for t, m in zip(tasks, means)]]
        )
        left.bar(
            x + (i - 1) * width,
            means,
            width,
            yerr=np.clip(err, 0.0, None),
            capsize=3,
            color=colours[policy],
            label=labels[policy],
        )
        for xi, t in zip(x, tasks):  # each seed's rate, so the spread between seeds shows
            left.plot(
                np.full(len(t[policy]["per_seed"]), xi + (i - 0.7) * width),
                t[policy]["per_seed"],
                "o",
                markerfacecolor="white",
                markeredgecolor="black",
                markersize=3.5,
                linestyle="none",
            )
    left.set_xticks(x, [f"{k}\n({len(t['seeds'])} seed{'s' if len(t['seeds']) != 1 else ''})" for k, t in zip(keys, tasks)])
    left.set_ylim(0, 120)
    left.set_yticks(range(0, 101, 20))
    left.set_ylabel("success, Total [%]")
    left.set_title(f"Success, mean over seeds (dots: seeds), 95 % {report['interval']} interval", fontsize=10)
    left.legend(fontsize=8, loc="upper center", ncol=3)
    w2 = 0.38
    base = np.array([t["collection_s"]["base_full"] for t in tasks])
    cop = np.array([t["collection_s"]["copilot"] for t in tasks])
    right.bar(x - w2 / 2, base, w2, color=colours["base_full"], label=f"added demos ({labels['base_full']})")
    right.bar(x + w2 / 2, cop, w2, color=colours["copilot"], label="copilot rollouts")
    for xi, t, c in zip(x, tasks, cop):
        r = t["collection_s"]["ratio"]
        if r is not None:
            right.annotate(f"{r:.2f}x", (xi + w2 / 2, c), ha="center", va="bottom", fontsize=8)
    right.set_xticks(x, keys)
    right.set_ylabel("operator time, mean over seeds [s]")
    right.set_title("Operator collection time", fontsize=10)
    right.set_ylim(0, 1.25 * max(float(np.max(base, initial=0.0)), float(np.max(cop, initial=0.0)), 1.0))
    right.legend(fontsize=8, loc="upper center", ncol=2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------- the CLI
def report_command(
    root: str | Path,
    *,
    as_json: bool = False,
    png: str | Path | None = None,
    interval: str = "bootstrap",
    readme: str | Path | None = None,
) -> int:
    """``copilot experiment report``: print the tables (or the JSON), optionally draw the figure and
    rewrite the README's generated section (:mod:`sim.report_readme`)."""
    loaded = load_results(root, warn=lambda s: print(f"copilot: warning: {s}", file=sys.stderr))
    report = build_report(loaded, interval)
    if png is not None:
        written = plot_report(report, png)
        print(f"wrote {written}", file=sys.stderr)
    if readme is not None:
        from sim.report_readme import write_section

        print(f"wrote {write_section(readme, report, png)}", file=sys.stderr)
    if as_json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(format_report(report), end="")
    return 0
