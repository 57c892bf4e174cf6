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


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, as Ctrl-C is (the command line installs it): the same
    clean-up runs (a tracker's rows stay, a recording is closed), so a service manager's stop
    loses nothing."""


class OutputError(O3dTrackError, OSError):
    """An output file cannot be created or written (a missing folder, no permission, a full disk)."""


#: What reading a damaged .npz raises: a truncated file is no zip, a tampered one fails its CRC or
#: its deflate stream, a cut array is short.
NPZ_ERRORS = (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, zlib.error)
