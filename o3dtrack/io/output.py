"""The tracker's output CSV: one row per frame, written and flushed as the frame is done. Its
columns are on the docs' file formats page (``docs/formats.md``)."""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o3dtrack.errors import OutputError, RecordingError
from o3dtrack.io.result import TrackResult

COLUMNS = ("frame", "timestamp_s", "alpha0_deg", "alpha1_deg", "alpha2_deg", "x_mm", "y_mm", "z_mm",
           "status", "residual_mm")


def track_columns(extra=(), *, cameras=False):
    """A tracker CSV's columns: :data:`COLUMNS`, then ``cameras`` (several cameras fused), then the
    extra ones."""
    return COLUMNS + (("cameras",) if cameras else ()) + tuple(extra)


class TrackWriter:
    """Append tracker rows to a CSV; every row is flushed at once, so an interruption loses none."""

    def __init__(self, path, extra=(), *, cameras=False, append_at=None):
        self.path, self.extra, self.cameras = path, tuple(extra), bool(cameras)
        self.rows, self._complete = 0, 0
        folder = Path(path).parent
        if not folder.is_dir():
            raise OutputError(f"{path}: its folder {folder} does not exist")
        try:
            if append_at is None:
                self._file = open(path, "w", newline="")
            else:  # resumed: what follows the last whole row goes
                self._file = open(path, "r+", newline="")
                self._file.truncate(append_at)
                self._file.seek(append_at)
                self._complete = append_at
        except OSError as exc:
            raise OutputError(f"{path}: cannot create it ({exc.strerror or exc})") from None
        if append_at is None:
            self._append(",".join(self.columns) + "\n")

    @property
    def columns(self):
        """The output CSV's own columns (:data:`COLUMNS`), then ``cameras`` (several cameras
        fused), then the extra ones."""
        return track_columns(self.extra, cameras=self.cameras)

    def write(self, index, timestamp, result, *, status=None, values=()):
        """One row; ``status`` replaces the result's (an estimate stays in its columns), and
        ``values`` fill the extra columns (None for empty)."""
        self._append(",".join(self._values(index, timestamp, result, status, values)) + "\n")
        self.rows += 1

    def _append(self, line):
        """Write and flush one line; where the disk refuses it (full), cut the file back to its
        last whole line, so that every row in it stays readable, and say so."""
        try:
            self._file.write(line)
            self._file.flush()
        except OSError as exc:
            self._cut_back()
            raise OutputError(f"{self.path}: cannot write ({exc.strerror or exc}); the "
                              f"{self.rows} rows before it are kept") from None
        self._complete = self._file.tell()

    def _cut_back(self):
        try:
            os.truncate(self.path, self._complete)
        except OSError:
            pass  # where even that fails, a reader skips the one partial last line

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
        try:
            self._file.close()
        except OSError:  # what the buffer held was refused already, and said so
            self._cut_back()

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
    try:
        with TrackWriter(partial, extra, cameras=cameras) as writer:
            for index, timestamp, result, *values in rows:
                writer.write(index, timestamp, result, values=values[0] if values else ())
    except OutputError as exc:
        partial.unlink(missing_ok=True)
        raise OutputError(f"{exc}; {path} is left as it was") from None
    os.replace(partial, path)


@dataclass
class Resumed:
    """What an interrupted tracker CSV holds (:func:`resume_point`): its whole rows as (frame,
    timestamp, TrackResult, extra values), and the byte offset past the last of them."""

    rows: list
    offset: int

    @property
    def last_frame(self):
        return self.rows[-1][0] if self.rows else -1


def resume_point(path, columns, arm):
    """The whole rows of a tracker CSV that a run stopped writing (killed, or the machine went
    down), to go on from; None where there is no file. A last line without its newline was cut
    by the stop and is not a row.

    Raises
    ------
    OutputError
        If the file's header is not ``columns`` (another kind of run), or a row is malformed
        before the last.
    """

    path = Path(path)
    if not path.exists():
        return None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise OutputError(f"{path}: cannot read it to resume ({exc.strerror or exc})") from None
    offset = data.rfind(b"\n") + 1
    whole = data[:offset].decode("utf-8", "replace")
    lines = whole.splitlines()
    if not lines:
        return Resumed([], 0) if not whole else None
    header = lines[0].split(",")
    if header != list(columns):
        raise OutputError(f"{path}: its columns ({','.join(header)}) are not this run's "
                          f"({','.join(columns)}); cannot resume it")
    rows, first_extra = [], len(COLUMNS) + ("cameras" in columns)
    for number, line in enumerate(lines[1:], start=2):
        values = line.split(",")
        try:
            index, stamp, status = int(values[0]), float(values[1]), values[8]
            if status == "ok":
                angles = np.radians([float(v) for v in values[2:5]])
                residual = float(values[9]) / 1000 if values[9] else None
                result = TrackResult.from_angles(angles, arm, residual)
            else:
                result = TrackResult(status)
            if "cameras" in columns:
                result.cameras = values[len(COLUMNS)] or None
            extra = [float(v) if v else None for v in values[first_extra:]]
        except (ValueError, IndexError):
            raise OutputError(f"{path}: line {number} is malformed ({line}); cannot resume "
                              "it") from None
        if rows and index <= rows[-1][0]:
            raise OutputError(f"{path}: frame {index} at line {number} does not follow frame "
                              f"{rows[-1][0]}; cannot resume it")
        rows.append((index, stamp, result, extra))
    return Resumed(rows, offset)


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
