"""Training data: each frame's arm cloud in the robot frame with the robot's state, the frames
fit to train on, and the links each point lies on for the CNN's bending augmentation."""

from __future__ import annotations

import numpy as np

from o3dtrack.arm.shape import ArmShape
from o3dtrack.errors import ShapeError
from o3dtrack.vision.cloud import MIN_ARM_POINTS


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

    if shape is None:
        viewpoints = np.asarray(poses, float)[:, :3, 3][sources]
        try:
            shape = ArmShape.learn(arm, clouds, angles, viewpoints)
        except ShapeError as exc:
            if log is not None:
                log(f"the training clouds are not bent: {exc}")
            return None, None
    return [shape.link_labels(c, a) for c, a in zip(clouds, angles)], shape
