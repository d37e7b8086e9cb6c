"""Fig. 4-6-style plots of the simulated experiments (matplotlib, Agg backend, PNG files).

Truth is drawn as solid lines, estimates dashed, as in the paper's figures. This module only
draws a :class:`~psn_daemon.experiments.paper.ExperimentResult`; it computes nothing.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from psn_daemon.experiments.paper import ExperimentResult

FIGURES = {"4.1": "fig4_stationary", "4.2": "fig5_black_white", "4.3": "fig6_sinusoid"}
_TRUE = {"color": "k", "lw": 1.2}
_EST = {"ls": "--", "lw": 1.2}


def _state_panel(ax, res: ExperimentResult, k: int, label: str, unit: str, color: str) -> None:
    r = res.run
    ax.plot(r.t, r.truth[:, k], **_TRUE, label=f"{label} true")
    ax.plot(r.t, r.estimate[:, k], color=color, **_EST, label=f"{label} estimate")
    ax.set_ylabel(f"{label} ({unit})" if unit else label)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def plot_experiment(res: ExperimentResult, out_dir: Path) -> Path:
    """Draw ``res`` into ``out_dir/<figure>_<tuning>.png`` and return the path."""
    r = res.run
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{FIGURES.get(res.key, res.key)}_{r.tuning}.png"
    if res.key == "4.3":
        fig = plt.figure(figsize=(8, 9))
        gs = fig.add_gridspec(3, 1, height_ratios=(1.6, 1, 0.8))
        ax0 = fig.add_subplot(gs[0])
        ax0.plot(r.truth[:, 0], r.truth[:, 2], **_TRUE, label="true path")
        ax0.plot(r.estimate[:, 0], r.estimate[:, 2], color="C0", **_EST, label="estimate")
        ax0.set_xlabel("q1 (mm)")
        ax0.set_ylabel("q2 (mm)")
        ax0.set_aspect("equal", adjustable="datalim")
        ax0.grid(alpha=0.3)
        ax0.legend(fontsize=8)
        ax1 = fig.add_subplot(gs[1])
        _state_panel(ax1, res, 0, "q1", "mm", "C0")
        ax1.plot(r.t, r.truth[:, 2] - 100.0, color="0.4", lw=1.0, label="q2 - 100 true")
        ax1.plot(r.t, r.estimate[:, 2] - 100.0, color="C1", **_EST, label="q2 - 100 estimate")
        ax1.legend(loc="best", fontsize=8)
        ax1.set_ylabel("position (mm)")
        _state_panel(fig.add_subplot(gs[2]), res, 4, "lambda", "", "C2")
    elif res.key == "4.2":
        fig, axs = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
        _state_panel(axs[0], res, 0, "q1", "mm", "C0")
        _state_panel(axs[1], res, 2, "q2", "mm", "C1")
        axs[2].plot(r.t, r.estimate[:, 1], color="C0", lw=0.8, label="q1_dot estimate")
        axs[2].plot(r.t, r.estimate[:, 3], color="C1", lw=0.8, label="q2_dot estimate")
        axs[2].plot(r.t, r.truth[:, 1], **_TRUE, label="true (0)")
        axs[2].set_ylabel("velocity (mm/s)")
        axs[2].set_ylim(-50, 50)
        axs[2].grid(alpha=0.3)
        axs[2].legend(fontsize=8)
        _state_panel(axs[3], res, 4, "lambda", "", "C2")
    else:
        fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        _state_panel(axs[0], res, 0, "q1", "mm", "C0")
        axs[0].plot(r.t, r.truth[:, 2], color="0.4", lw=1.2, label="q2 true")
        axs[0].plot(r.t, r.estimate[:, 2], color="C1", **_EST, label="q2 estimate")
        axs[0].set_ylabel("position (mm)")
        axs[0].legend(loc="best", fontsize=8)
        _state_panel(axs[1], res, 4, "lambda", "", "C2")
    fig.axes[-1].set_xlabel("t (s)")
    verdict = "all bounds met" if res.passed else "bounds NOT met"
    fig.suptitle(f"Sec. {res.key}: {res.title}\nsimulated, tuning: {r.tuning} ({verdict})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
