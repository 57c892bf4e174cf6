"""Plots of a tracked run against the robot's log (the paper's Fig. 9-16), with matplotlib."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o3dtrack.errors import O3dTrackError
from o3dtrack.io.output import read_track
from o3dtrack.report.metrics import truth_at

ANGLE_LABELS = ("alpha0 = B (deg)", "alpha1 = L (deg)", "alpha2 = R (deg)")


def _pyplot():
    try:
        import matplotlib
    except ImportError:

        raise O3dTrackError("plots need matplotlib: pip install 'o3dtrack[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(out_dir, stamps, angles_deg, tool_mm, truth_deg=None, truth_tool_mm=None, *,
             title="", prefix=""):
    """Write angles-vs-time, positions-vs-time and 3D tool-trajectory PNGs.

    Parameters
    ----------
    stamps : ndarray, shape (n,), seconds
    angles_deg, tool_mm : ndarray, shape (n, 3); NaN for frames without an estimate
    truth_deg, truth_tool_mm : ndarray, shape (n, 3), optional
        The robot log at the frame times.

    Returns
    -------
    list of Path
    """
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = np.asarray(stamps, float) - np.nanmin(stamps)
    written = []

    def series(columns, estimate, truth, labels, name, unit):
        fig, axes = plt.subplots(len(columns), 1, figsize=(10, 2.4 * len(columns)), sharex=True)
        for ax, j, label in zip(axes, columns, labels):
            if truth is not None:
                ax.plot(t, truth[:, j], color="0.2", lw=1.2, label="robot log")
            ax.plot(t, estimate[:, j], color="tab:red", lw=0.9, label="tracked")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("time (s)")
        axes[0].set_title(f"{title} {name}".strip())
        fig.tight_layout()
        path = out_dir / f"{prefix}{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    series(range(3), np.asarray(angles_deg), truth_deg, ANGLE_LABELS, "angles", "deg")
    series(range(3), np.asarray(tool_mm), truth_tool_mm, ("x (mm)", "y (mm)", "z (mm)"),
           "positions", "mm")

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if truth_tool_mm is not None:
        ax.plot(*np.asarray(truth_tool_mm).T, color="0.2", lw=1.0, label="robot log")
    ax.plot(*np.asarray(tool_mm).T, color="tab:red", lw=0.8, label="tracked")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"{title} tool trajectory".strip())
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_dir / f"{prefix}tool_3d.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def plot_track(track_csv, out_dir, arm, *, truth=None, title="", prefix=""):
    """:func:`plot_run` of a tracker CSV, against the robot log of the recording ``truth``."""

    _, stamps, angles, tool, _ = read_track(track_csv)
    truth_deg = truth_tool = None
    if truth is not None:
        truth_deg, truth_tool = truth_at(truth, stamps, arm)
    return plot_run(out_dir, stamps, angles, tool, truth_deg, truth_tool, title=title,
                    prefix=prefix)
