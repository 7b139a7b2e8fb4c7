"""Bench plots (matplotlib, Agg, PNG): one figure per scenario and one summary bar chart.

Per scenario: u and v (ours, the raw token velocity, the peers, the truth), altitude and
line offset against time, with the frames where our speed gate is closed (speed_ok false)
shaded. Summary: velocity RMSE per scenario and frames/s per method, against the peers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.bench.report import metrics
from companion.bench.traces import ScenarioRun

GATE_SHADE = dict(color="0.85", lw=0, zorder=0)


def _closed_spans(t: np.ndarray, ok: np.ndarray) -> list[tuple[float, float]]:
    """Time spans (start, end) of runs of ``ok`` False, each frame covering +-dt/2."""
    if len(t) == 0:
        return []
    half = 0.5 * (np.median(np.diff(t)) if len(t) > 1 else 1.0)
    closed = np.concatenate(([False], ~ok, [False])).astype(int)
    edges = np.flatnonzero(np.diff(closed))
    return [(t[a] - half, t[b - 1] + half) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def scenario_figure(run: ScenarioRun, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = run.array("truth", "t")
    ours = {k: run.array("ours", k) for k in run.ours}
    speed_ok = ours["speed_ok"].astype(bool)
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    panels = [("u", "u m/s"), ("v", "v m/s")]
    for ax, (key, label) in zip(axes[:2], panels, strict=True):
        ax.plot(t, run.array("truth", key), "k-", lw=2, label="truth")
        for name, trace in run.peers.items():
            ax.plot(t, np.where(trace.ok, getattr(trace, key), np.nan), lw=0.8, alpha=0.7,
                    label=name)
        ax.plot(t, np.where(run.tokens.ok, getattr(run.tokens, key), np.nan), "m:", lw=1.0,
                label="tokens (raw)")
        ax.plot(t, np.where(speed_ok, ours[key], np.nan), "r-", lw=1.2, label="ours")
        ax.set_ylabel(label)
    axes[2].plot(t, run.array("truth", "altitude_m"), "k-", lw=2, label="truth")
    axes[2].plot(t, np.where(ours["altitude_ok"].astype(bool), ours["altitude_m"], np.nan),
                 "r-", lw=1.2, label="ours")
    axes[2].set_ylabel("altitude m")
    axes[3].plot(t, run.array("truth", "line_offset_m"), "k-", lw=2, label="truth")
    axes[3].plot(t, np.where(ours["line_ok"].astype(bool), ours["line_offset_m"], np.nan),
                 "r.", ms=2, label="ours (line_ok)")
    axes[3].set_ylabel("line offset m")
    axes[3].set_xlabel("time s")
    spans = _closed_spans(t, speed_ok)
    for ax in axes:
        for a, b in spans:
            ax.axvspan(a, b, **GATE_SHADE)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=5)
    axes[0].set_title(f"{run.name}: estimates vs truth (grey: speed gate closed)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def summary_figure(runs: list[ScenarioRun], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = [metrics(r) for r in runs]
    methods = list(per[0].velocity)
    x = np.arange(len(per))
    width = 0.8 / len(methods)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(11, 8))
    for j, name in enumerate(methods):
        ax0.bar(x + (j - (len(methods) - 1) / 2) * width,
                [1e3 * m.velocity[name].rmse for m in per], width, label=name)
    ax0.set_xticks(x, [m.name for m in per], rotation=20)
    ax0.set_ylabel("velocity RMSE mm/s")
    ax0.legend()
    ax0.grid(axis="y", alpha=0.3)
    frames = sum(m.n_frames for m in per)
    fps = [frames / sum(m.n_frames / m.velocity[name].fps for m in per) for name in methods]
    ax1.bar(methods, fps, color=[f"C{i}" for i in range(len(methods))])
    ax1.set_ylabel("frames/s (one thread)")
    ax1.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def write_all(runs: list[ScenarioRun], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [scenario_figure(run, out / f"{run.name}.png") for run in runs]
    paths.append(summary_figure(runs, out / "summary.png"))
    return paths
