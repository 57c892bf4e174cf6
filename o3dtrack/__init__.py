"""o3dtrack: track a robot arm's joint angles from RGB-D cameras, built on Open3D."""

from o3dtrack.errors import ConfigError, JointLimitError, O3dTrackError, RecordingError

__version__ = "0.2.0"

__all__ = ["ConfigError", "JointLimitError", "O3dTrackError", "RecordingError", "__version__"]
