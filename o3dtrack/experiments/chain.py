"""The whole chain on a simulated rig, into one folder: simulate the runs, calibrate each camera
(and refine it over its training run), train models, track a run and score it against the
simulator's truth.

The demo (:mod:`o3dtrack.experiments.demo`) and the held-out generalisation runs
(:mod:`o3dtrack.experiments.generalise`) are both made of these steps, and each step is the
library call a user makes on a real rig (:mod:`o3dtrack.tracking.chain`). The folder holds::

    data/<run>/<camera>/     the simulated recordings (``simulate``)
    calib/<camera>.json      each camera's calibration, its background subtractor beside it
    tracks/<name>.csv        the tracked runs
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from o3dtrack.errors import CalibrationError, RefineError, ShapeError
from o3dtrack.io.recording import Recording
from o3dtrack.report.metrics import run_errors
from o3dtrack.sim.simulate import simulate_run
from o3dtrack.tracking.chain import track_recordings, train_cnn, train_graph, training_runs
from o3dtrack.vision.calibration import Calibration, calibrate_camera, pose_error, workspace_error
from o3dtrack.vision.camera import Camera
from o3dtrack.vision.refine import refine_calibration

CAMERAS = ("left", "right")
#: What a camera's calibration may be refused for on an unseen rig: the arm seen too little in
#: the holds, too few training frames to refine it over, or a shape that cannot be learned.
REFUSALS = (CalibrationError, RefineError, ShapeError)


@dataclass(frozen=True)
class SimRun:
    """A simulated run, as ``simulate --trajectory KIND`` makes it.

    Attributes
    ----------
    kind : {'grid', 'squares', 'wander', 'hold'}
    speed : float
        The motion played this many times faster.
    frames : int or None
        The first ``frames`` frames of it (None: all of it).
    fps : float
    seed : int
        Seeds the noise and clock jitter.
    motion_seed : int
        Draws the poses of a 'wander' run.
    """

    kind: str
    speed: float = 1.0
    frames: int | None = None
    fps: float = 6.0
    seed: int = 0
    motion_seed: int = 0


@dataclass
class CameraCalibration:
    """One camera's calibration against the simulator's true camera pose.

    Attributes
    ----------
    camera : Camera
    residual_mm : float
        The calibration's own fit residual.
    rotation_deg, origin_mm : float
        Its rotation error and the robot origin's displacement.
    worst_mm : float
        The largest displacement of a point of the working space (``pose_error``).
    mean_mm : float
        The mean displacement of the arm's key points over its joint space
        (``workspace_error``): the error it puts on a tracked position.
    held : (float, float) or None
        Rotation (degrees) and mean displacement (mm) of the holds' calibration, before it was
        refined over the training run (None: not refined).
    refined_frames : int or None
        Training frames the refinement used.
    """

    camera: Camera
    residual_mm: float
    rotation_deg: float
    origin_mm: float
    worst_mm: float
    mean_mm: float
    held: tuple | None = None
    refined_frames: int | None = None


class SimulatedRig:
    """The chain's steps on one simulated arm and rig, writing into ``out``.

    Parameters
    ----------
    out : str or Path
    arm : o3dtrack.arm.model.ArmModel
    cameras : sequence of str
        The rig's cameras to simulate and calibrate.
    scene : dict, optional
        ``simulate_run``'s scene options: ``arm_variant``, ``variant_seed``, ``rig``,
        ``rig_seed``, ``scene_seed``.
    log : callable(str) or None
    progress : callable(description, done, total) or None
    """

    def __init__(self, out, arm, *, cameras=CAMERAS, scene=None, log=None, progress=None):
        self.out, self.arm, self.cameras = Path(out), arm, tuple(cameras)
        self.scene = dict(scene or {})
        self.log = log or (lambda line: None)
        self.progress = progress
        self.calibrations, self.refusals = {}, {}
        self._runs = {}

    def path(self, run, camera):
        """The recording of ``camera`` in the simulated run named ``run``."""
        return self.out / "data" / run / camera

    def recording(self, run, camera):
        return Recording(self.path(run, camera))

    def _report(self, description):
        if self.progress is None:
            return None
        return lambda done, total: self.progress(description, done, total)

    # ------------------------------------------------------------------ steps
    def simulate(self, runs, *, keep=False):
        """Simulate each named run (``runs``: name -> SimRun) from every camera; with ``keep``,
        a run whose recordings are all there already is kept as it is."""
        for name, run in runs.items():
            folder = self.out / "data" / name
            if keep and all((folder / c / "frames.csv").is_file() for c in self.cameras):
                self.log(f"   {folder}: already there, kept")
                continue
            report = simulate_run(folder, run.kind, self.arm, frames=run.frames, speed=run.speed,
                                  fps=run.fps, seed=run.seed, motion_seed=run.motion_seed,
                                  cameras=self.cameras,
                                  overwrite=True, progress=self._report(f"simulate {name}"),
                                  **self.scene)
            self.log(f"   {folder}: {report.frames} frames x {len(self.cameras)} cameras, "
                     f"{report.frames_per_second:.0f} frames/s per camera")

    def calibrate(self, hold="hold", train="train", *, refine=True, refusals=False, keep=False):
        """Calibrate each camera on the ``hold`` run, its background subtractor fitted on the
        ``train`` run, and with ``refine`` refined over it (``calibrate --background --refine``).

        With ``refusals``, a camera whose calibration is refused (:data:`REFUSALS`) is left out,
        its reason in ``self.refusals``; otherwise the refusal is raised. With ``keep``, a
        camera's calibration already in ``out/calib`` is read as it is. Returns
        ``self.calibrations``: camera name -> CameraCalibration.
        """
        for cam in self.cameras:
            truth = self.recording(hold, cam).cam2robot
            output = self.out / "calib" / f"{cam}.json"
            if keep and output.is_file():
                camera = Camera.load(output, self.arm)
                rotation, origin, worst = pose_error(camera.cam2robot, truth)
                self.calibrations[cam] = CameraCalibration(
                    camera, Calibration.load(output).residual_mm, rotation, origin * 1000,
                    worst * 1000, workspace_error(camera.cam2robot, truth, self.arm) * 1000)
                self.log(f"   {output}: already there, kept")
                continue
            try:
                calib = calibrate_camera([self.recording(hold, cam)], self.arm, output,
                                         background=self.path(train, cam),
                                         training=self.path(train, cam) if refine else None)
                held = refined_frames = None
                if refine:
                    held = (pose_error(calib.cam2robot, truth)[0],
                            workspace_error(calib.cam2robot, truth, self.arm) * 1000)
                    calib, _ = refine_calibration(
                        output, self.recording(train, cam), self.arm,
                        progress=self._report(f"refine {cam}: read frames"))
                    refined_frames = calib.details["refined"]["frames"]
            except REFUSALS as exc:
                if not refusals:
                    raise
                self.refusals[cam] = str(exc)
                self.log(f"   {cam}: calibration refused: {exc}")
                continue
            rotation, origin, worst = pose_error(calib.cam2robot, truth)
            self.calibrations[cam] = result = CameraCalibration(
                Camera.load(output, self.arm), calib.residual_mm, rotation, origin * 1000,
                worst * 1000, workspace_error(calib.cam2robot, truth, self.arm) * 1000, held,
                refined_frames)
            if held is not None:
                self.log(f"   {cam}: calibration {held[0]:.2f} deg / {held[1]:.1f} mm held, "
                         f"{result.rotation_deg:.2f} deg / {result.mean_mm:.1f} mm refined over "
                         f"{refined_frames} training frames")
        return self.calibrations

    def training_runs(self, run="train"):
        """Each calibrated camera's training run (``o3dtrack.tracking.chain.training_runs``), read once."""
        if run not in self._runs:
            cams = list(self.calibrations)
            self._runs[run] = dict(zip(cams, training_runs(
                [self.path(run, c) for c in cams], [self.calibrations[c].camera for c in cams],
                self.arm, progress=self.progress)))
        return self._runs[run]

    def _cameras(self, cams):
        return [self.calibrations[c].camera for c in cams]

    def train_graph(self, cams, *, members=None, progress=None, **options):
        """A graph model of one camera, or of several fused (``o3dtrack.tracking.chain.train_graph``)."""
        runs = self.training_runs()
        return train_graph([runs[c] for c in cams], self._cameras(cams), self.arm,
                           members=members, progress=progress, **options)

    def train_cnn(self, cams, config, *, every=1, fused=False, progress=None):
        """The CNN of the cameras' clouds, and with ``fused`` of their clouds fused
        (``o3dtrack.tracking.chain.train_cnn``)."""
        runs = self.training_runs()
        return train_cnn([runs[c] for c in cams], self._cameras(cams), self.arm, config,
                         every=every, fused=fused, progress=progress,
                         log=lambda line: self.log(f"   {line}"))

    def track(self, model, cams, run, name, *, on_frame=None, progress=None):
        """Track the cameras' recordings of ``run`` with ``model`` (offline smoothed) into
        ``tracks/<name>.csv``. Returns the TrackRun."""
        return track_recordings([self.path(run, c) for c in cams], model, self._cameras(cams),
                                self.out / "tracks" / f"{name}.csv", on_frame=on_frame,
                                progress=progress)

    def score(self, track, run, camera, select=None):
        """Table 3 metrics of a TrackRun against the robot log of ``camera``'s recording of
        ``run`` (``select``: the frames to score)."""
        return run_errors(track, self.recording(run, camera), self.arm, select)
