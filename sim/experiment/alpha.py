"""The alpha study (:func:`run_alpha_study`): alignment over the Hanoi pole at alpha 2.0 and 0.5."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from copilot.errors import ConfigError
from copilot.jsonio import write_json
from copilot.messages import OperatorAction
from sim.experiment.config import FloatArray, RigConfig, episode_seed
from sim.experiment.episodes import _Episode
from sim.experiment.rig import Rig
from sim.progress import Progress
from sim.tasks import make_task
from sim.tasks.base import Plan, Waypoint

__all__ = ["AlphaConfig", "run_alpha_study", "alignment_phase"]


@dataclass(frozen=True, kw_only=True)
class AlphaConfig:
    """The alpha study.

    Attributes:
        alphas: the scales compared [-].
        trials: runs per alpha; trial ``i`` uses the same hand-noise seed at every alpha.
        seed: the study's seed.
        distance: how far to the side of the pole the fingertips start [m] (at alpha 0.5 the hand
            moves twice that: the leader's workspace bounds it).
        above: the target: this far above the pole's top [m].
        window_s: length of the alignment phase measured after the first zero crossing [s].
        horizon_s: longest run [s].
        rig: the rig (its hand model is the one compared).
        out: output directory.
    """

    alphas: tuple[float, ...] = (2.0, 0.5)
    trials: int = 5
    seed: int = 0
    distance: float = 0.08
    above: float = 0.03
    window_s: float = 3.0
    horizon_s: float = 12.0
    rig: RigConfig = field(default_factory=RigConfig)
    out: str = "runs/alpha"

    def __post_init__(self) -> None:
        if not self.alphas or not all(a > 0 for a in self.alphas):
            raise ConfigError(f"alphas: must be scales > 0, got {self.alphas!r}")
        if self.trials < 1:
            raise ConfigError(f"trials: must be >= 1, got {self.trials}")
        for name in ("distance", "above", "window_s", "horizon_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)!r}")


def alignment_phase(t: FloatArray, lateral: FloatArray, smooth_s: float = 0.1) -> int:
    """Index where the alignment phase starts: the first zero crossing of the lateral velocity
    after the hand has started moving (the arrival, or the first overshoot's turning point).

    The position is first averaged over ``smooth_s`` [s] (about one period of hand tremor), so that
    the tremor does not make crossings of its own. Returns len(t) when the velocity never changes sign.
    """
    n = max(1, int(round(smooth_s / max(float(np.median(np.diff(t))), 1e-9)))) if len(t) > 1 else 1
    kernel = np.ones(n) / n
    padded = np.concatenate([np.full(n, lateral[0]), lateral, np.full(n, lateral[-1])])
    smooth = np.convolve(padded, kernel, mode="same")[n:-n]
    v = np.gradient(smooth, t)
    moving = np.flatnonzero(np.abs(v) > 0.2 * np.max(np.abs(v)))
    if moving.size == 0:
        return len(t)
    first = int(moving[0])
    s = np.sign(v[first])
    after = np.flatnonzero(np.sign(v[first:]) == -s)
    return first + int(after[0]) if after.size else len(t)


async def _align_trial(rig: Rig, cfg: AlphaConfig, alpha: float, seed: int) -> dict[str, Any]:
    """One approach to the pole at a fixed alpha; returns the TCP trace and the target."""
    target: dict[str, FloatArray] = {}

    def planner(data: mujoco.MjData) -> Plan:
        return Plan(
            key="align", index=0, stage=1, waypoints=(Waypoint(target=target["p"], alpha=alpha, tol=1e-6, label="align"),)
        )

    ep = _Episode(rig, seed, policy=None, root=None, planner=planner)
    await ep.setup()
    task = ep.task
    data = ep.follower.data
    t_pos = task.pos(data, "tower")
    target["p"] = np.array([t_pos[0], t_pos[1], task.pole_top + cfg.above])  # type: ignore[attr-defined]
    trace: list[tuple[float, float, float, float]] = []

    def logic(t: float) -> None:
        if not ep.operator.driving:
            ep.operator.engage()
            ep.controller.send(OperatorAction.RESUME, origin="operator")
        p = task.tcp(data)
        trace.append((t, float(p[0]), float(p[1]), float(p[2])))

    ep.logic = logic
    await ep.run(cfg.horizon_s)
    await ep.finish()
    a = np.array(trace)
    return {"t": a[:, 0], "x": a[:, 1], "y": a[:, 2], "z": a[:, 3], "target": target["p"]}


def run_alpha_study(
    cfg: AlphaConfig, *, progress: bool = True, echo: Callable[[str], None] | None = None, source: str = ""
) -> dict[str, Any]:
    """Alignment to the Hanoi pole under each alpha; writes ``alpha.json`` (with the resolved
    file of the study, ``experiment_file``; ``source``: the file it came from) and ``alpha.png``."""
    from sim.experiment.files import alpha_resolved_text

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[float, list[dict[str, Any]]] = {a: [] for a in cfg.alphas}
    with Progress(progress) as bar:
        bar.add("alpha", "alpha study", cfg.trials * len(cfg.alphas))
        for i in range(cfg.trials):
            seed = episode_seed(cfg.seed, "alpha", i)
            tower = make_task("hanoi").sample(np.random.default_rng(seed))["tower"]
            # The fingertips start to the side of the pole (the randomised tower decides where).
            hanoi = make_task("hanoi").config  # type: ignore[attr-defined]
            height = 2 * hanoi.base_half + hanoi.pole_height + cfg.above
            for alpha in cfg.alphas:
                rig = Rig("hanoi", replace(cfg.rig, start_tcp=(tower.x, tower.y + cfg.distance, height)))
                tr = asyncio.run(_align_trial(rig, cfg, alpha, seed))
                runs[alpha].append(tr)
                bar.advance("alpha", info=f"alpha {alpha}")
    summary: dict[str, Any] = {
        "alphas": list(cfg.alphas),
        "trials": cfg.trials,
        "seed": cfg.seed,
        "window_s": cfg.window_s,
        "per_alpha": {},
        "experiment_file": alpha_resolved_text(cfg, source=source),
    }
    for alpha, trs in runs.items():
        lat, fwd, arrive = [], [], []
        for tr in trs:
            k = alignment_phase(tr["t"], tr["y"])
            if k >= len(tr["t"]):
                continue
            w = (tr["t"] >= tr["t"][k]) & (tr["t"] <= tr["t"][k] + cfg.window_s)
            lat.append(float(np.sqrt(np.mean((tr["y"][w] - tr["target"][1]) ** 2))))
            fwd.append(float(np.sqrt(np.mean((tr["x"][w] - tr["target"][0]) ** 2))))
            arrive.append(float(tr["t"][k]))
            tr["phase_start"] = float(tr["t"][k])
        summary["per_alpha"][str(alpha)] = {
            "lateral_rms_mm": round(1000 * float(np.mean(lat)), 2) if lat else None,
            "forward_rms_mm": round(1000 * float(np.mean(fwd)), 2) if fwd else None,
            "lateral_rms_mm_trials": [round(1000 * v, 2) for v in lat],
            "forward_rms_mm_trials": [round(1000 * v, 2) for v in fwd],
            "alignment_starts_s": [round(v, 2) for v in arrive],
        }
    write_json(out / "alpha.json", summary)
    _plot_alpha(runs, cfg, out / "alpha.png")
    if echo is not None:
        lines = [f"alpha study, {cfg.trials} trials, alignment window {cfg.window_s:.1f} s after the first zero crossing"]
        for a, s in summary["per_alpha"].items():
            lines.append(f"  alpha {a}: lateral RMS {s['lateral_rms_mm']} mm, forward RMS {s['forward_rms_mm']} mm")
        echo("\n".join(lines))
    return summary


def _plot_alpha(runs: dict[float, list[dict[str, Any]]], cfg: AlphaConfig, path: Path) -> None:
    """Fig. 5's two panels: lateral position over time; deviations in the alignment phase."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # matplotlib is the optional [plot] extra; OpenCV is always there
        _plot_alpha_cv(runs, cfg, path)
        return
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7))
    colours = ["tab:red", "tab:blue", "tab:green", "tab:purple"]
    for (alpha, trs), colour in zip(runs.items(), colours):
        tr = trs[0]
        top.plot(tr["t"], 1000 * (tr["y"] - tr["target"][1]), color=colour, label=f"alpha = {alpha}")
        if "phase_start" in tr:
            w = (tr["t"] >= tr["phase_start"]) & (tr["t"] <= tr["phase_start"] + cfg.window_s)
            tt = tr["t"][w] - tr["phase_start"]
            bottom.plot(tt, 1000 * (tr["y"][w] - tr["target"][1]), color=colour, label=f"lateral, alpha = {alpha}")
            bottom.plot(
                tt, 1000 * (tr["x"][w] - tr["target"][0]), color=colour, linestyle="--", label=f"forward, alpha = {alpha}"
            )
    top.set_xlabel("time [s]")
    top.set_ylabel("lateral offset from the pole [mm]")
    top.legend()
    bottom.set_xlabel("time since the first velocity zero crossing [s]")
    bottom.set_ylabel("deviation [mm]")
    bottom.axhline(0.0, color="grey", linewidth=0.5)
    bottom.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_alpha_cv(runs: dict[float, list[dict[str, Any]]], cfg: AlphaConfig, path: Path) -> None:
    import cv2

    w, h = 900, 700
    img = np.full((h, w, 3), 255, np.uint8)
    colours = [(40, 40, 220), (220, 90, 30), (40, 160, 40)]
    for panel, (y0, y1) in enumerate(((20, 330), (370, 680))):
        cv2.rectangle(img, (60, y0), (w - 20, y1), (0, 0, 0), 1)
        series = []
        for alpha, trs in runs.items():
            tr = trs[0]
            if panel == 0:
                series.append((alpha, tr["t"], 1000 * (tr["y"] - tr["target"][1])))
            elif "phase_start" in tr:
                m = (tr["t"] >= tr["phase_start"]) & (tr["t"] <= tr["phase_start"] + cfg.window_s)
                series.append((alpha, tr["t"][m] - tr["phase_start"], 1000 * (tr["y"][m] - tr["target"][1])))
        if not series:
            continue
        tmax = max(float(s[1].max()) for s in series) or 1.0
        vals = np.concatenate([s[2] for s in series])
        lo, hi = float(vals.min()), float(vals.max())
        hi = hi if hi > lo else lo + 1.0
        for (alpha, t, v), colour in zip(series, colours):
            px = 60 + (t / tmax) * (w - 80)
            py = y1 - (v - lo) / (hi - lo) * (y1 - y0)
            cv2.polylines(img, [np.stack([px, py], 1).astype(np.int32)], False, colour, 2)
            cv2.putText(img, f"alpha {alpha}", (int(px[-1]) - 120, int(py[-1]) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
        title = "lateral offset [mm] over time [s]" if panel == 0 else "lateral deviation [mm] in the alignment phase"
        cv2.putText(img, title, (70, y0 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.imwrite(str(path), img[:, :, ::-1])
