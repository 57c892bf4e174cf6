"""A live 3D view of a tracking run in the Rerun viewer (rerun-sdk, the ``view`` extra): each
frame's arm cloud and the estimated skeleton in the robot frame, the joint angles as time series,
the status of each frame and the monitor's events. Streamed to a viewer it starts, or written to
an ``.rrd`` file that ``rerun FILE.rrd`` opens later.

Entities, on the ``frame`` timeline (the source's frame index):

- ``world/cloud``: Points3D, the frame's arm points, robot frame, metres;
- ``world/skeleton``: LineStrips3D, the key points base → shoulder → elbow → wrist → corner → tool
  at the estimate (cleared on a frame without one);
- ``angles/alpha0`` .. ``angles/alpha2``: Scalars, degrees;
- ``status``: TextLog, the frame's status and residual;
- ``alarms``: TextLog, each monitor event as its JSON line (a ``diverged`` alarm at level ERROR,
  the others at WARN).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from o3dtrack.arm.model import ANGLE_NAMES

#: What ``--view`` takes to start a viewer instead of writing a file.
SPAWN = "spawn"
CLOUD_RGB = (90, 140, 200)
SKELETON_RGB = (220, 20, 20)
#: Radii in metres: a point about the size of the sensor's spacing at arm's distance, a line
#: about the arm's own thickness.
POINT_RADIUS = 0.002
SKELETON_RADIUS = 0.006


class RerunView:
    """A tracking run's sink that logs each frame to Rerun.

    Call it with each frame's ``(n, index, points, result)``, as the tracking loop's
    ``on_frame`` gives them, and :meth:`event` with each monitor event; ``close`` (or a ``with``
    block) flushes the stream.

    Parameters
    ----------
    target : str or Path
        :data:`SPAWN` starts the Rerun viewer and streams to it; anything else is the ``.rrd``
        file to write.
    arm : o3dtrack.arm.model.ArmModel
        Gives the skeleton of an estimate (:meth:`ArmModel.key_points`).
    name : str
        The recording's application id, shown in the viewer.
    """

    def __init__(self, target, arm, *, name="o3dtrack"):
        import rerun as rr

        self._rr, self.arm = rr, arm
        self.target = target
        self._stream = rr.RecordingStream(name)
        if str(target) == SPAWN:
            self._stream.spawn()
        else:
            self._stream.save(Path(target))
        # the robot frame: x forward, y left, z up
        self._stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _at(self, index):
        self._stream.set_time("frame", sequence=int(index))

    def __call__(self, n, index, points, result):
        rr, stream = self._rr, self._stream
        self._at(index)
        if points is not None:
            stream.log("world/cloud", rr.Points3D(np.asarray(points, dtype=np.float32),
                                                  colors=CLOUD_RGB, radii=POINT_RADIUS))
        else:
            stream.log("world/cloud", rr.Clear(recursive=False))
        if result.status == "ok" and result.angles is not None:
            skeleton = self.arm.key_points(result.angles)
            stream.log("world/skeleton", rr.LineStrips3D([skeleton], colors=SKELETON_RGB,
                                                         radii=SKELETON_RADIUS))
            for name, value in zip(ANGLE_NAMES, np.degrees(result.angles)):
                stream.log(f"angles/{name}", rr.Scalars(float(value)))
        else:
            stream.log("world/skeleton", rr.Clear(recursive=False))
        residual = "" if result.residual is None else f", residual {result.residual * 1000:.2f} mm"
        level = rr.TextLogLevel.INFO if result.status == "ok" else rr.TextLogLevel.WARN
        stream.log("status", rr.TextLog(f"{result.status}{residual}", level=level))

    def event(self, event):
        """Log one monitor event (a dict with its ``event`` kind and ``frame``)."""
        rr = self._rr
        if "frame" in event:
            self._at(event["frame"])
        level = rr.TextLogLevel.ERROR if event.get("event") == "diverged" else \
            rr.TextLogLevel.WARN
        self._stream.log("alarms", rr.TextLog(json.dumps(event), level=level))

    def close(self):
        self._stream.flush()
        self._stream.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
