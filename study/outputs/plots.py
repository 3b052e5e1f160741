"""Figures (matplotlib, Agg backend): a run in the world frame like the paper's
Figs. Meas_19_p4 / Meas_125_p4_ful_lim, and the report's paired plots."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from controllers.loop import COLUMNS
from controllers.plant import poses

__all__ = ["plot_run", "run_figure", "paired_figure", "svg"]


def svg(fig) -> str:
    """The figure as an inline SVG string (for the self-contained report)."""
    import io
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    text = buf.getvalue()
    return text[text.index("<svg"):]


def paired_figure(values: dict, conditions, *, ylabel: str, title: str):
    """Each subject's values across the conditions as a line, means as bars."""
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    codes = sorted(values)
    xs = np.arange(len(conditions))
    for c in codes:
        ax.plot(xs, [values[c][k] for k in conditions], color="0.55", lw=0.8, marker="o",
                ms=3, alpha=0.7)
    means = [np.mean([values[c][k] for c in codes]) for k in conditions]
    ax.bar(xs, means, width=0.5, color=["tab:gray", "tab:blue", "tab:orange"][:len(xs)],
           alpha=0.35)
    ax.set_xticks(xs, conditions)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_run(track, samples: np.ndarray, path, *, title: str = "") -> None:
    """Write :func:`run_figure` as a PNG."""
    fig = run_figure(track, samples, title=title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_figure(track, samples: np.ndarray, *, title: str = ""):
    """References thick, vehicle and tip trajectories thin, d_m against time below."""
    c = {n: i for i, n in enumerate(COLUMNS)}
    n = samples.shape[0]
    P = [poses(track, k, samples[k, c["d_m"]:c["d_theta"] + 1]) for k in range(n)]
    rx, ry = track.red_line()
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 6.5), height_ratios=[3, 1.4])
    ax.plot(track.X[:n], track.Y[:n], color="0.6", lw=6, label="vehicle reference (gray)")
    ax.plot(rx[:n], ry[:n], color="tab:red", lw=6, alpha=0.5, label="manipulator reference (red)")
    ax.plot([p.vehicle_xy[0] for p in P], [p.vehicle_xy[1] for p in P], color="k", lw=1.2,
            label="vehicle")
    ax.plot([p.tip_xy[0] for p in P], [p.tip_xy[1] for p in P], color="tab:blue", lw=1.2,
            label="manipulator tip")
    ax.set_xlabel("x / m")
    ax.set_ylabel("y / m")
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    ax.set_title(title)
    t = samples[:, c["t"]]
    ax2.plot(t, samples[:, c["d_m"]], color="tab:blue", lw=1, label="d_m")
    ax2.plot(t, samples[:, c["d_v"]], color="k", lw=1, label="d_v")
    ax2.set_xlabel("t / s")
    ax2.set_ylabel("error / m")
    ax2.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig
