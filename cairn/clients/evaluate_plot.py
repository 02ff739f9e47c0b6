"""The ``cairn evaluate --plot`` figure: trajectories in the plane, APE and AAE over time.

Kept apart from ``cairn.clients.evaluate`` so that module stays pure and matplotlib (the
optional ``plot`` extra) is imported only when a figure is asked for.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cairn.clients.evaluate import Alignment, EvaluationError, TrajectoryEvaluation


def plot_evaluation(path: str | Path, ref_poses: np.ndarray, evaluations: Sequence[TrajectoryEvaluation],
                    t0_s: float, title: str = "") -> Path:
    """Write a PNG: (a) reference and aligned estimates in the plane, (b) APE m and (c) AAE deg vs time.

    ``ref_poses`` (n, 3) is the whole reference in its frame; time is in s since ``t0_s``.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise EvaluationError("--plot needs matplotlib: pip install 'cairn[plot]'") from None

    # A Figure on the Agg canvas directly: no pyplot, no global backend state
    fig = Figure(figsize=(13, 6), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.1, 1))
    plane, ape_ax, aae_ax = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])

    # (a) Trajectories in the reference frame
    plane.plot(ref_poses[:, 0], ref_poses[:, 1], color="black", lw=1.2, label="reference")
    for e in evaluations:
        plane.plot(e.aligned_poses[:, 0], e.aligned_poses[:, 1], lw=1.0,
                   label=f"{e.name} (APE rmse {e.ape.rmse:.3f} m)")
    plane.set(xlabel="x (m)", ylabel="y (m)", title="(a) trajectories, " + _alignment_label(evaluations))
    plane.set_aspect("equal", adjustable="datalim")
    plane.grid(alpha=0.3)
    plane.legend(loc="best", fontsize="small")

    # (b), (c) Absolute errors over time
    for e in evaluations:
        t = e.association.stamps - t0_s
        ape_ax.plot(t, e.ape_m, lw=0.9, label=e.name)
        aae_ax.plot(t, e.aae_deg, lw=0.9, label=e.name)
    ape_ax.set(ylabel="APE (m)", title="(b) absolute position error")
    aae_ax.set(xlabel="time (s)", ylabel="AAE (deg)", title="(c) absolute angular error")
    for ax in (ape_ax, aae_ax):
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper left", fontsize="small")
    if title:
        fig.suptitle(title)

    path = Path(path)
    fig.savefig(path, format="png", dpi=110)
    return path


def _alignment_label(evaluations: Sequence[TrajectoryEvaluation]) -> str:
    kinds = {e.alignment for e in evaluations}
    return "SE(2)-aligned" if kinds == {Alignment.SE2} else "anchored at the first pose"
