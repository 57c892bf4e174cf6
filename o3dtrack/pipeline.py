"""The trackers: a calibrated camera's arm mask -> cloud in the robot frame -> a fitted model's
estimate (graph fit + correction, or the sparse CNN).

A :class:`Camera` is what a calibration gives: cam2robot and the arm mask. A tracker binds a
fitted model (``o3dtrack.models``) to a camera; :func:`make_tracker` picks the tracker of the
model's kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from o3dtrack.cloud import MIN_ARM_POINTS, arm_cloud


def camera_mode(intrinsic):
    """(width, height, fx, fy, cx, cy) of an intrinsic.json dictionary (width and height None
    where it lacks them), what :meth:`Camera.check` compares each frame with."""
    from o3dtrack.io.recording import K_from_intrinsic

    K = K_from_intrinsic(intrinsic)
    size = [int(intrinsic[k]) if k in intrinsic else None for k in ("width", "height")]
    return (*size, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


@dataclass
class TrackResult:
    """One frame's estimate: angles (3,) radians, tool (3,) metres, or a status other than 'ok';
    ``cameras`` names the cameras whose clouds it fused ('+'-joined), where it fused several;
    ``filter_step`` is the online filter's step that gave it (``o3dtrack.smoothing.FilterStep``;
    None for an estimate not filtered), which the monitor puts the robot's state through."""

    status: str
    angles: np.ndarray | None = None
    tool: np.ndarray | None = None
    residual: float | None = None
    cameras: str | None = None
    filter_step: object = field(default=None, compare=False, repr=False)

    @classmethod
    def from_angles(cls, angles, arm, residual=None):
        """An 'ok' result of estimated angles (3,), radians: clipped to the arm's limits, with
        the tool position they give."""
        angles = np.clip(angles, arm.limits[:, 0], arm.limits[:, 1])
        return cls("ok", angles, arm.tool_from_angles(angles), residual)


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
        from o3dtrack.background import ArmMask, KMeansBackground
        from o3dtrack.calibrate import Calibration, CalibrationError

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
            from o3dtrack.calibrate import CalibrationError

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


#: Points of a cloud that :func:`unexplained` looks at (evenly spaced), enough for its share.
UNEXPLAINED_POINTS = 200


