"""The tracker's output CSV (SPEC): one row per frame, written and flushed as the frame is done."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from o3dtrack.errors import RecordingError

COLUMNS = ("frame", "timestamp_s", "alpha0_deg", "alpha1_deg", "alpha2_deg", "x_mm", "y_mm", "z_mm",
           "status", "residual_mm")


class TrackWriter:
    """Append tracker rows to a CSV; every row is flushed at once, so an interruption loses none."""

    def __init__(self, path, extra=(), *, cameras=False):
        self.path, self.extra, self.cameras = path, tuple(extra), bool(cameras)
        self._file = open(path, "w", newline="")
        self._file.write(",".join(self.columns) + "\n")
        self._file.flush()

    @property
    def columns(self):
        """The SPEC columns, then ``cameras`` (several cameras fused), then the extra ones."""
        return COLUMNS + (("cameras",) if self.cameras else ()) + self.extra

    def write(self, index, timestamp, result, *, status=None, values=()):
        """One row; ``status`` replaces the result's (an estimate stays in its columns), and
        ``values`` fill the extra columns (None for empty)."""
        self._file.write(",".join(self._values(index, timestamp, result, status, values)) + "\n")
        self._file.flush()

    def row_dict(self, index, timestamp, result, *, status=None, values=()):
        """The row as a dict of its columns (numbers as numbers, empty as None)."""
        out = {}
        for key, value in zip(self.columns, self._values(index, timestamp, result, status, values)):
            if key in ("status", "cameras"):
                out[key] = value
            else:
                out[key] = None if value == "" else (int(value) if key == "frame" else float(value))
        return out

    def _values(self, index, timestamp, result, status, values):
        if len(values) != len(self.extra):
            raise ValueError(f"Expected {len(self.extra)} extra values, got {len(values)}")
        row = _values(index, timestamp, result)
        if status is not None:
            row[8] = status
        if self.cameras:
            row.append(result.cameras or "")
        return row + ["" if v is None or not np.isfinite(v) else f"{v:.3f}" for v in values]

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _values(index, timestamp, result):
    if result.status == "ok":
        a, p = np.degrees(result.angles), np.asarray(result.tool) * 1000
        residual = "" if result.residual is None else f"{result.residual * 1000:.2f}"
        values = [f"{v:.3f}" for v in (*a, *p)] + ["ok", residual]
    else:
        values = [""] * 6 + [result.status, ""]
    return [str(index), f"{timestamp:.6f}", *values]


def rewrite_track(path, rows, extra=(), *, cameras=False):
    """Replace a tracker CSV by ``rows`` (index, timestamp, result, or with the extra columns'
    values as a fourth item) at once: a new file renamed over the old, so an interruption
    leaves one or the other, whole."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    with TrackWriter(partial, extra, cameras=cameras) as writer:
        for index, timestamp, result, *values in rows:
            writer.write(index, timestamp, result, values=values[0] if values else ())
    os.replace(partial, path)


def read_track(path):
    """Rows of a tracker CSV: frame (n,), timestamps (n,), angles (n, 3) deg, tool (n, 3) mm, ok (n,)."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise RecordingError(f"{path}: missing columns {', '.join(missing)}")
            rows = list(reader)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from None
    num = lambda r, k: float(r[k]) if r[k] != "" else np.nan  # noqa: E731
    frame = np.array([int(r["frame"]) for r in rows])
    stamps = np.array([float(r["timestamp_s"]) for r in rows])
    angles = np.array([[num(r, f"alpha{j}_deg") for j in range(3)] for r in rows]).reshape(-1, 3)
    tool = np.array([[num(r, f"{a}_mm") for a in "xyz"] for r in rows]).reshape(-1, 3)
    ok = np.array([r["status"] == "ok" for r in rows])
    return frame, stamps, angles, tool, ok
