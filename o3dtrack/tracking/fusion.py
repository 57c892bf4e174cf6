"""Models for several calibrated cameras as one observer: a training run's frames matched in time
(``o3dtrack.io.matching.match_times``) and their arm clouds fused in the robot frame
(``o3dtrack.vision.cloud.fuse_clouds``), a graph model or a CNN fitted on the fused clouds, and one
model per camera on its own clouds, whose estimates the fused tracker
(``o3dtrack.tracking.trackers.FusedTracker``) combines with the fused one. The Kalman smoother and
the monitor's divergence tail are fitted on those combined estimates of the training run, as the
tracker makes them.
"""

from __future__ import annotations

import numpy as np

from o3dtrack.estimators.combine import combine_at_pose
from o3dtrack.io.matching import match_times
from o3dtrack.tracking.models import GraphModel, fit_error_scale, fit_smoother
from o3dtrack.tracking.training import bending_links, training_set
from o3dtrack.vision.cloud import fuse_clouds


def fused_run(runs, poses):
    """A training run seen by several cameras as the fused tracker sees it.

    Parameters
    ----------
    runs : list of (Recording, clouds, angles)
        Each camera's recording of the same run and its arm clouds (robot frame).
    poses : list of ndarray (4, 4)
        Each camera's cam2robot.

    Returns
    -------
    fused : list of ndarray (m_i, 3), float32
        One cloud per frame of the first run: its cloud and every other camera's cloud of the same
        moment (:func:`match_times`), fused.
    matched : list of int
        For each other camera, how many of the first run's frames it had a frame for.
    """
    rec, clouds, _ = runs[0]
    matches = [match_times(rec.timestamps, r.timestamps) for r, _, _ in runs[1:]]
    focal = [float(r.K[0, 0]) for r, _, _ in runs]
    fused = []
    for i, cloud in enumerate(clouds):
        parts = [(cloud, poses[0], focal[0])]
        parts += [(runs[k + 1][1][m[i]], poses[k + 1], focal[k + 1])
                  for k, m in enumerate(matches) if m[i] >= 0]
        fused.append(fuse_clouds(*zip(*parts)).astype(np.float32))
    return fused, [int((m >= 0).sum()) for m in matches]


def fit_fused_graph(model, runs, poses, *, members=None, **fit_options):
    """Fit a GraphModel for several cameras' clouds fused: the shape learned from each camera's
    own clouds, the graph and its correction on the fused ones (:func:`fused_run`), and a model
    per camera on its own clouds (``members``, fitted here unless given, each as ``train graph``
    fits one camera). The Kalman smoother is fitted on the combined estimates of the training
    run, as the fused tracker makes them. ``fit_options`` go to ``GraphModel.fit`` (progress,
    log). Returns the model; ``metrics_['matched_frames']`` holds how many of the first camera's
    frames each other camera had a frame for (:func:`fused_run`)."""
    fused, matched = fused_run(runs, poses)
    rec, _, truth = runs[0]
    views = ([c for _, cs, _ in runs for c in cs], np.concatenate([t for _, _, t in runs]),
             np.concatenate([np.tile(p[:3, 3], (len(cs), 1)) for p, (_, cs, _) in zip(poses, runs)]))
    # no timestamps: the smoother of the fused fit alone would be replaced by that of the
    # combined estimates below, unused
    model.fit(fused, truth, viewpoint=np.array([p[:3, 3] for p in poses]),
              views=views, **fit_options)
    if members is None:
        log = fit_options.get("log") or (lambda line: None)
        members = []
        for k, ((r, clouds, angles), pose) in enumerate(zip(runs, poses)):
            log(f"camera {k + 1} of {len(runs)}'s own model")
            members.append(GraphModel(model.arm, **model.config, correction=model.correction,
                                      shape=model.shape).fit(
                clouds, angles, timestamps=r.timestamps, viewpoint=pose[:3, 3],
                progress=fit_options.get("progress")))
    model.members_ = list(members)
    frames = _run_frames(runs, len(fused))
    combined = _combined_run(model, [model.train_predicted_] +
                             [m.train_predicted_ for m in members], frames)
    # a combined estimate carries the fused fit's residual (FusedTracker), and is trusted by it
    model.smoother_ = fit_smoother(combined, rec.timestamps, truth=truth,
                                   residuals=model.train_residual_)
    use = np.isfinite(combined).all(axis=1) & np.isfinite(truth).all(axis=1)
    model.metrics_["train_mae_deg_combined"] = np.degrees(
        np.abs(combined[use] - truth[use]).mean(axis=0)).round(3).tolist()
    # the monitor judges the combined estimate, not the fused fit alone
    model.set_divergence_tail(combined, truth, rec.timestamps, model.train_residual_, fused)
    held_out = _combined_run(model, [m.held_out_predicted_ for m in [model, *members]], frames)
    model.error_scale_ = fit_error_scale(model.arm, held_out, truth, model.train_residual_)
    model.metrics_["matched_frames"] = matched
    return model