def unexplained(arm, points, angles):
    """The share of a cloud (robot frame, less the base zone) farther from the posed arm's
    moving links than twice the link's tube radius: points that are not on the arm where the
    estimate puts it (a hand over the arm, a wrong fit)."""
    from o3dtrack.graphfit import SEGMENT_EDGE, moving_segments
    from o3dtrack.kernels import off_tubes

    zone = arm.base_zone()
    return float(off_tubes(np.asarray(points), max(1, len(points) // UNEXPLAINED_POINTS),
                           moving_segments(arm, angles), arm.link_radii[SEGMENT_EDGE],
                           np.array((0.0, 0.0, 0.0) if zone is None else zone, float)))


class _Tracker:
    """What both trackers share: a frame's cloud from the camera, ``track`` = its cloud and
    ``estimate(cloud(frame))``; subclasses give ``estimate(points) -> TrackResult``."""

    def __init__(self, model, camera):
        self.model, self.camera, self.arm = model, camera, model.arm

    def cloud(self, frame):
        return self.camera.cloud(frame)

    def track(self, frame):
        """A frame's arm cloud (None when the frame has no depth at all) and its estimate."""
        if not (frame.depth > 0).any():
            return None, TrackResult("no_depth")
        points = self.cloud(frame)
        return points, self.estimate(points)

    def reset(self):
        """Forget the previous frames (a new run starts)."""


class GraphTracker(_Tracker):
    """Frame-by-frame tracking with the graph fit (warm-started) and its learnt correction.

    Parameters
    ----------
    model : o3dtrack.models.GraphModel, fitted
    camera : Camera
    """

    def __init__(self, model, camera):
        super().__init__(model, camera)
        self.fitter = model.fitter(viewpoint=camera.cam2robot[:3, 3])

    def reset(self):
        self.fitter.reset()

    def raw(self, points):
        """The uncorrected fit of a cloud (robot frame), or None when too few points."""
        fit = self.fitter.fit_cloud(points) if len(points) >= MIN_ARM_POINTS else None
        if fit is None:
            self.fitter.reset()
        return fit

    def correct(self, fit):
        """A TrackResult from a GraphFit: corrected, clipped to the limits, with the tool point."""
        return TrackResult.from_angles(self.model.correct(fit.angles), self.arm, fit.residual)

    def estimate(self, points):
        """A TrackResult from a cloud (robot frame)."""
        fit = self.raw(points)
        return TrackResult("no_arm") if fit is None else self.correct(fit)


class CnnTracker(_Tracker):
    """Frame-by-frame tracking with the sparse CNN.

    Parameters
    ----------
    model : o3dtrack.models.CnnModel, fitted
    camera : Camera
    backend : {'native', 'spconv'}
        The sparse layers that run the network: o3dtrack's own, or spconv's (same weights).
    """

    def __init__(self, model, camera, backend="native"):
        super().__init__(model, camera)
        net = model.net_
        if backend == "spconv":
            from o3dtrack.cnn.spconv_backend import SpconvArmNet

            net = SpconvArmNet(net).eval()
        elif backend != "native":
            raise ValueError(f"Expected backend 'native' or 'spconv', got {backend!r}")
        self.net, self.coder = net, model.coder_

    def estimate(self, points):
        """A TrackResult from a cloud (robot frame)."""
        import torch

        if len(points) < MIN_ARM_POINTS:
            return TrackResult("no_arm")
        x, headings = self.coder.inputs([points])
        with torch.inference_mode():
            out = self.net(x).numpy()
        return TrackResult.from_angles(self.coder.angles(out, headings)[0], self.arm)


def make_tracker(model, camera, *, cnn_backend="native"):
    """The tracker of a fitted model's kind for one camera."""
    if model.kind == "graph":
        return GraphTracker(model, camera)
    return CnnTracker(model, camera, backend=cnn_backend)


def clouds_from_recording(recording, camera, *, progress=None):
    """Every frame's arm cloud in the robot frame, with the robot state at the frame.

    Returns
    -------
    clouds : list of ndarray, each (n_i, 3), float32, metres
    angles : ndarray, shape (n, 3), radians (NaN outside the robot log)
    """
    truth, _ = recording.state_at()
    clouds = []
    for i in range(len(recording)):
        clouds.append(camera.cloud(recording.frame(i, mask=False, color=False)).astype(np.float32))
        if progress is not None:
            progress(i + 1)
    return clouds, np.radians(truth)


def training_frames(clouds, angles, *, every=1):
    """Indices of the frames to train on: a robot state and an arm the trackers would accept
    (at least ``MIN_ARM_POINTS`` points), every ``every``-th of them."""
    has_arm = np.array([len(c) >= MIN_ARM_POINTS for c in clouds], bool)
    return np.flatnonzero(np.isfinite(angles).all(axis=1) & has_arm)[::every]


def training_set(runs, *, every=1, sources=False):
    """The CNN's training set from several runs, each (clouds, angles): the clouds of the
    :func:`training_frames` of every run, in order, and their angles (n, 3); with ``sources``
    also the run each came from (n,), for ``CnnModel.fit``."""
    clouds, angles, of = [], [], []
    for k, (run_clouds, run_angles) in enumerate(runs):
        use = training_frames(run_clouds, run_angles, every=every)
        clouds += [run_clouds[i] for i in use]
        angles.append(np.asarray(run_angles)[use])
        of.append(np.full(len(use), k))
    angles = np.concatenate(angles) if angles else np.empty((0, 3))
    if sources:
        return clouds, angles, np.concatenate(of) if of else np.empty(0, int)
    return clouds, angles


def bending_links(arm, clouds, angles, poses=None, sources=None, *, shape=None, log=None):
    """Each training cloud's points labelled with the moving link they lie on, for the CNN's
    bending augmentation (``TrainConfig.bend_deg``): the links of an arm shape
    (``ArmShape.link_labels``), learned from the clouds themselves (``ArmShape.learn``, each
    cloud seen from its camera: ``poses`` the cameras' cam2robot (k, 4, 4), ``sources`` (n,) the
    camera of each cloud, as ``training_set`` gives them) unless ``shape`` is given.

    Returns
    -------
    links : list of ndarray (n_i,) of int, or None
        None, with a line to ``log``, when the clouds are too few to learn the shape from: they
        are then trained on unbent.
    shape : ArmShape or None
    """
    from o3dtrack.shape import ArmShape, ShapeError

    if shape is None:
        viewpoints = np.asarray(poses, float)[:, :3, 3][sources]
        try:
            shape = ArmShape.learn(arm, clouds, angles, viewpoints)
        except ShapeError as exc:
            if log is not None:
                log(f"the training clouds are not bent: {exc}")
            return None, None
    return [shape.link_labels(c, a) for c, a in zip(clouds, angles)], shape


def calibrate_camera(recordings, arm, output, *, background=None, poses_deg=None, frames=30,
                     max_residual=None, training=None, log=None):
    """Calibrate one camera and write its calibration file, with its background subtractor
    beside it (the paper's order: record, fit the background, calibrate).

    Parameters
    ----------
    recordings : list of o3dtrack.io.Recording
        Recordings of the arm held still in known poses.
    arm : o3dtrack.robot.ArmModel
    output : str or Path
        The calibration file to write.
    background : str or Path, optional
        A training recording to fit the background subtractor on, or a fitted one (.npz).
        Without it the arm is segmented by geometry.
    poses_deg : list of (3,), optional
        The pose held in each recording (default: the still stretches of its robot log).
    frames : int
        Frames averaged per pose.
    max_residual : float, metres, optional
        Largest acceptable fit residual (default: the links' fitted thickness).
    training : str or Path, optional
        The camera's training run: some of its frames join the holds as poses
        (``calibrate_recordings``).
    log : callable(str) or None

    Returns
    -------
    o3dtrack.calibrate.Calibration
    """
    from pathlib import Path

    from o3dtrack.background import KMeansBackground
    from o3dtrack.calibrate import calibrate_recordings
    from o3dtrack.io.recording import Recording

    model = None
    if background is not None:
        if Path(background).suffix == ".npz":
            model = KMeansBackground.load(background)
        else:
            if log is not None:
                log(f"fitting the background subtractor on {background} ...")
            model = KMeansBackground().fit(Recording(background))
    calib = calibrate_recordings(recordings, arm, poses_deg=poses_deg, background=model,
                                 frames=frames, max_residual=max_residual,
                                 training=None if training is None else Recording(training))
    calib.save(output, background=model)
    return calib


#: Training frames the refinement reads (spread over the run) and points per frame it fits.
REFINE_FRAMES, REFINE_POINTS = 300, 300


def refine_calibration(calib_path, recording, arm, *, output=None, frames=REFINE_FRAMES,
                       progress=None, log=None):
    """Refine a calibration over a training run (``o3dtrack.refine``) and write it.

    Parameters
    ----------
    calib_path : str or Path
        A calibration with its background subtractor beside it.
    recording : o3dtrack.io.Recording
        The training run of the same camera, with its robot log.
    output : str or Path, optional
        Where to write the refined calibration (default: over ``calib_path``).
    frames : int
        Training frames used, spread over the run.
    progress : callable(done, total) or None
        Called as the frames are read.

    Returns
    -------
    (Calibration, o3dtrack.refine.Refinement)

    Raises
    ------
    o3dtrack.refine.RefineError
        When the run has too few frames with the arm and a robot state.
    """
    import shutil
    from pathlib import Path

    from o3dtrack.calibrate import Calibration, depth_noise
    from o3dtrack.cloud import arm_cloud, check_transform
    from o3dtrack.graphfit import GraphFitter
    from o3dtrack.refine import RefineError, refine_pose, table_points

    calib = Calibration.load(calib_path)
    camera = Camera.load(calib_path, arm)
    truth, _ = recording.state_at()
    known = np.flatnonzero(np.isfinite(truth).all(axis=1))
    if len(known) < 10:
        raise RefineError(f"{recording.path}: only {len(known)} frames within the robot log; "
                          "refining needs the training run with its robot_state.csv")
    index = known[np.linspace(0, len(known) - 1, min(frames, len(known))).astype(int)]
    plain = GraphFitter(arm)
    clouds = []
    for k, i in enumerate(index):
        clouds.append(plain.link_points(camera.cloud(recording.frame(i, mask=False, color=False))))
        if progress is not None:
            progress(k + 1, len(index))
    first = recording.frame(int(index[0]), mask=False, color=False)
    table = table_points(arm_cloud(first, first.depth > 0, camera.cam2robot, flying=False), arm)
    if log is not None:
        log(f"refining over {len(index)} frames of {recording.path} ...")
    result = refine_pose(arm, clouds, np.radians(truth[index]), camera.cam2robot[:3, 3],
                         table=table, frames=len(index), max_points=REFINE_POINTS)
    refined = result.correction @ camera.cam2robot
    U, _, Vt = np.linalg.svd(refined[:3, :3])  # orthonormal to 1e-9, as the SPEC asks
    refined[:3, :3] = U @ Vt
    check_transform(refined)
    depth = np.median(np.concatenate([(c - refined[:3, 3]) @ refined[:3, :3] for c in clouds
                                      if len(c)])[:, 2])
    noise = depth_noise(depth, float(recording.K[0, 0]))
    calib.cam2robot = refined
    calib.details["refined"] = {
        "recording": str(recording.path), "frames": result.frames, "points": result.points,
        "rounds_run": result.rounds, "spread_mm": round(result.residual * 1000, 3),
        "depth_noise_mm": round(noise * 1000, 3), "shape_noise_mm": round(result.shape.noise * 1000, 3),
        "rounds": result.history}
    output = Path(calib_path) if output is None else Path(output)
    if calib.background is not None and output.parent.resolve() != Path(calib_path).parent.resolve():
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(calib.background_path(), output.parent / calib.background)
    calib.save(output)
    return calib, result
