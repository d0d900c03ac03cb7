"""The results as the paper's Tables I and III."""

from __future__ import annotations

from typing import Any

__all__ = ["format_tables"]


def format_tables(results: dict[str, Any]) -> str:
    """The results in the layout of the paper's Table I (success, %) and Table III (collection time, s)."""
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    t1 = Table(title=f"Success rate (%), {results['rollouts']} rollouts per policy")
    t1.add_column("Task")
    t1.add_column("Num of Traj")
    for head in ("Base S1", "Base S2", "Base Total", "Proposed S1", "Proposed S2", "Proposed Total"):
        t1.add_column(head, justify="right")
    w, a = results.get("warmup", "?"), results.get("added", "?")
    b0, b1, c = results["base_warmup"], results["base_full"], results["copilot"]
    t1.add_row(results["task"], f"{w} (warmup)", *(f"{b0[k]:.0f}" for k in ("stage1", "stage2", "total")), "--", "--", "--")
    total = w + a if isinstance(w, int) and isinstance(a, int) else "?"
    t1.add_row(
        "",
        f"{total}",
        *(f"{b1[k]:.0f}" for k in ("stage1", "stage2", "total")),
        *(f"{c[k]:.0f}" for k in ("stage1", "stage2", "total")),
    )
    t3 = Table(title="Data collection time (s)")
    for head in ("Task", "Added", "Base", "Prop."):
        t3.add_column(head, justify="right" if head != "Task" else "left")
    cs = results["collection_s"]
    t3.add_row(results["task"], f"{a}", f"{cs['base_full']:.1f}", f"{cs['copilot']:.1f}")
    buf = StringIO()
    console = Console(file=buf, width=120, force_terminal=False, color_system=None)
    console.print(t1)
    console.print(t3)
    return buf.getvalue()
