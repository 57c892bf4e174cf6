"""One root exception; each subclass also derives from the builtin it refines.

The CLI turns any :class:`O3dTrackError` into a one-line message and a non-zero exit.
"""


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
