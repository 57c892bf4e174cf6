"""A calibrated camera: what a calibration gives (cam2robot and the arm mask), turning a
frame into its arm cloud in the robot frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from o3dtrack.errors import CalibrationError
from o3dtrack.io.recording import K_from_intrinsic
from o3dtrack.vision.background import ArmMask, KMeansBackground
from o3dtrack.vision.calibration import Calibration
from o3dtrack.vision.cloud import arm_cloud


def camera_mode(intrinsic):
    """(width, height, fx, fy, cx, cy) of an intrinsic.json dictionary (width and height None
    where it lacks them), what :meth:`Camera.check` compares each frame with."""

    K = K_from_intrinsic(intrinsic)
    size = [int(intrinsic[k]) if k in intrinsic else None for k in ("width", "height")]
    return (*size, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: its name, cam2robot (4, 4) and the arm mask (a fitted subtractor,
    usually an ``ArmMask``, with ``predict(frame)``)."""

    name: str
    cam2robot: np.ndarray
    mask: object
    #: The calibrated camera's mode: width, height, fx, fy, cx, cy (None: frames are not checked).
    mode: tuple | None = field(default=None, compare=False, repr=False)
    path: str | None = field(default=None, compare=False, repr=False)

    @classmethod
    def load(cls, calib_path, arm, *, require_mask=True):
        """The camera of a calibration file, with the arm mask made of the background
        subtractor stored beside it and the arm's zone above its base (``mask`` None where
        there is no subtractor and ``require_mask`` is False)."""

        calib = Calibration.load(calib_path)
        path = calib.background_path()
        mask = None
        if path is not None and path.exists():
            mask = ArmMask.for_arm(KMeansBackground.load(path), arm, calib.cam2robot)
        elif require_mask:
            raise CalibrationError(f"{calib_path}: no background subtractor beside it; calibrate "
                                   "with --background TRAINING_RECORDING first")
        return cls(calib.camera, calib.cam2robot, mask, camera_mode(calib.intrinsic),
                   str(calib_path))

    def check(self, frame):
        """Raise CalibrationError unless the frame comes from the calibrated camera and mode: its
        size and intrinsics are the calibration's (another camera's cam2robot would put its cloud
        in the wrong place, without a sign in the fit)."""
        if self.mode is None:
            return
        height, width = frame.depth.shape
        size, said = self.mode[:2], self.mode[2:]
        got = (frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2])
        # np.allclose's test, written out: this runs on every frame
        close = all(abs(g - w) <= 0.05 + 1e-3 * abs(w) for g, w in zip(got, said))
        if size[0] not in (None, width) or size[1] not in (None, height) or not close:

            size = (size[0] or width, size[1] or height)
            raise CalibrationError(
                f"{self.path}: calibrated for another camera or mode ({size[0]}x{size[1]}, "
                f"fx={said[0]:.1f} fy={said[1]:.1f} cx={said[2]:.1f} cy={said[3]:.1f}); frame "
                f"{frame.index} is {width}x{height}, fx={got[0]:.1f} fy={got[1]:.1f} "
                f"cx={got[2]:.1f} cy={got[3]:.1f}")

    def cloud(self, frame):
        """The frame's arm cloud (n, 3), metres, robot frame; every valid pixel's point (no
        flying-pixel filter) for a camera without an arm mask."""
        self.check(frame)
        if self.mask is None:
            return arm_cloud(frame, frame.depth > 0, self.cam2robot, flying=False)
        return arm_cloud(frame, self.mask.predict(frame), self.cam2robot)
