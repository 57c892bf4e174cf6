"""The paper's Table 3 metrics (SPEC): per-angle MAE, per-axis tool MAE, err_alpha, err_pos."""

from __future__ import annotations

import numpy as np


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
