"""The paper's Table 3 metrics: per-angle MAE, per-axis tool MAE, err_alpha, err_pos."""

from __future__ import annotations

import numpy as np

from o3dtrack.io.output import read_track
from o3dtrack.io.recording import Recording


def tracking_errors(angles_deg, truth_deg, tool_mm, truth_tool_mm, ok):
    """Errors of the frames with status ok; the others are counted as misses.

    Parameters
    ----------
    angles_deg, truth_deg : ndarray, shape (n, 3), degrees
    tool_mm, truth_tool_mm : ndarray, shape (n, 3), millimetres
    ok : ndarray, shape (n,), bool

    Returns
    -------
    dict
        ``mae_alpha0_deg`` … ``mae_alpha2_deg``, ``mae_x_mm`` … ``mae_z_mm``, ``err_alpha_deg``,
        ``err_pos_mm``, ``frames``, ``misses``.
    """
    ok = np.asarray(ok, bool) & np.all(np.isfinite(truth_deg), axis=1)
    da = np.abs(np.asarray(angles_deg)[ok] - np.asarray(truth_deg)[ok])
    dp = np.asarray(tool_mm)[ok] - np.asarray(truth_tool_mm)[ok]
    out = {f"mae_alpha{j}_deg": float(da[:, j].mean()) if len(da) else float("nan") for j in range(3)}
    out.update({f"mae_{axis}_mm": float(np.abs(dp[:, j]).mean()) if len(dp) else float("nan")
                for j, axis in enumerate("xyz")})
    out["err_alpha_deg"] = float(da.mean()) if len(da) else float("nan")
    out["err_pos_mm"] = float(np.linalg.norm(dp, axis=1).mean()) if len(dp) else float("nan")
    out["frames"] = int(len(ok))
    out["misses"] = int((~ok).sum())
    return out


def tool_mm_from_deg(arm, angles_deg):
    """Tool positions (n, 3) mm of joint states (n, 3) degrees; NaN rows stay NaN."""
    angles_deg = np.asarray(angles_deg, dtype=float)
    tool = np.full_like(angles_deg, np.nan)
    known = np.isfinite(angles_deg).all(axis=1)
    tool[known] = arm.tool_from_angles(np.radians(angles_deg[known])) * 1000
    return tool


def truth_at(recording, stamps, arm):
    """The robot log of ``recording`` at ``stamps`` (n,) seconds: angles (n, 3) degrees and the
    tool (n, 3) mm; NaN outside the log, in its gaps, and where it puts the arm outside its
    joint limits (such a row is not the arm's state)."""
    truth_deg = unscored(recording, stamps, arm)[0]
    return truth_deg, tool_mm_from_deg(arm, truth_deg)


def unscored(recording, stamps, arm):
    """The log's angles at ``stamps`` (as :func:`truth_at`), and the counts of times it cannot
    score: in gaps of the log, and outside the arm's joint limits."""

    rec = Recording(recording)
    truth_deg, _ = rec.state_at(stamps)
    known = np.isfinite(truth_deg).all(axis=1)
    outside = known & ~arm.within_limits(np.radians(np.nan_to_num(truth_deg)))
    truth_deg[outside] = np.nan
    return truth_deg, int(rec.in_log_gaps(stamps).sum()), int(outside.sum())


def evaluate_track(track_csv, recording, arm):
    """Table 3 metrics (:func:`tracking_errors`) of a tracker CSV against a recording's log, and
    ``log_gaps``, ``log_outside``: the rows the log cannot score (:func:`unscored`)."""

    _, stamps, angles, tool, ok = read_track(track_csv)
    truth_deg, gaps, outside = unscored(recording, stamps, arm)
    out = tracking_errors(angles, truth_deg, tool, tool_mm_from_deg(arm, truth_deg),
                          ok & np.isfinite(truth_deg).all(axis=1))
    out.update(log_gaps=gaps, log_outside=outside)
    return out


def result_errors(results, truth, arm, select=None):
    """Table 3 metrics of a run's tracker results against the true angles.

    Parameters
    ----------
    results : list of TrackResult
    truth : ndarray, shape (n, 3), radians, NaN outside the robot log
    select : ndarray, shape (n,), bool, optional
        Score only these frames (those outside the log are left out too).
    """
    ok = np.array([r.status == "ok" for r in results], bool)
    angles = np.array([np.degrees(r.angles) if r.status == "ok" else np.full(3, np.nan)
                       for r in results]).reshape(-1, 3)
    tool = np.array([r.tool * 1000 if r.status == "ok" else np.full(3, np.nan)
                     for r in results]).reshape(-1, 3)
    truth_deg = np.degrees(truth)
    truth_tool = tool_mm_from_deg(arm, truth_deg)
    if select is not None:
        keep = select & np.isfinite(truth).all(axis=1)
        angles, tool, ok, truth_deg, truth_tool = (a[keep] for a in (angles, tool, ok, truth_deg,
                                                                     truth_tool))
    return tracking_errors(angles, truth_deg, tool, truth_tool, ok)


def run_errors(run, recording, arm, select=None):
    """Table 3 metrics (:func:`result_errors`) of a tracking run against a recording's robot
    log at the run's frame times; ``run`` a ``TrackRun`` (its ``frames`` and ``final``
    results), ``select`` (n,) the frames to score."""
    stamps = np.array([t for _, t in run.frames], float)
    truth = np.radians(recording.state_at(stamps)[0])
    return result_errors(run.final, truth, arm, select)
