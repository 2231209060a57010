"""Figures of the experiment: the paper's Fig. 3 (normalised risk), accuracy against runs."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from crowdsim.atomic import save_figure  # noqa: E402
from crowdsim.demand import DAYS, TIMES  # noqa: E402


def normalized_risk_figure(result, path: str | Path) -> Path:
    """Normalised risk of every traversal, one panel per path, days on the x axis with their
    seven times side by side (as the paper's Fig. 3)."""
    cube = result.cube(result.risk_normalized)
    n_paths = cube.shape[0]
    fig, axes = plt.subplots(n_paths, 1, figsize=(11, 2.6 * n_paths), sharex=True, sharey=True)
    axes = np.atleast_1d(axes)
    colours = plt.cm.viridis(np.linspace(0.0, 0.95, len(TIMES)))
    width = 0.8 / len(TIMES)
    x = np.arange(len(DAYS))
    thr = result.config.low_risk_threshold
    for p, ax in enumerate(axes):
        for h, time in enumerate(TIMES):
            ax.bar(x - 0.4 + (h + 0.5) * width, cube[p, :, h], width, color=colours[h],
                   label=time if p == 0 else None)
        mean = cube[p].mean()
        ax.axhline(mean, color="k", lw=0.8, ls=":", label="path mean" if p == 0 else None)
        ax.axhline(result.config.spike_factor * mean, color="tab:red", lw=0.8, ls="--",
                   label=f"{result.config.spike_factor:g}x mean" if p == 0 else None)
        ax.axhline(thr, color="tab:gray", lw=0.8, label=f"{thr:g}" if p == 0 else None)
        ax.set_ylabel(f"path {result.town.paths[p].name}\nnormalised risk")
        ax.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(x, DAYS)
    axes[0].legend(ncol=5, fontsize=7, loc="upper left")
    axes[0].set_title(
        f"Normalised risk of all traversals ({result.config.runs} Monte Carlo runs each, "
        f"weather: {result.config.weather})"
    )
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return Path(path)


def accuracy_vs_runs_figure(result, path: str | Path) -> Path | None:
    """Leave-one-out accuracy of each experiment against the number of Monte Carlo runs."""
    if not result.runs_curve:
        return None
    runs = sorted(result.runs_curve)
    fig, ax = plt.subplots(figsize=(6, 4))
    for e, marker in (("path", "o"), ("day", "s"), ("time", "^")):
        acc = np.array([result.runs_curve[n][e]["accuracy"] for n in runs])
        lo = np.array([result.runs_curve[n][e]["ci_low"] for n in runs])
        hi = np.array([result.runs_curve[n][e]["ci_high"] for n in runs])
        # The bootstrap percentile interval need not contain the estimate (with few folds
        # the resampled accuracies can all lie on one side): drawn as it is, from lo to hi.
        (line,) = ax.plot(runs, acc, marker=marker, label=f"which {e}")
        ax.vlines(runs, lo, hi, color=line.get_color(), lw=1.2, alpha=0.7)
    ax.set_xscale("log")
    ax.set_xticks(runs, [str(n) for n in runs])
    ax.set_xlabel("Monte Carlo runs per traversal")
    ax.set_ylabel("leave-one-out accuracy")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return Path(path)
