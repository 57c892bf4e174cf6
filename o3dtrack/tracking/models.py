"""Models: what is learned from a training run, and the model directory that stores it (its files
are on the docs' file formats page, ``docs/formats.md``).

A model directory holds ``manifest.json`` (kind, o3dtrack version, configuration, training
metrics), the Kalman model of the angles in ``kalman.json``, and the kind's weights: a graph model
its correction in ``correction.npz``, a CNN model its network in ``weights.safetensors``. Nothing
in it is pickled, so a model from someone else cannot run code.

Both kinds follow scikit-learn's shape: the constructor stores parameters, ``fit`` learns and
returns ``self``, learned state ends in ``_``. A model knows nothing of cameras: a tracker
(``o3dtrack.tracking.trackers``) binds a fitted model to a calibrated camera.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from o3dtrack.arm.shape import ArmShape
from o3dtrack.errors import ModelError, check_fitted
from o3dtrack.estimators.correction import CORRECTIONS, load_correction
from o3dtrack.estimators.errormap import ErrorMap, ErrorScale
from o3dtrack.estimators.graphfit import SURFACE_SAMPLES, GraphFitter, fit_run
from o3dtrack.estimators.smoothing import KalmanSmoother
from o3dtrack.runtime.version import VERSION
from o3dtrack.tracking.monitor import divergence_tail, screened_run
from o3dtrack.vision.cloud import MIN_ARM_POINTS

MANIFEST = "manifest.json"
SMOOTHER = "kalman.json"
CORRECTION = "correction.npz"
SHAPE = "shape.npz"
ERROR_MAP = "errors.npz"
ERROR_SCALE = "held_out_errors.npz"
#: the folder of a fused model's per-camera models (see ``GraphModel.members_``)
MEMBERS = "members"
WEIGHTS = "weights.safetensors"
KINDS = ("graph", "cnn")
#: Consecutive training frames the smoother's EM sees: enough for the three angles' noise and
#: motion spread, while EM stays a few seconds.
SMOOTHER_FRAMES = 1500
#: Fewer training frames than this, with an arm and a robot state, cannot fit a correction.
MIN_TRAINING_FRAMES = 20
#: A learned-shape fit's seen samples saturate at this multiple of their median gap to the cloud
#: at the true pose in training (``GraphFitter(seen_scale=)``).
SEEN_SCALE = 3.0
#: contiguous parts of a training run whose fits are each corrected by a correction fitted on
#: the others, for the errors the monitor expects of fits it was not fitted on
HELD_OUT_FOLDS = 5
#: The model directory's format, kept in its manifest as ``format``. A directory of a newer
#: format may hold what this code would read wrongly, and is refused. A manifest without the
#: field is of format 0, which may lack a graph model's surface-sample count (it scored
#: :data:`FORMAT0_SURFACE_SAMPLES` a link), seen scale and error map, a CNN's patch (4 voxels)
#: and the divergence tail: each is then read as format 0 had it.
FORMAT = 1
#: The surface samples a link of a format-0 graph model was scored with.
FORMAT0_SURFACE_SAMPLES = 64


def read_manifest(path):
    """The manifest.json of a model directory, as a dict with a known ``kind``."""
    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise ModelError(f"{path}: no {MANIFEST} (not a model directory)") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}/{MANIFEST}: unreadable ({exc})") from None
    if not isinstance(manifest, dict) or "kind" not in manifest:
        raise ModelError(f"{path}/{MANIFEST}: no model kind")
    if manifest["kind"] not in KINDS:
        raise ModelError(f"{path}: unknown model kind {manifest['kind']!r} (expected "
                         f"{' or '.join(KINDS)})")
    try:
        made = int(manifest.get("format", 0))
    except (TypeError, ValueError):
        raise ModelError(f"{path}/{MANIFEST}: format {manifest['format']!r} is not a number") \
            from None
    if made > FORMAT:
        raise ModelError(f"{path}: model format {made} (made by o3dtrack "
                         f"{manifest.get('o3dtrack_version', '?')}), newer than the formats up to "
                         f"{FORMAT} this o3dtrack {VERSION} reads; upgrade o3dtrack to use it")
    return manifest


def _begin_save(path):
    """The model directory, made, its old manifest gone: the manifest, written last, is what
    makes a folder a model, so a save stopped halfway leaves none (not one with mixed files)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / MANIFEST).unlink(missing_ok=True)
    return path


def _write_manifest(path, kind, **fields):
    manifest = {"kind": kind, "format": FORMAT, "o3dtrack_version": VERSION, "input_frame": "robot",
                **fields}
    (Path(path) / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


def _manifest_of(path, kind, manifest=None):
    """(path, manifest) of a model directory of ``kind`` (its manifest, if already read)."""
    path = Path(path)
    manifest = read_manifest(path) if manifest is None else manifest
    if manifest.get("kind") != kind:
        raise ModelError(f"{path}: a {manifest.get('kind')!r} model, not a {kind} model")
    return path, manifest


def fit_smoother(predicted, timestamps, *, truth=None, residuals=None):
    """A KalmanSmoother fitted by EM on a model's predictions over consecutive training frames;
    with the true angles and each prediction's residual, it also learns how far to trust a
    prediction of a given residual (``KalmanSmoother.learn_noise``, over all the frames), and
    with the true angles the offline smoother's noise (``KalmanSmoother.learn_from_truth``).

    Parameters
    ----------
    predicted : ndarray, shape (n, 3), radians, NaN where the model gave none
    timestamps : ndarray, shape (n,), seconds
    truth : ndarray, shape (n, 3), radians, NaN where unknown, optional
    residuals : ndarray, shape (n,), metres, NaN where none, optional
    """

    stamps = np.asarray(timestamps, dtype=float)[:SMOOTHER_FRAMES]
    dt = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1 / 30
    smoother = KalmanSmoother(dt=dt).fit(predicted[:SMOOTHER_FRAMES])
    if truth is not None and residuals is not None:
        smoother.learn_noise(predicted, truth, residuals)
    if truth is not None:
        smoother.learn_from_truth(predicted, truth, residuals, em_frames=SMOOTHER_FRAMES)
    return smoother


def _load_smoother(path):

    file = Path(path) / SMOOTHER
    return KalmanSmoother.load(file) if file.is_file() else None


def _mae_deg(predicted, truth):
    return np.degrees(np.abs(predicted - truth).mean(axis=0)).round(3).tolist()


def _spread_at(model, pose):
    """``model.spread_at``: its error map's spread near ``pose`` where it has one, else its
    spread over all poses."""
    return model.spread if model.error_map_ is None else model.error_map_.spread(pose)


def _divergence_tail(model, predicted, angles, timestamps, residuals, clouds):
    """The divergence the estimate the tracker gives (``predicted`` over the training run of
    ``clouds``, screened as the monitor screens it, before the filter: the monitor judges each
    frame's own estimate) kept under, for the monitor's thresholds
    (``o3dtrack.tracking.monitor.divergence_tail``; None for a run too short to tell)."""

    trusted = screened_run(model.arm, predicted, residuals, clouds)
    return divergence_tail(model.arm, trusted, angles, timestamps, None, residuals)


def _keep_tail(measured, tail):
    measured.pop("train_divergence_tail", None)
    if tail is not None:
        measured["train_divergence_tail"] = tail


def _save_errors(model, path):
    """The model's error map and held-out errors, each file where the model has it."""
    for part, name in ((model.error_map_, ERROR_MAP), (model.error_scale_, ERROR_SCALE)):
        if part is not None:
            part.save(path / name)
        elif (path / name).exists():
            (path / name).unlink()


def _load_errors(model, path):
    """Set the model's error map and held-out errors from their files. A format-0 model may
    have no error map (it weighs its fits by the spread alone), a model saved before 0.4 no
    held-out errors (its monitor judges by thresholds)."""
    model.error_map_ = ErrorMap.load(path / ERROR_MAP) if (path / ERROR_MAP).is_file() else None
    model.error_scale_ = (ErrorScale.load(path / ERROR_SCALE) if (path / ERROR_SCALE).is_file()
                          else None)


def replace_error_scale(path, scale, learned_from):
    """Put ``scale`` into the model directory ``path`` as its held-out errors, in place of those
    of its training run; the manifest's ``monitor_errors`` says where they were learned. Each
    file is written beside the old one and moved over it, so neither is ever left cut short."""
    path = Path(path)
    manifest = read_manifest(path)
    partial = path / f".{ERROR_SCALE}.partial.npz"
    scale.save(partial)
    partial.replace(path / ERROR_SCALE)
    manifest["monitor_errors"] = learned_from
    partial = path / f".{MANIFEST}.partial"
    partial.write_text(json.dumps(manifest, indent=2) + "\n")
    partial.replace(path / MANIFEST)


def held_out_predictions(correction, raw, truth, folds=HELD_OUT_FOLDS):
    """Each fit of a run (``raw``, radians, NaN where none) corrected by a ``correction`` (a key
    of ``CORRECTIONS``) fitted on the run's other contiguous parts (``truth``: the true angles,
    NaN where none): the fits as a model trained without them would correct them. NaN where
    no fit, or where too few frames were left to fit on."""
    raw, truth = np.asarray(raw, float), np.asarray(truth, float)
    fitted = np.isfinite(raw).all(axis=1)
    use = fitted & np.isfinite(truth).all(axis=1)
    out = np.full_like(raw, np.nan)
    part = np.arange(len(raw)) * folds // max(len(raw), 1)
    for k in range(folds):
        train, held = use & (part != k), fitted & (part == k)
        if train.sum() < MIN_TRAINING_FRAMES or not held.any():
            continue
        out[held] = CORRECTIONS[correction]().fit(raw[train], truth[train]).predict(raw[held])
    return out


def fit_error_scale(arm, predicted, truth, residuals=None):
    """The :class:`ErrorScale` of held-out estimates ``predicted`` against ``truth`` (radians),
    or None where too few."""
    return ErrorScale.fit(truth, np.asarray(predicted, float) - np.asarray(truth, float),
                          residuals, ranges=arm.limits[:, 1] - arm.limits[:, 0])


def _spread_deg(error):
    """1.4826 x the median absolute error per angle, degrees: the spread of the errors that a
    fit lost now and then does not inflate."""
    return np.degrees(1.4826 * np.median(np.abs(error), axis=0)).round(4).tolist()


class GraphModel:
    """The graph tracker's model: the graph fit's parameters and its learnt correction.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    n_kmeans, n_graph : int
        Centres the cloud is reduced to, and points along each edge (``GraphFitter``).
    surface_samples : int
        Samples of each link's learned surface the fit scores (``GraphFitter``); a format-0
        model without it was trained with :data:`FORMAT0_SURFACE_SAMPLES`.
    correction : str
        A key of ``o3dtrack.estimators.correction.CORRECTIONS``.
    shape : {'learn', 'tubes', 'mesh'}
        Learn the arm's surface from the training run (``o3dtrack.arm.shape``) and fit against it,
        fit the arm description's link tubes, or fit the meshes of an arm read from a URDF as
        they are.

    Attributes
    ----------
    shape_ : o3dtrack.arm.shape.ArmShape or None
        The learned surface (with shape 'learn'), or the meshes' (with 'mesh').
    graph_radii_ : ndarray or None
        Each graph point's distance to its nearest centre at the true pose, 95th percentile
        over the training run.
    correction_ : fitted correction regressor
    smoother_ : KalmanSmoother or None
        Fitted on the corrected training fits, when ``fit`` had the frame times.
    metrics_ : dict
        Training frames and MAE per angle (degrees), raw and corrected, and the corrected
        errors' robust spread.
    error_map_ : o3dtrack.estimators.errormap.ErrorMap or None
        The corrected fits' errors over the training poses, by which a fused tracker weighs
        this model's estimate at each pose (``spread_at``).
    error_scale_ : o3dtrack.estimators.errormap.ErrorScale or None
        How far off a fit the model was not corrected with may be, by pose and residual:
        learned from the training run's fits each corrected by a correction fitted on the rest
        of the run (:func:`held_out_predictions`), for the monitor's sequential test.
    members_ : list of GraphModel or None
        A model of fused clouds: one model per training camera, each fitted on that camera's
        own clouds; the fused tracker gives each camera the one trained nearest where it stands
        and combines their estimates with its own (:func:`o3dtrack.estimators.combine.combine_estimates`).
    train_predicted_ : ndarray, shape (n, 3), radians
        After ``fit``: the corrected fit of each training frame (NaN where none), which the
        smoother and a fused model's combination are fitted on (not saved).
    train_residual_ : ndarray, shape (n,), metres
        After ``fit``: each training fit's residual (NaN where none), by which the smoother
        learns how far to trust a fit (not saved).
    held_out_predicted_ : ndarray, shape (n, 3), radians
        After ``fit``: each training fit corrected without its part of the run (not saved).
    """

    kind = "graph"

    def __init__(self, arm, *, n_kmeans=40, n_graph=4, surface_samples=SURFACE_SAMPLES,
                 correction="huber", shape="learn"):
        if correction not in CORRECTIONS:
            raise ModelError(f"unknown correction {correction!r} (expected "
                             f"{', '.join(sorted(CORRECTIONS))})")
        if shape not in ("learn", "tubes", "mesh"):
            raise ModelError(f"unknown shape {shape!r} (expected 'learn', 'tubes' or 'mesh')")
        if shape == "mesh" and arm.meshes is None:
            raise ModelError("shape 'mesh' needs an arm read from a URDF with meshes (--arm "
                             "robot.urdf)")
        self.arm, self.n_kmeans, self.n_graph, self.correction = arm, n_kmeans, n_graph, correction
        self.surface_samples = surface_samples
        self.shape = shape
        self.shape_, self.graph_radii_, self.viewpoint_ = None, None, None
        self.seen_scale_, self.members_, self.error_map_ = None, None, None
        self.error_scale_ = None

    @property
    def config(self):
        return {"n_kmeans": self.n_kmeans, "n_graph": self.n_graph,
                "surface_samples": self.surface_samples}

    def fitter(self, viewpoint=None):
        """A new GraphFitter with this model's parameters (each tracker keeps its own, since
        it warm-starts from the previous frame); ``viewpoint`` is the camera's position (robot
        frame; default: the training camera's)."""
        viewpoint = self.viewpoint_ if viewpoint is None else viewpoint
        # past the seen samples' saturation, a point is as far off the arm as a sample the
        # camera did not see: one scale, learned from the run, for both
        extra = {} if self.shape_ is None else {"restart_residual": self.restart_residual_,
                                                "seen_scale": self.seen_scale_,
                                                "outlier_scale": self.seen_scale_}
        return GraphFitter(self.arm, **self.config, shape=self.shape_, graph_radii=self.graph_radii_,
                           viewpoint=viewpoint, **extra)

    def learn_shape(self, clouds, angles, viewpoint, *, views=None):
        """Learn the arm's surface and the graph points' radii from a training run (part of
        :meth:`fit`): sets ``shape_`` and ``graph_radii_``.

        ``views`` (clouds, angles, viewpoints), each cloud one camera's with that camera's
        position, are what the surface is learned from when ``clouds`` are fused from several
        cameras (``viewpoint`` then holds their positions, (k, 3))."""

        plain = GraphFitter(self.arm, **self.config)
        link_points = lambda cs: [plain.link_points(np.asarray(c, float)) for c in cs]  # noqa: E731
        kept = link_points(clouds)
        self.viewpoint_ = np.asarray(viewpoint, float)
        if self.shape == "mesh":
            self.shape_ = ArmShape.from_meshes(self.arm)
        elif views is None:
            self.shape_ = ArmShape.learn(self.arm, kept, angles, viewpoint)
        else:
            view_clouds, view_angles, viewpoints = views
            self.shape_ = ArmShape.learn(self.arm, link_points(view_clouds), view_angles,
                                         viewpoints)
        # the centres' distances from the graph at the true pose, with k-means warm-started
        # frame to frame as the tracker runs it, and how far the surface facing the camera is
        # from the points at the true pose
        distances, gaps = [], []
        scorer = GraphFitter(self.arm, **self.config, shape=self.shape_, viewpoint=viewpoint)
        for k, (points, truth) in enumerate(zip(kept, angles)):
            if len(points) < 2 * self.n_kmeans or not np.isfinite(truth).all():
                plain.reset()
                continue
            centres = plain.reduce(points)
            plain._centres = centres
            distances.append(plain.graph_centre_distances(truth, centres))
            if k % 5 == 0:
                scorer.set_points(points)
                gaps.append(scorer.surface_gap(truth))
        if len(distances) < MIN_TRAINING_FRAMES:
            raise ModelError(f"only {len(distances)} training frames with an arm and a robot "
                             f"state; need at least {MIN_TRAINING_FRAMES} to train")
        self.graph_radii_ = np.percentile(distances, 95, axis=0)
        # a fit farther from the cloud than the true pose nearly ever was may be lost: search
        self.restart_residual_ = float(np.percentile(gaps, 99))
        # a seen sample's typical gap at the true pose is the median gap: a few times it is no
        # longer the fit's error but a sample the camera did not see
        self.seen_scale_ = SEEN_SCALE * float(np.median(gaps))
        return self

    def fit(self, clouds, angles, *, timestamps=None, viewpoint=None, views=None, progress=None,
            log=None):
        """Fit the graph over a training run's clouds and learn the correction against its log.

        Parameters
        ----------
        clouds : list of ndarray (n_i, 3), robot frame, consecutive frames
        angles : ndarray, shape (n, 3), radians, NaN where the robot log has no state
        timestamps : ndarray, shape (n,), seconds, optional
            Frame times: with them, a Kalman smoother is fitted on the corrected fits.
        viewpoint : ndarray, shape (3,) or (k, 3), robot frame
            The camera's position (needed to learn the shape: its outside is the seen side), or
            the positions of the cameras whose clouds ``clouds`` fuses.
        views : (clouds, angles, viewpoints), optional
            With fused clouds: each camera's own clouds, their angles and that camera's
            position per cloud, to learn the surface from.
        progress : callable(done) or None
            Called as the graph is fitted frame after frame.
        log : callable(str) or None
            Told each step as it starts.

        Returns
        -------
        self
        """
        log = log or (lambda line: None)
        if self.shape in ("learn", "mesh"):
            if viewpoint is None:
                raise ModelError("learning the arm's shape needs the camera's position "
                                 "(viewpoint); or fit the tubes (shape='tubes')")
            log("learning the arm's shape")
            self.learn_shape(clouds, angles, viewpoint, views=views)
        log("fit")
        fits = fit_run(self.fitter(), clouds, progress=progress)
        raw, self.train_residual_ = fits.angles, fits.residuals
        use = np.isfinite(raw).all(axis=1) & np.isfinite(angles).all(axis=1)
        if use.sum() < MIN_TRAINING_FRAMES:
            raise ModelError(f"only {use.sum()} training frames with an arm and a robot state; "
                             f"need at least {MIN_TRAINING_FRAMES} to train")
        self.correction_ = CORRECTIONS[self.correction]().fit(raw[use], angles[use])
        fitted = np.isfinite(raw).all(axis=1)
        self.train_predicted_ = np.full_like(raw, np.nan)
        self.train_predicted_[fitted] = self.correction_.predict(raw[fitted])
        self.smoother_ = None
        if timestamps is not None:
            self.smoother_ = fit_smoother(self.train_predicted_, timestamps, truth=angles,
                                          residuals=self.train_residual_)
        error = self.train_predicted_[use] - angles[use]
        self.metrics_ = {"frames": int(use.sum()), "correction": self.correction,
                         "train_mae_deg_raw": _mae_deg(raw[use], angles[use]),
                         "train_mae_deg_corrected":
                             _mae_deg(self.train_predicted_[use], angles[use]),
                         "train_spread_deg": _spread_deg(error)}
        self.error_map_ = ErrorMap.fit(angles[use], error)
        log("the corrected fits of each part of the run held out of the correction")
        self.held_out_predicted_ = held_out_predictions(self.correction, raw, angles)
        self.error_scale_ = fit_error_scale(self.arm, self.held_out_predicted_, angles,
                                            self.train_residual_)
        self.set_divergence_tail(self.train_predicted_, angles, timestamps, self.train_residual_,
                                 clouds)
        self.members_ = None
        return self

    def set_divergence_tail(self, predicted, angles, timestamps, residuals, clouds):
        """Measure the divergence tail of the estimate the tracker gives over the training run
        (:func:`_divergence_tail`), kept in ``metrics_``."""
        _keep_tail(self.metrics_, _divergence_tail(self, predicted, angles, timestamps,
                                                   residuals, clouds))

    @property
    def spread(self):
        """The corrected fit's typical error per angle (3,), radians: the robust spread of its
        errors over the training run (None for a format-0 model without it)."""
        spread = self.metrics_.get("train_spread_deg")
        return None if spread is None else np.radians(np.asarray(spread, float))

    def spread_at(self, pose):
        """The corrected fit's typical error per angle (3,), radians, near ``pose`` (3,): the
        error map's of the training run where the model has one, else ``spread``."""
        return _spread_at(self, pose)

    def correct(self, angles):
        """Corrected angles (3,), radians, of one raw fit."""
        check_fitted(self, "correction_")
        return self.correction_.predict(np.asarray(angles)[None])[0]

    def save(self, path, *, training=None):
        """Write the model directory; ``training`` (dict) is stored in the manifest."""
        check_fitted(self, "correction_")
        path = _begin_save(path)
        self.correction_.save(path / CORRECTION)
        if self.smoother_ is not None:
            self.smoother_.save(path / SMOOTHER)
        _save_errors(self, path)
        config = dict(self.config)
        if self.shape_ is not None:
            self.shape_.save(path / SHAPE)
            config.update(shape=SHAPE, shape_from=self.shape,
                          graph_radii_mm=(self.graph_radii_ * 1000).round(3).tolist(),
                          viewpoint_mm=(self.viewpoint_ * 1000).round(3).tolist(),
                          restart_gap_mm=round(self.restart_residual_ * 1000, 3),
                          shape_noise_mm=round(self.shape_.noise * 1000, 3))
            if self.seen_scale_ is not None:  # a format-0 model may have none
                config.update(seen_scale_mm=round(self.seen_scale_ * 1000, 3))
        elif (path / SHAPE).exists():
            (path / SHAPE).unlink()
        if self.members_:
            config["members"] = [f"{MEMBERS}/{k}" for k in range(len(self.members_))]
            for k, member in enumerate(self.members_):
                member.save(path / MEMBERS / str(k))
        _write_manifest(path, self.kind, config=config,
                        training={**(training or {}), **self.metrics_})
        return path

    @classmethod
    def load(cls, path, arm, manifest=None):
        path, manifest = _manifest_of(path, cls.kind, manifest)
        try:
            config = manifest["config"]
            model = cls(arm, n_kmeans=int(config["n_kmeans"]), n_graph=int(config["n_graph"]),
                        surface_samples=int(config.get("surface_samples", FORMAT0_SURFACE_SAMPLES)),
                        correction=manifest.get("training", {}).get("correction", "huber"),
                        shape="tubes")
            model.shape = config.get("shape_from", "learn") if "shape" in config else "tubes"
            if "shape" in config:

                model.shape_ = ArmShape.load(path / config["shape"], arm)
                model.graph_radii_ = np.asarray(config["graph_radii_mm"], float) / 1000
                model.viewpoint_ = np.asarray(config["viewpoint_mm"], float) / 1000
                model.restart_residual_ = float(config["restart_gap_mm"]) / 1000
                if "seen_scale_mm" in config:  # a format-0 model may have none
                    model.seen_scale_ = float(config["seen_scale_mm"]) / 1000
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{path}/{MANIFEST}: malformed graph configuration ({exc})") from None
        if not (path / CORRECTION).exists():
            raise ModelError(f"{path}: no {CORRECTION}{_other_kind(path, WEIGHTS, 'CNN')}")
        model.correction_ = load_correction(path / CORRECTION)
        model.smoother_ = _load_smoother(path)
        _load_errors(model, path)
        model.metrics_ = manifest.get("training", {})
        model.members_ = [cls.load(path / member, arm) for member in config.get("members", [])]
        return model


#: what a CNN model's manifest keeps of its training
TRAINING_FIELDS = ("history", "best_epoch", "best_val_mae_deg", "stopped", "val_spread_deg",
                   "val_spread_deg_by_source", "bend_deg", "peak_lr", "train_divergence_tail",
                   "matched_frames")


class CnnModel:
    """The sparse 3D CNN's model: the network and the coder of its inputs and outputs.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    config : o3dtrack.estimators.cnn.train.TrainConfig, optional

    Attributes
    ----------
    net_ : o3dtrack.estimators.cnn.network.ArmNet
    coder_ : o3dtrack.estimators.cnn.network.CloudCoder
    smoother_ : KalmanSmoother or None
    training_ : dict
        The training curve, how training stopped, and the robust spread of the best network's
        errors on the validation frames (``val_spread_deg``), also per training camera
        (``val_spread_deg_by_source``) when ``fit`` was told which camera each cloud came from.
    viewpoint_ : ndarray (3,) or None
        A fused model's member: the position of the camera it serves (robot frame).
    members_ : list of CnnModel or None
        A model of fused clouds: a network of the cameras' own clouds once per training camera,
        each with that camera's position and its errors there (:meth:`for_camera`); the fused
        tracker combines their estimates with its own, as a fused graph model's.
    error_map_ : o3dtrack.estimators.errormap.ErrorMap or None
        The validation frames' errors over their poses (a member's: its camera's frames), by
        which a fused tracker weighs the network's estimate at each pose (``spread_at``).
    error_scale_ : o3dtrack.estimators.errormap.ErrorScale or None
        The validation frames' errors by pose, for the monitor's sequential test.
    source_error_maps_ : list of ErrorMap or None
        After ``fit`` with ``sources``: each training camera's, for :meth:`for_camera` (not
        saved).
    """

    kind = "cnn"

    def __init__(self, arm, *, config=None):
        self.arm, self.config = arm, config
        self.viewpoint_, self.members_, self._spread_deg = None, None, None
        self.error_map_, self.source_error_maps_ = None, None
        self.error_scale_ = None

    def fit(self, clouds, angles, *, run=None, sources=None, links=None, initial=None,
            progress=None, log=None):
        """Train the network on clouds (robot frame) and their true angles.

        Parameters
        ----------
        clouds : list of ndarray (n_i, 3), robot frame
            Training clouds, of one or several cameras of a rig.
        angles : ndarray, shape (n, 3), radians
        run : (clouds, timestamps, angles), optional
            Consecutive frames of a training run and their true angles (radians, NaN where
            none): a Kalman smoother is fitted on the network's predictions over them, and the
            divergence tail the monitor's thresholds may take is measured over the whole run
            (``training_['train_divergence_tail']``, :meth:`set_divergence_tail`).
        sources : ndarray of int, shape (n,), optional
            The camera each cloud came from (0, 1, ...): the validation errors' spread is also
            kept per camera, so that the model can serve as a fused model's members.
        links, initial, progress, log : see ``o3dtrack.estimators.cnn.train.train_cnn``
            (``links``: ``o3dtrack.tracking.training.bending_links``)

        Returns
        -------
        self
        """
        from o3dtrack.estimators.cnn.train import TrainConfig, train_cnn

        self.config = self.config or TrainConfig()
        result = train_cnn(clouds, angles, self.arm, links=links, config=self.config,
                           initial=initial, progress=progress, log=log)
        self.net_, self.coder_ = result.net, result.coder
        self.training_ = {"history": result.history, "best_epoch": result.best_epoch,
                          "best_val_mae_deg": result.best_val_mae_deg, "stopped": result.stopped,
                          "bend_deg": result.bend_deg, "peak_lr": result.peak_lr}
        self.error_map_, self.source_error_maps_, self.error_scale_ = None, None, None
        if result.val_predicted is not None:
            truth = np.asarray(angles)[result.val_index]
            error = result.val_predicted - truth
            self.training_["val_spread_deg"] = _spread_deg(error)
            self.error_map_ = ErrorMap.fit(truth, error)
            # the validation frames were held out of the training
            self.error_scale_ = fit_error_scale(self.arm, result.val_predicted, truth)
            if sources is not None:
                of = np.asarray(sources)[result.val_index]
                cameras = range(int(np.max(sources)) + 1)
                self.training_["val_spread_deg_by_source"] = [
                    _spread_deg(error[of == k]) if (of == k).any() else None for k in cameras]
                self.source_error_maps_ = [ErrorMap.fit(truth[of == k], error[of == k])
                                           for k in cameras]
        self.smoother_ = None
        if run is not None:
            run_clouds, timestamps, run_angles = run
            predicted = self.predict_run(run_clouds)
            self.smoother_ = fit_smoother(predicted, timestamps)
            self.set_divergence_tail(predicted, run_angles, timestamps, run_clouds)
        return self

    def set_divergence_tail(self, predicted, angles, timestamps, clouds):
        """Measure the divergence tail of the estimate the tracker gives over a training run
        (``predicted``, radians, of its consecutive ``clouds``; :func:`_divergence_tail`), kept
        in ``training_``. The validation frames are not told apart: every fifth block of the
        training frames, each between blocks it was trained on, errs about as those do."""
        _keep_tail(self.training_, _divergence_tail(self, predicted, angles, timestamps, None,
                                                    clouds))

    @property
    def spread(self):
        """The network's typical error per angle (3,), radians: the robust spread of its errors
        on the validation frames (a member's: on its camera's), None for a format-0
        model without it."""
        spread = self._spread_deg if self._spread_deg is not None else \
            self.training_.get("val_spread_deg")
        return None if spread is None else np.radians(np.asarray(spread, float))

    def spread_at(self, pose):
        """The network's typical error per angle (3,), radians, near ``pose`` (3,): the error
        map of its validation frames (a member's: of its camera's) where it has one, else
        ``spread``."""
        return _spread_at(self, pose)

    def for_camera(self, source, viewpoint):
        """This network as a fused model's member for training camera ``source`` (see ``fit``'s
        ``sources``), which stands at ``viewpoint`` (3,), robot frame."""
        by_source = self.training_.get("val_spread_deg_by_source") or []
        if source >= len(by_source) or by_source[source] is None:
            raise ModelError(f"the network has no validation frames of training camera "
                             f"{source + 1}; train it with each cloud's camera given")
        member = copy.copy(self)
        member._spread_deg, member.viewpoint_ = by_source[source], np.asarray(viewpoint, float)
        member.members_, member.smoother_ = None, None
        maps = self.source_error_maps_ or []
        member.error_map_ = maps[source] if source < len(maps) else None
        member.source_error_maps_ = None
        return member

    def predict_run(self, clouds):
        """Angles (n, 3), radians, of consecutive frames' clouds, NaN where a cloud has too
        few points for the tracker."""
        has = np.array([len(c) >= MIN_ARM_POINTS for c in clouds], bool)
        predicted = np.full((len(clouds), 3), np.nan)
        if has.any():
            predicted[has] = self.predict([c for c, h in zip(clouds, has) if h])
        return predicted

    def predict(self, clouds):
        """Angles (n, 3), radians, of clouds (robot frame), before clipping to the limits."""
        from o3dtrack.estimators.cnn.train import predict_angles

        check_fitted(self, "net_")
        return predict_angles(self.net_, self.coder_, clouds)

    def save(self, path, *, training=None):
        """Write the model directory; ``training`` (dict) is stored in the manifest."""
        from safetensors.torch import save_file

        check_fitted(self, "net_")
        path = _begin_save(path)
        save_file({k: v.contiguous() for k, v in self.net_.state_dict().items()},
                  str(path / WEIGHTS))
        if self.smoother_ is not None:
            self.smoother_.save(path / SMOOTHER)
        _save_errors(self, path)
        serves = {}
        if self.viewpoint_ is not None:
            serves = {"viewpoint_mm": (self.viewpoint_ * 1000).round(3).tolist(),
                      "spread_deg": self._spread_deg}
        if self.members_:
            serves["members"] = [f"{MEMBERS}/{k}" for k in range(len(self.members_))]
            for k, member in enumerate(self.members_):
                member.save(path / MEMBERS / str(k))
        _write_manifest(path, self.kind, input=self.coder_.to_dict(),
                        network={"channels": list(self.net_.channels), "patch": self.net_.patch},
                        output="(B - heading) / b_scale, L and R scaled to [-1, 1] over their "
                               "limits",
                        config=self.config.to_dict() if self.config else {},
                        training=training or {}, **self.training_, **serves)
        return path

    @classmethod
    def load(cls, path, arm, manifest=None):
        """A CNN model directory; the weights must match the network exactly."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        from o3dtrack.estimators.cnn.network import ArmNet, CloudCoder

        path, manifest = _manifest_of(path, cls.kind, manifest)
        if not (path / WEIGHTS).exists():
            raise ModelError(f"{path}: no {WEIGHTS}{_other_kind(path, CORRECTION, 'graph')}")
        model = cls(arm)
        try:
            model.coder_ = coder = CloudCoder.from_dict(manifest["input"])
            network = manifest["network"]
            # a format-0 directory without the patch holds the 4-voxel network
            net = ArmNet(coder.grid.size, network["channels"], patch=network.get("patch", 4))
            net.load_state_dict(load_file(str(path / WEIGHTS)), strict=True)
        except SafetensorError as exc:
            raise ModelError(f"{path / WEIGHTS}: unreadable, damaged or cut short "
                             f"({_first_line(exc)})") from None
        except (KeyError, RuntimeError, ValueError) as exc:
            raise ModelError(f"{path}: weights do not match the network ({_first_line(exc)})") \
                from None
        model.net_ = net.eval()
        model.smoother_ = _load_smoother(path)
        _load_errors(model, path)
        model.training_ = {k: manifest.get(k) for k in TRAINING_FIELDS if k in manifest}
        try:
            if "viewpoint_mm" in manifest:
                model.viewpoint_ = np.asarray(manifest["viewpoint_mm"], float) / 1000
                model._spread_deg = manifest["spread_deg"]
            model.members_ = [cls.load(path / member, arm) for member in manifest.get("members", [])]
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{path}/{MANIFEST}: malformed members ({exc})") from None
        return model


def _first_line(exc):
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _other_kind(path, name, kind):
    """What to add to a missing file's message where the folder holds another kind's files."""
    if (Path(path) / name).exists():
        return f"; it holds a {kind} model's {name}, so its {MANIFEST} is not its own"
    return ""


def load_model(path, arm):
    """The model of a directory, GraphModel or CnnModel, by its manifest's kind."""
    manifest = read_manifest(path)
    if manifest["kind"] == "graph":
        return GraphModel.load(path, arm, manifest)
    return CnnModel.load(path, arm, manifest)
