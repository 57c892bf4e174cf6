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

    def __init__(self, path):
        self.path = path
        self._file = open(path, "w", newline="")
        self._file.write(",".join(COLUMNS) + "\n")
        self._file.flush()

    def write(self, index, timestamp, result):
        self._file.write(",".join(_values(index, timestamp, result)) + "\n")
        self._file.flush()

    @staticmethod
    def row_dict(index, timestamp, result):
        """The row as a dict of the SPEC columns (numbers as numbers, empty as None)."""
        out = {}
        for key, value in zip(COLUMNS, _values(index, timestamp, result)):
            if key == "status":
                out[key] = value
            else:
                out[key] = None if value == "" else (int(value) if key == "frame" else float(value))
        return out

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


def rewrite_track(path, rows):
    """Replace a tracker CSV by ``rows`` (index, timestamp, result) at once: a new file renamed
    over the old, so an interruption leaves one or the other, whole."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    with TrackWriter(partial) as writer:
        for index, timestamp, result in rows:
            writer.write(index, timestamp, result)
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
