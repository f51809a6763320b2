"""The benchmarks' figures: alignment vs collision, qualitative samples per method, β sweeps.

Scene-specific drawing (the maze, the block table) comes from the scene's ``draw``; these
functions lay out the panels and the legends.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["COLORS", "pyplot", "plot_tradeoff", "plot_qualitative", "plot_beta_sweep", "ranking_widths"]

#: One colour per method, the same in every figure.
COLORS = {"rs": "tab:gray", "pr": "tab:blue", "op": "tab:orange", "bi": "tab:green", "gd": "tab:purple",
          "ss": "tab:red"}
_MARKERS = ("o", "s", "^", "D")


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend (benchmarks run headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _color(method: str) -> str:
    return COLORS.get(method.split("_")[0], "k")


def plot_tradeoff(results: dict, paper: dict, metric_rows: Sequence[tuple[str, str]], units: str,
                  path: Path) -> None:
    """Collision vs each alignment metric (the first two of ``metric_rows``), one filled marker
    per role x method, the paper's hollow."""
    plt = pyplot()
    rows = [r for r in metric_rows if r[0] != "collision"][:2]
    fig, axes = plt.subplots(1, len(rows), figsize=(5 * len(rows), 4.2), sharey=True, squeeze=False)
    markers = {role: _MARKERS[i % len(_MARKERS)] for i, role in enumerate(results)}
    for ax, (key, label) in zip(axes[0], rows):
        for role, res in results.items():
            for m, r in res.items():
                c, mk = _color(m), markers[role]
                ax.scatter(r[key], r["collision"], color=c, marker=mk, s=60, zorder=3)
                ax.annotate(f"{role.upper()}-{m.upper()}", (r[key], r["collision"]), fontsize=7,
                            xytext=(4, 3), textcoords="offset points")
                p = paper.get(role, {}).get(m)
                if p and key in p and "collision" in p:  # a paper table may give no collision rate
                    ax.scatter(p[key], p["collision"], facecolors="none", edgecolors=c, marker=mk, s=60, zorder=2)
        ax.set_xlabel(f"{label.rstrip(' ↓↑')} ({units})")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("collision rate")
    for role, mk in markers.items():
        axes[0, 0].scatter([], [], color="k", marker=mk, label=f"{role.upper()} (ours)")
    axes[0, 0].scatter([], [], facecolors="none", edgecolors="k", marker="o", label="paper")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Alignment vs collision (lower-left is better)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ranking_widths(l2: np.ndarray) -> np.ndarray:
    """The reference GUI's ranking score in [0, 1] (drawn as thickness): softmax of 1 - l2/max."""
    s = 20 * (1 - l2 / (l2.max() + 1e-6))
    s = np.exp(s - s.max()) / np.exp(s - s.max()).sum()
    return (s - s.min()) / max(s.max() - s.min(), 1e-12)


def plot_qualitative(scene, task, samples: dict, trials: Sequence, per: dict, path: Path, n_show: int = 4) -> None:
    """Trials (rows) x role-method (columns) of one of ``scene``'s tasks, drawn by ``scene.draw``.

    Shows up to ``n_show`` trials, half from the task's first trial group (e.g. sketches that
    cross a wall) where there are some. PR and OP samples are drawn thicker the closer they are
    to the interaction (the reference GUI's ranking).
    """
    plt = pyplot()
    groups = task.trial_groups(trials)
    first = next(iter(groups.values())) if groups else np.zeros(len(trials), bool)
    pick = [i for i in range(len(trials)) if first[i]][: n_show // 2]
    pick += [i for i in range(len(trials)) if i not in pick][: n_show - len(pick)]
    cols = [(p, m) for p in samples for m in samples[p]]
    fig, axes = plt.subplots(len(pick), len(cols), figsize=(2.2 * len(cols), 1.75 * len(pick) + 0.4),
                             squeeze=False)
    for r, i in enumerate(pick):
        for c, (p, m) in enumerate(cols):
            l2 = per[p][m]["l2"][i]
            w = 0.6 + 2.4 * ranking_widths(l2) if m in ("pr", "op") else np.full(len(l2), 1.0)
            scene.draw(axes[r, c], trials[i], samples[p][m][i], per[p][m]["collided"][i], w, m)
            if r == 0:
                axes[r, c].set_title(f"{p.upper()} {m.upper()}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_beta_sweep(sweep: dict, metric_rows: Sequence[tuple[str, str]], units: str, path: Path) -> None:
    """Collision vs each alignment metric along the β grid, one curve per method, β annotated."""
    plt = pyplot()
    rows = [r for r in metric_rows if r[0] != "collision"][:2]
    fig, axes = plt.subplots(1, len(rows), figsize=(5 * len(rows), 4.2), sharey=True, squeeze=False)
    for ax, (key, label) in zip(axes[0], rows):
        for m, pts in sweep.items():
            x = [r[key] for r in pts]
            y = [r["collision"] for r in pts]
            ax.plot(x, y, "-o", color=_color(m), label=f"DP {m.upper()}")
            for r in pts:
                ax.annotate(f"{r['beta']:g}", (r[key], r["collision"]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        ax.set_xlabel(f"{label.rstrip(' ↓↑')} ({units})")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("collision rate")
    axes[0, 0].legend()
    fig.suptitle("Guide ratio β sweep (labels: β)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
