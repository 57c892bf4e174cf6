"""One root exception; each subclass also derives from the builtin it refines.

The CLI turns any :class:`O3dTrackError` into a one-line message and a non-zero exit.
"""

import zipfile
import zlib


class O3dTrackError(Exception):
    """Root of every error o3dtrack raises on purpose."""


class ConfigError(O3dTrackError, ValueError):
    """A configuration file (arm model, calibration) is missing or malformed."""


class JointLimitError(O3dTrackError, ValueError):
    """An arm state lies outside the arm's joint limits."""


class RecordingError(O3dTrackError, ValueError):
    """A recording on disk is missing, malformed or inconsistent."""


class NotFittedError(O3dTrackError, RuntimeError):
    """An estimator (background subtractor, correction, smoother, model) was used before ``fit``."""


def check_fitted(estimator, attribute, *, how="fit() or load()"):
    """Raise :class:`NotFittedError` unless ``estimator`` has its learned ``attribute``."""
    if not hasattr(estimator, attribute):
        raise NotFittedError(f"this {type(estimator).__name__} is not fitted yet: call {how}")


class OutputError(O3dTrackError, OSError):
    """An output file cannot be created or written (a missing folder, no permission, a full disk)."""


#: What reading a damaged .npz raises: a truncated file is no zip, a tampered one fails its CRC or
#: its deflate stream, a cut array is short.
NPZ_ERRORS = (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, zlib.error)


class SmootherError(O3dTrackError, ValueError):
    """A smoother is unfitted or its file is unreadable."""


class MonitorError(O3dTrackError, ValueError):
    """The robot's state or the thresholds cannot be had."""


class CalibrationError(O3dTrackError, ValueError):
    """A calibration could not be made, or a calibration file is invalid."""


class ShapeError(O3dTrackError, ValueError):
    """A shape cannot be learned from the data given, or a shape file is unreadable."""


class RefineError(O3dTrackError, ValueError):
    """The training run cannot refine the calibration."""


class TrainingError(O3dTrackError, ValueError):
    """Training cannot start: too few frames, or clouds and angles that do not pair up."""


class ModelError(O3dTrackError, ValueError):
    """A model directory is missing, of another kind, or unreadable."""


class BackgroundModelError(O3dTrackError, ValueError):
    """A background model file is unreadable, or frames do not fit the model."""


class SourceError(RecordingError):
    """A source cannot be opened: a missing file, no camera, an unknown kind of source."""


class RobotError(O3dTrackError, RuntimeError):
    """The robot cannot be reached, stopped answering, or refused a command."""


class CorrectionError(O3dTrackError, ValueError):
    """A correction model is unfitted, or its file is unreadable."""
