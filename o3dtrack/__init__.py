"""o3dtrack: track a robot arm's joint angles from RGB-D cameras, built on Open3D.

The objects a script needs are here, each imported when first used (so that ``import o3dtrack``
stays light, and the command line starts fast)::

    import o3dtrack as o3t

    arm = o3t.load_arm()                                   # the bundled uArm Swift Pro
    camera = o3t.Camera.load("calib/left.json", arm)
    model = o3t.load_model("models/graph-left", arm)
    with o3t.open_source("data/test/left") as source:
        run = o3t.track_source(source, o3t.tracker_for(model, [camera]), "track.csv",
                               smoother=model.smoother_)

The layers below (``o3dtrack.arm``, ``io``, ``sim``, ``vision``, ``estimators``, ``tracking``,
``report``) hold the rest; the docs' architecture page says what each holds.
"""

from importlib import import_module

from o3dtrack.errors import (
    CalibrationError,
    ConfigError,
    JointLimitError,
    ModelError,
    O3dTrackError,
    RecordingError,
)

#: Each public name and the module that defines it. The version too is read when first asked
#: for: importlib.metadata is slow to import, and the command line takes over Ctrl-C and SIGTERM
#: only once this package has loaded.
_EXPORTS = {
    "__version__": "o3dtrack.runtime.version",
    "ArmModel": "o3dtrack.arm.model",
    "load_arm": "o3dtrack.arm.loader",
    "Recording": "o3dtrack.io.recording",
    "open_source": "o3dtrack.io.sources",
    "simulate_run": "o3dtrack.sim.simulate",
    "Calibration": "o3dtrack.vision.calibration",
    "calibrate_camera": "o3dtrack.vision.calibration",
    "refine_calibration": "o3dtrack.vision.refine",
    "Camera": "o3dtrack.vision.camera",
    "GraphModel": "o3dtrack.tracking.models",
    "CnnModel": "o3dtrack.tracking.models",
    "load_model": "o3dtrack.tracking.models",
    "training_runs": "o3dtrack.tracking.chain",
    "train_graph": "o3dtrack.tracking.chain",
    "train_cnn": "o3dtrack.tracking.chain",
    "track_recordings": "o3dtrack.tracking.chain",
    "tracker_for": "o3dtrack.tracking.trackers",
    "track_source": "o3dtrack.tracking.loop",
    "Monitor": "o3dtrack.tracking.monitor",
    "Thresholds": "o3dtrack.tracking.monitor",
    "SequentialTest": "o3dtrack.tracking.monitor",
    "alarm_rule": "o3dtrack.tracking.monitor",
    "RobotLog": "o3dtrack.tracking.monitor",
    "evaluate_track": "o3dtrack.report.metrics",
}

__all__ = ["CalibrationError", "ConfigError", "JointLimitError", "ModelError", "O3dTrackError",
           "RecordingError", "__version__", *_EXPORTS]


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'o3dtrack' has no attribute {name!r}")
    value = getattr(import_module(module), "VERSION" if name == "__version__" else name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)
