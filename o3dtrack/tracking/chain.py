"""The chain a user runs, one function a step, as the command line, the demo and the
benchmarks all run it: the training runs read through their cameras, a graph model or a CNN
trained on them (one camera, or several as one observer), and a recording tracked with a model.

Each step takes the calibrated cameras (:class:`o3dtrack.vision.camera.Camera`) in the order of
the recordings; with several, the model tracks their clouds fused (:mod:`o3dtrack.tracking.fusion`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from o3dtrack.io.matching import source_for
from o3dtrack.io.recording import Recording
from o3dtrack.io.sources import FolderSource
from o3dtrack.tracking.fusion import fit_fused_cnn, fit_fused_graph
from o3dtrack.tracking.loop import track_source
from o3dtrack.tracking.models import CnnModel, GraphModel
from o3dtrack.tracking.trackers import tracker_for
from o3dtrack.tracking.training import bending_links, clouds_from_recording, training_set


class TrainingRun(NamedTuple):
    """One camera's training recording read through its calibration.

    Attributes
    ----------
    recording : o3dtrack.io.recording.Recording
    clouds : list of ndarray (n_i, 3), float32, metres, robot frame
        Each frame's arm cloud.
    angles : ndarray, shape (n, 3), radians
        The robot's state at each frame, NaN where the log cannot be trusted.
    """

    recording: Recording
    clouds: list
    angles: np.ndarray


def training_runs(recordings, cameras, arm, *, progress=None, log=None):
    """Each training recording's arm clouds through its camera, with the robot's state.

    A state the log gives outside the arm's joint limits, or in a gap of the log (over
    ``Recording.log_gap_s`` without a row), would teach the model a wrong pose: it is NaN, so
    not trained on, and how many there are is said to ``log``.

    Parameters
    ----------
    recordings : list of Recording or path
    cameras : list of Camera
        The camera of each recording, in order.
    arm : o3dtrack.arm.model.ArmModel
    progress : callable(description, done, total) or None
    log : callable(str) or None

    Returns
    -------
    list of TrainingRun
    """
    log = log or (lambda line: None)
    runs = []
    for recording, camera in zip(recordings, cameras):
        rec = recording if isinstance(recording, Recording) else Recording(recording)
        label = f"clouds of {rec.path.name}"
        clouds, angles = clouds_from_recording(
            rec, camera, progress=None if progress is None else
            (lambda done, label=label, total=len(rec): progress(label, done, total)))
        logged = np.isfinite(angles).all(axis=1)
        outside = logged & ~arm.within_limits(np.nan_to_num(angles))
        if outside.any():
            angles[outside] = np.nan
            log(f"{rec.path / 'robot_state.csv'}: {int(outside.sum())} frames' states lie outside "
                "the arm's joint limits; not trained on")
        gaps = int(rec.in_log_gaps().sum())  # Recording.state_at leaves them NaN
        if gaps:
            log(f"{rec.path / 'robot_state.csv'}: {gaps} frames fall in gaps of the log (over "
                f"{rec.log_gap_s():.2f} s without a row); not trained on")
        runs.append(TrainingRun(rec, clouds, angles))
    return runs


def train_graph(runs, cameras, arm, *, members=None, progress=None, log=None, **options):
    """A graph model trained on one camera's run, or on several cameras' clouds of one run
    fused (:func:`o3dtrack.tracking.fusion.fit_fused_graph`, with ``members`` the cameras' own
    models where they are trained already).

    Parameters
    ----------
    runs : list of TrainingRun
    cameras : list of Camera
    arm : o3dtrack.arm.model.ArmModel
    options
        ``GraphModel``'s parameters (``n_kmeans``, ``shape``, ``correction``, ...).
    progress : callable(done) or None
        Called as the graph is fitted frame after frame.
    log : callable(str) or None
        Told each step as it starts.

    Returns
    -------
    GraphModel
    """
    model = GraphModel(arm, **options)
    if len(runs) > 1:
        return fit_fused_graph(model, list(runs), [c.cam2robot for c in cameras],
                               members=members, progress=progress, log=log)
    run, camera = runs[0], cameras[0]
    return model.fit(run.clouds, run.angles, timestamps=run.recording.timestamps,
                     viewpoint=camera.cam2robot[:3, 3], progress=progress, log=log)


@dataclass
class CnnTraining:
    """What :func:`train_cnn` trained.

    Attributes
    ----------
    cameras : CnnModel
        The network of the cameras' own clouds (one network serves them all: the clouds are in
        the robot frame).
    frames : int
        The training clouds (every ``every``-th usable frame of the runs).
    fused : CnnModel or None
        With ``fused``: the network of their clouds fused, with the cameras' network as a member
        per camera, which the fused tracker runs on each camera's own cloud.
    """

    cameras: CnnModel
    frames: int
    fused: CnnModel | None = None

    @property
    def model(self):
        """The model to track with: the fused one where there is one."""
        return self.fused if self.fused is not None else self.cameras


def train_cnn(runs, cameras, arm, config=None, *, every=1, fused=False, smoother=True,
              progress=None, log=None):
    """The sparse 3D CNN trained on the training runs' clouds, and with ``fused`` one more on
    their clouds fused frame by frame, started from the first.

    Parameters
    ----------
    runs : list of TrainingRun
    cameras : list of Camera
    arm : o3dtrack.arm.model.ArmModel
    config : o3dtrack.estimators.cnn.train.TrainConfig, optional
        With ``bend_deg`` other than 0, the clouds are bent in training about the links of an arm
        shape learned from them (``o3dtrack.tracking.training.bending_links``).
    every : int
        Train on every ``every``-th usable frame.
    fused : bool
        Also train the network of the runs' clouds fused (two or more runs of one rig).
    smoother : bool
        Fit the cameras' network's Kalman smoother and divergence tail over the first run (a
        fused model's members do not use them).
    progress : callable(epoch, step, steps, loss, planned) or None
        Each training's steps (see ``o3dtrack.estimators.cnn.train.train_cnn``); the fused
        network's training starts again from epoch 0.
    log : callable(str) or None

    Returns
    -------
    CnnTraining

    Raises
    ------
    KeyboardInterrupt
        When the cameras' network's training was interrupted and ``fused`` asks for the second:
        half a fused model, and not the half that tracks fused clouds.
    """
    log = log or (lambda line: None)
    if fused and len(runs) < 2:
        raise ValueError("a fused network needs two or more cameras' training runs")
    clouds, angles, sources = training_set([(r.clouds, r.angles) for r in runs], every=every,
                                           sources=True)
    poses = [c.cam2robot for c in cameras]
    links = shape = None
    if config is None or config.bend_deg != 0:
        log("learning the arm's shape from the training clouds, to bend them")
        links, shape = bending_links(arm, clouds, angles, poses, sources, log=log)
    first = runs[0]
    if fused:
        log("the network of each camera's own clouds")
    model = CnnModel(arm, config=config).fit(
        clouds, angles, sources=sources, links=links, progress=progress, log=log,
        run=(first.clouds, first.recording.timestamps, first.angles) if smoother else None)
    result = CnnTraining(model, len(clouds))
    if fused:
        if model.training_["stopped"].startswith("interrupted"):
            raise KeyboardInterrupt
        log("the network of the clouds fused")
        members = [model.for_camera(k, pose[:3, 3]) for k, pose in enumerate(poses)]
        result.fused = fit_fused_cnn(CnnModel(arm, config=config), list(runs), poses, members,
                                     every=every, shape=shape, progress=progress, log=log)
    return result


def track_recordings(recordings, model, cameras, output, *, smooth="offline", on_frame=None,
                     progress=None):
    """Track recordings with a fitted model into ``output``: one camera's, or several cameras'
    of one run fused, matched to the first's frame times.

    Parameters
    ----------
    recordings : list of Recording or path
    model : GraphModel or CnnModel
    cameras : list of Camera
        The camera of each recording.
    output : str or Path
        The CSV to write (its folder is made).
    smooth : {'offline', 'online', 'none'}
    on_frame, progress
        As ``o3dtrack.tracking.loop.track_source`` takes them.

    Returns
    -------
    o3dtrack.tracking.loop.TrackRun
    """
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    paths = [r.path if isinstance(r, Recording) else r for r in recordings]
    with source_for([FolderSource(p) for p in paths]) as source:
        return track_source(source, tracker_for(model, cameras), output,
                            smoother=model.smoother_, smooth=smooth, on_frame=on_frame,
                            progress=progress)


def normal_run_errors(tracker, recordings, arm, *, progress=None):
    """A model's estimates of a normal run (one recording per camera; no fault), each screened
    as the monitor screens it, against the run's robot log: the true poses, the errors
    (estimate minus truth) and the fit residuals (NaN where none), radians and metres, of the
    frames with a trusted estimate and a state."""
    from o3dtrack.io.matching import recording_steps
    from o3dtrack.tracking.monitor import Monitor

    recordings = [r if isinstance(r, Recording) else Recording(r) for r in recordings]
    truth, _ = recordings[0].state_at()
    screen = Monitor(arm, None, None)
    tracker.reset()
    results = []
    for k, step in enumerate(recording_steps(recordings)):
        points, raw = tracker.track(step)
        results.append(screen.screen(raw, points))
        if progress is not None:
            progress(k + 1)
    return estimate_errors(results, truth)


def estimate_errors(results, truth_deg):
    """The trusted estimates among ``results`` against the true states ``truth_deg`` (one per
    result, degrees; NaN or None where none): the true poses, the errors (estimate minus truth)
    and the fit residuals (NaN where none), radians and metres."""
    poses, errors, residuals = [], [], []
    for result, truth in zip(results, truth_deg):
        if result.status != "ok" or truth is None or not np.isfinite(truth).all():
            continue
        pose = np.radians(truth)
        poses.append(pose)
        errors.append(np.asarray(result.angles) - pose)
        residuals.append(np.nan if result.residual is None else result.residual)
    return np.array(poses).reshape(-1, 3), np.array(errors).reshape(-1, 3), np.array(residuals)


def calibrate_monitor(runs, arm):
    """The error scale (``o3dtrack.estimators.errormap.ErrorScale``) the monitor's sequential
    test weighs frames against, learned from normal runs' errors (each a
    :func:`normal_run_errors` triple): a run the model was not trained on, so its errors are
    those of the runs it will watch."""
    from o3dtrack.errors import MonitorError
    from o3dtrack.tracking.models import fit_error_scale

    poses, errors, residuals = (np.concatenate(parts) for parts in zip(*runs))
    scale = fit_error_scale(arm, poses + errors, poses, residuals)
    if scale is None:
        raise MonitorError(f"only {len(poses)} frames of the normal run with a trusted estimate "
                           "and a robot state; too few to learn the monitor's errors from")
    return scale
