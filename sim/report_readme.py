"""The experiment report as the README's section: Markdown tables and a plain verdict per task.

``copilot experiment report results/ --readme README.md [--png docs/report.png]`` replaces what lies
between the two marker lines of the README (:data:`BEGIN`, :data:`END`) with :func:`format_markdown`
of the report, so the README says what the committed results say and nothing else. The verdict per
task is read off the paired difference copilot - base(warm-up + added) and its interval: a win or a
loss only where the interval excludes zero, "no clear difference" otherwise.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from copilot.errors import ConfigError
from sim.report import POLICIES, policy_labels

__all__ = ["BEGIN", "END", "format_markdown", "update_readme", "verdict", "write_section"]

BEGIN = "<!-- experiment-report:begin -->"
END = "<!-- experiment-report:end -->"


def _rate(d: Mapping[str, Any]) -> str:
    return f"{d['mean']:.1f} [{d['ci_lo']:.1f}, {d['ci_hi']:.1f}]"


def verdict(entry: Mapping[str, Any], base_label: str) -> str:
    """One plain sentence for a task: who is ahead, by how much, and whether the interval says so."""
    d = entry["copilot_minus_base_full"]
    n = len(entry["seeds"])
    seeds = f"{n} seed{'s' if n != 1 else ''}"
    span = f"{d['mean']:+.1f} points, 95 % interval [{d['ci_lo']:+.1f}, {d['ci_hi']:+.1f}], {seeds}"
    if all(entry[k]["mean"] == 0 for k in POLICIES):
        # Level at zero is not "no clear difference": nothing was learnt that could differ.
        return f"no policy completes the task in any rollout ({seeds}), so it says nothing about copilot against {base_label}"
    if d["ci_lo"] > 0:
        return f"copilot beats {base_label} ({span})"
    if d["ci_hi"] < 0:
        return f"copilot loses to {base_label} ({span})"
    if d["mean"] == 0:
        return f"no clear difference: copilot is level with {base_label} ({span}), an interval that includes zero"
    ahead = "ahead of" if d["mean"] > 0 else "behind"
    return f"no clear difference: copilot is {ahead} {base_label} ({span}), an interval that includes zero"


def format_markdown(report: Mapping[str, Any], figure: str | None = None) -> str:
    """The README section: success (Table I, totals), operator time (Table III) and the verdicts."""
    tasks = report["tasks"]
    if not tasks:
        return "No results yet.\n"
    labels = policy_labels(list(tasks.values()))
    b0, b1 = labels["base_warmup"], labels["base_full"]
    kind = "two-level bootstrap over seeds and rollouts" if report["interval"] == "bootstrap" else "Wilson, pooled"
    out = [
        f"Total success (%), mean over seeds [95 % interval, {kind}]:",
        "",
        f"| task | seeds | {b0} | {b1} | copilot | copilot - {b1} (points) |",
        "|---|---|---|---|---|---|",
    ]
    for key, e in tasks.items():
        d = e["copilot_minus_base_full"]
        out.append(
            f"| {key} | {', '.join(str(s) for s in e['seeds'])} | {_rate(e['base_warmup'])} | {_rate(e['base_full'])} "
            f"| {_rate(e['copilot'])} | {d['mean']:+.1f} [{d['ci_lo']:+.1f}, {d['ci_hi']:+.1f}] |"
        )
    if report["interval"] == "bootstrap" and any(e[k]["ci_lo"] == e[k]["ci_hi"] for e in tasks.values() for k in POLICIES):
        out += [
            "",
            "A rate of 0 % (or 100 %) in every rollout of every seed has a zero-width bootstrap interval; "
            "`--interval wilson` gives the binomial interval it still has.",
        ]
    out += [
        "",
        "Operator time (s), mean over seeds:",
        "",
        f"| task | added demos ({b1}) | copilot takeovers | copilot / added |",
        "|---|---|---|---|",
    ]
    for key, e in tasks.items():
        cs = e["collection_s"]
        ratio = f"{cs['ratio']:.2f}" if cs["ratio"] is not None else "--"
        out.append(f"| {key} | {cs['base_full']:.1f} | {cs['copilot']:.1f} | {ratio} |")
    out += ["", "Per task, from the paired difference:", ""]
    out += [f"- **{key}**: {verdict(e, b1)}." for key, e in tasks.items()]
    if figure is not None:
        out += ["", f"![Success per policy and task, and operator time per task]({figure})"]
    return "\n".join(out) + "\n"


def update_readme(path: str | Path, markdown: str) -> Path:
    """Replace what lies between the README's marker lines with ``markdown``; the rest is kept byte for byte.

    Raises:
        ConfigError: the file is missing, or lacks exactly one of each marker in order.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--readme {path}: {exc.strerror or exc}") from exc
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ConfigError(f"--readme {path}: needs one line {BEGIN!r} and, after it, one line {END!r}")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    stamp = "<!-- generated by `copilot experiment report`: edit the results, not this section -->"
    path.write_text(f"{head}{BEGIN}\n{stamp}\n{markdown}{END}{tail}", encoding="utf-8")
    return path


def write_section(readme: str | Path, report: Mapping[str, Any], png: str | Path | None = None) -> Path:
    """Rewrite ``readme``'s section from ``report``, linking the figure ``png`` (if drawn) relative to it."""
    figure = None if png is None else Path(os.path.relpath(Path(png).resolve(), Path(readme).resolve().parent)).as_posix()
    return update_readme(readme, format_markdown(report, figure))
