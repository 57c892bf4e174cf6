"""Training the sparse CNN: split, augmentation, early stopping (``o3dtrack.tracking.models.CnnModel``
fits with it and owns the model directory).

Clouds are in the robot frame, so clouds from several cameras of one rig train one network.
The validation set is every fifth block of 50 consecutive frames (neighbouring frames are nearly
the same image, so a frame-by-frame random split would grade the network on its training data).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from o3dtrack.errors import TrainingError
from o3dtrack.estimators.cnn.network import DEFAULT_CHANNELS, DEFAULT_PATCH, ArmNet, CloudCoder
from o3dtrack.estimators.cnn.voxels import rotate_about_z


@dataclass
class TrainConfig:
    """Training parameters (all stored in the model's manifest)."""

    epochs: int = 30
    batch_size: int = 16
    lr: float = 2e-3             # the one-cycle schedule's peak rate
    start_lr_share: float = 0.25  # its share of it for a network that starts trained (initial):
                                  # the full rate's warm-up undoes much of what it knew
    weight_decay: float = 1e-5
    patience: int = 5
    max_minutes: float = 15.0
    seed: int = 0
    channels: tuple = DEFAULT_CHANNELS
    patch: int = DEFAULT_PATCH
    rotate_deg: float = 10.0     # random turn about the base axis; B moves with it
    jitter_mm: float = 1.5       # random shift of the whole cloud (calibration error)
    drop: float = 0.2            # pepper: up to this fraction of points removed
    salt: float = 0.02           # salt: up to this fraction of points added at random near the arm
    bend_deg: float | None = None  # bend at the shoulder and elbow by up to this (None: twice
    bend_share: float = 0.7        # the run's pose gap), in this share of draws (links given)
    block: int = 50              # frames per validation block

    def to_dict(self):
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass
class TrainResult:
    net: ArmNet
    coder: CloudCoder
    history: list = field(default_factory=list)   # per epoch: train loss, validation MAE (deg)
    best_epoch: int = -1
    best_val_mae_deg: list | None = None
    stopped: str = ""
    val_index: np.ndarray | None = None       # the validation frames
    val_predicted: np.ndarray | None = None   # the best network's angles of them, radians
    bend_deg: float | None = None             # the bending augmentation's reach (None: none)
    peak_lr: float | None = None              # the schedule's peak rate


def validation_split(n, block=50, every=5):
    """Boolean mask (n,), True for validation frames: every ``every``-th block of ``block`` frames.

    A short run gets shorter blocks, so that it still has five of them at least.
    """
    block = max(1, min(block, n // (5 * every)))
    return (np.arange(n) // block) % every == every - 1


def bend(points, links, arm, angles, new_angles):
    """The cloud of the arm at ``angles`` carried to ``new_angles``: each point labelled with a
    moving link (``links``, -1 for none) moves rigidly with that link's frame; the others stay."""
    before, after = arm.link_frames(angles), arm.link_frames(new_angles)
    out = np.array(points, dtype=float)
    for k in range(len(before)):
        on = links == k
        if on.any():
            move = after[k] @ np.linalg.inv(before[k])
            out[on] = out[on] @ move[:3, :3].T + move[:3, 3]
    return out.astype(np.asarray(points).dtype)


def pose_gap_deg(angles, arm, samples=4000, seed=0):
    """How far, in the shoulder and elbow angles (L, R), a pose within the range of a run's
    poses lies from the nearest of them: the median over poses drawn evenly in that range and
    the arm's limits, degrees. A grid run leaves gaps between its lines that the network must
    bridge; the bending augmentation spans them."""
    from scipy.spatial import cKDTree

    angles = np.asarray(angles, float)
    angles = angles[np.isfinite(angles).all(axis=1)]
    if len(angles) < 2:
        return 0.0
    drawn = np.random.default_rng(seed).uniform(angles.min(axis=0), angles.max(axis=0),
                                                (samples, 3))
    drawn = drawn[arm.within_limits(drawn)]
    if not len(drawn):
        return 0.0
    gap, _ = cKDTree(angles[:, 1:]).query(drawn[:, 1:])
    return float(np.degrees(np.median(gap)))


def augment(points, angles, limits, rng, config, *, links=None, arm=None, bend_deg=None):
    """One random variant of a training cloud and its angles (radians).

    Turning the cloud about the base axis by delta turns the arm's state by delta in B (the robot
    frame's z axis is the base axis); the shift, the dropped points and the salt change nothing
    the label knows about. With each point's link (``links``) and the ``arm``, a share of the
    draws also bends the cloud at the shoulder and the elbow (:func:`bend`), so that the network
    sees poses between those the training run held, not only along its path.
    """
    bend_deg = config.bend_deg if bend_deg is None else bend_deg
    if links is not None and bend_deg and rng.random() < config.bend_share:
        turn = np.radians(rng.uniform(-bend_deg, bend_deg, 2))
        bent = np.array([angles[0], angles[1] + turn[0], angles[2] + turn[1]])
        if arm.within_limits(bent):
            points, angles = bend(points, links, arm, angles, bent), bent
    delta = np.radians(rng.uniform(-config.rotate_deg, config.rotate_deg))
    b = angles[0] + delta
    if not limits[0, 0] <= b <= limits[0, 1]:
        delta, b = 0.0, angles[0]
    out = rotate_about_z(points, delta) + rng.normal(0.0, config.jitter_mm / 1000.0, 3)
    keep = rng.random(len(out)) >= rng.uniform(0.0, config.drop)
    out = out[keep]
    n_salt = int(rng.uniform(0.0, config.salt) * len(points))
    if n_salt and len(out):
        low, high = out.min(axis=0) - 0.02, out.max(axis=0) + 0.02
        out = np.concatenate([out, rng.uniform(low, high, (n_salt, 3))])
    return out, np.array([b, angles[1], angles[2]])


def _annealed(progress, warm=0.3):
    """Whether the one-cycle schedule has come down to half its peak: before that the validation
    error swings from epoch to epoch with the high rate, so early stopping counts only the epochs
    after."""
    return progress > warm and one_cycle_lr(progress, 1.0, warm) < 0.5


def one_cycle_lr(progress, peak, warm=0.3, start=1 / 25, end=1e-4):
    """The one-cycle learning rate at ``progress`` (0 to 1) through training: cosine warm-up
    from ``start * peak`` to ``peak`` over the first ``warm``, then cosine decay to
    ``end * start * peak`` (torch's OneCycleLR, as a function of progress, so that the schedule
    can be cut short when the time limit would stop it half-way)."""
    progress = min(max(progress, 0.0), 1.0)
    if progress < warm:
        low, high, t = start * peak, peak, progress / warm
    else:
        low, high, t = peak, end * start * peak, (progress - warm) / (1 - warm)
    return high + (low - high) * (1 + math.cos(math.pi * t)) / 2


def predict_angles(net, coder, clouds, batch_size=32):
    """Angles (n, 3), radians, for a list of clouds (robot frame)."""
    net.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(clouds), batch_size):
            x, headings = coder.inputs(clouds[i:i + batch_size])
            out.append(coder.angles(net(x).numpy(), headings))
    return np.concatenate(out) if out else np.empty((0, 3))


def train_cnn(clouds, angles, arm, *, links=None, config=None, initial=None, progress=None,
              log=None):
    """Train an ArmNet on clouds (robot frame) and their true angles.

    Parameters
    ----------
    clouds : list of ndarray, each (n_i, 3), metres
    angles : ndarray, shape (n, 3), radians
    arm : o3dtrack.arm.model.ArmModel
    links : list of ndarray (n_i,) of int, optional
        Each training point's moving link (-1 for none), for the bending augmentation
        (``ArmShape.link_labels``) by up to ``config.bend_deg`` (None: twice the training
        poses' :func:`pose_gap_deg`, the farthest a pose lies from the nearest of a regular
        grid's, whether of lines or of points); without them the clouds are not bent.
    config : TrainConfig
    initial : ArmNet, optional
        A trained network of the same shape to start from (its weights are copied), trained
        on at ``config.start_lr_share`` of the peak rate: the network of the cameras' own
        clouds, for the one of their clouds fused, which sees the same arm with fewer training
        clouds.
    progress : callable(epoch, step, steps, loss, planned_epochs) or None
    log : callable(str) or None
        Receives one line per epoch.

    Returns
    -------
    TrainResult
        The best network on validation. Ctrl-C ends training early and keeps it.
    """
    config = config or TrainConfig()
    if len(clouds) != len(angles):
        raise TrainingError(f"Expected one angle triple per cloud, got {len(angles)} for {len(clouds)}")
    if links is not None and len(links) != len(clouds):
        raise TrainingError(f"Expected one link label array per cloud, got {len(links)} for "
                            f"{len(clouds)}")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    coder = CloudCoder.for_arm(arm)
    val = validation_split(len(clouds), config.block)
    train_idx, val_idx = np.flatnonzero(~val), np.flatnonzero(val)
    if len(train_idx) < config.batch_size or len(val_idx) == 0:
        raise TrainingError(f"only {len(clouds)} training frames with an arm and a robot state; "
                            f"need at least {2 * config.batch_size}")
    bend_deg = None
    if links is not None:
        bend_deg = (config.bend_deg if config.bend_deg is not None else
                    round(2 * pose_gap_deg(angles[train_idx], arm), 1))
        if log is not None:
            log(f"clouds bent at the shoulder and the elbow by up to {bend_deg:g} deg"
                + (" (twice the training poses' gap)" if config.bend_deg is None else ""))
    net = ArmNet(coder.grid.size, config.channels, patch=config.patch)
    if initial is not None:
        def shape(n):
            return (f"stages {list(n.channels)} and patch {n.patch}, a head over "
                    f"{'x'.join(map(str, n.dense_shape))} cells")

        if shape(initial) != shape(net):
            raise TrainingError(f"the network to start from has {shape(initial)}; this "
                                f"training's has {shape(net)}")
        net.load_state_dict(initial.state_dict())
    peak = config.lr if initial is None else config.start_lr_share * config.lr
    if initial is not None and log is not None:
        log(f"from the given network, at a peak rate of {peak:.3g} ({config.start_lr_share:g} "
            "of the rate from scratch)")
    optimiser = torch.optim.AdamW(net.parameters(), lr=peak, weight_decay=config.weight_decay)
    steps = len(train_idx) // config.batch_size
    planned = config.epochs  # the schedule's length, cut to what the time limit lets finish
    result = TrainResult(net, coder, val_index=val_idx, bend_deg=bend_deg, peak_lr=peak)
    best_state, best, waited = None, math.inf, 0
    started = time.monotonic()
    val_clouds = [clouds[i] for i in val_idx]
    try:
        epoch = 0
        while epoch < planned:
            net.train()
            order = rng.permutation(train_idx)
            losses = []
            for step in range(steps):
                for group in optimiser.param_groups:
                    group["lr"] = one_cycle_lr((epoch + step / steps) / planned, peak)
                chosen = order[step * config.batch_size:(step + 1) * config.batch_size]
                batch = [augment(clouds[i], angles[i], arm.limits, rng, config, arm=arm,
                                 links=None if links is None else links[i], bend_deg=bend_deg)
                         for i in chosen]
                x, headings = coder.inputs([b[0] for b in batch])
                target = coder.targets(np.array([b[1] for b in batch]), headings)
                loss = torch.nn.functional.smooth_l1_loss(net(x), target, beta=0.02)
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                losses.append(loss.item())
                if progress is not None:
                    progress(epoch, step + 1, steps, float(np.mean(losses[-20:])), planned)
            predicted = predict_angles(net, coder, val_clouds)
            mae = np.degrees(np.abs(predicted - angles[val_idx]).mean(axis=0))
            minutes = (time.monotonic() - started) / 60
            result.history.append({"epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                                   "val_mae_deg": mae.round(3).tolist(),
                                   "minutes": round(minutes, 2), "planned_epochs": planned})
            if log is not None:
                log(f"epoch {epoch + 1}: loss {np.mean(losses):.4f}, validation MAE "
                    f"{' / '.join(f'{m:.2f}' for m in mae)} deg (mean {mae.mean():.2f})")
            # the learning rate should reach its low end before the time limit stops training
            fit = int(config.max_minutes * (epoch + 1) / max(minutes, 1e-9))
            if epoch + 1 < fit < planned:
                planned = fit
                if log is not None:
                    log(f"the time limit allows {fit} epochs: the schedule is cut to them")
            if mae.mean() < best:
                best, waited = mae.mean(), 0
                best_state = {k: v.clone() for k, v in net.state_dict().items()}
                result.best_epoch, result.best_val_mae_deg = epoch + 1, mae.round(3).tolist()
                result.val_predicted = predicted
            elif _annealed((epoch + 1) / planned):
                waited += 1
            if waited >= config.patience:
                result.stopped = f"early stop: no better validation for {config.patience} epochs"
                break
            if (time.monotonic() - started) / 60 > config.max_minutes:
                result.stopped = f"time limit of {config.max_minutes:g} min"
                break
            epoch += 1
        else:
            result.stopped = ("all epochs" if planned == config.epochs else
                              f"all {planned} epochs the time limit allowed")
    except KeyboardInterrupt:
        result.stopped = "interrupted (Ctrl-C)"
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return result