def _run_frames(runs, n):
    """For each of the first ``n`` frames of a training run's first camera: the index of the
    fused cloud (the same frame) and of each camera's own frame of the same moment
    (:func:`match_times`, -1 where it has none), one array per estimate that is combined."""
    rec = runs[0][0]
    return [np.arange(n), np.arange(n)] + \
        [match_times(rec.timestamps[:n], r.timestamps) for r, _, _ in runs[1:]]


def _combined_run(model, predicted, frames):
    """The fused tracker's estimates of a training run's frames: the fused model's and each
    member's predictions (``predicted``: the fused clouds', then each camera's own frames'),
    picked by ``frames`` (:func:`_run_frames`) and combined, NaN where none was made."""
    models = [model] + list(model.members_)
    combined = np.full((len(frames[0]), 3), np.nan)
    for i in range(len(combined)):
        here = [(p[f[i]], m) for p, f, m in zip(predicted, frames, models)
                if 0 <= f[i] < len(p) and np.isfinite(p[f[i]]).all()]
        if here:
            combined[i] = combine_at_pose(*zip(*here))
    return combined


def fit_fused_cnn(model, runs, poses, members, *, every=1, shape=None, progress=None,
                  log=None):
    """Train a CnnModel on several cameras' clouds fused (:func:`fused_run`), with ``members``,
    the network of the cameras' own clouds once per camera (``CnnModel.for_camera``, in the
    order of ``runs``), whose estimates the fused tracker combines with its own.

    The fused network starts from the members' trained network: it learns the same arm from
    one cloud per moment where that one learnt from one per camera and moment, and those fewer
    clouds alone train it no better than a single camera's. It goes on at a share of the peak
    rate (``TrainConfig.start_lr_share``), which keeps more of what the members' network learnt
    than the full rate's warm-up does. The Kalman smoother is fitted on the combined estimates
    of the training run, and the divergence tail the monitor's thresholds may take is measured
    on them. With ``shape`` (an ArmShape, see ``o3dtrack.tracking.training.bending_links``) the
    fused clouds are bent in training. ``progress`` and ``log`` go to ``CnnModel.fit``. Returns
    the model; ``training_['matched_frames']`` holds how many of the first camera's frames each
    other camera had a frame for (:func:`fused_run`)."""
    fused, matched = fused_run(runs, poses)
    rec, _, truth = runs[0]
    clouds, angles = training_set([(fused, truth)], every=every)
    links = None if shape is None else bending_links(model.arm, clouds, angles, shape=shape)[0]
    model.fit(clouds, angles, links=links, initial=members[0].net_, progress=progress, log=log)
    model.members_ = list(members)
    if log is not None:
        log("the combined estimates of the training run, for the smoother and the monitor")
    frames = _run_frames(runs, len(fused))
    # each camera's frames up to the last one matched to the run's
    own = [m.predict_run(clouds[:f.max(initial=-1) + 1])
           for m, (_, clouds, _), f in zip(members, runs, frames[1:])]
    combined = _combined_run(model, [model.predict_run(fused)] + own, frames)
    model.smoother_ = fit_smoother(combined, rec.timestamps)
    # the monitor judges the combined estimate, not the fused network alone
    model.set_divergence_tail(combined, truth, rec.timestamps, fused)
    model.training_["matched_frames"] = matched
    return model
