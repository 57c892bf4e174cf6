"""Background subtraction: the paper's per-pixel k-means subtractor (its Table 1) and MOG2.

Both follow scikit-learn's shape: keyword-only ``__init__`` that stores parameters, ``fit(frames)``
returning ``self``, learned arrays ending in ``_``, and ``predict(frame)`` giving the moving-arm mask.

The k-means subtractor models each pixel over the training run as two clusters in grey level (a
background and a motion centre) and, where depth is given, in depth as well: the arm can only come
in front of the background, so a pixel that is clearly nearer than its background depth is
foreground even where colour cannot tell the arm from what is behind it.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.errors import NPZ_ERRORS, BackgroundModelError, check_fitted
from o3dtrack.io.recording import evenly_spaced
from o3dtrack.vision.cloud import points_from_depth, robot_from_camera


def _training_frames(frames, max_frames):
    """Up to ``max_frames`` frames spread evenly over a Recording (or any sequence of frames)."""
    n = len(frames)
    if n == 0:
        raise BackgroundModelError("no frames to fit the background on")
    index = evenly_spaced(n, max_frames)
    # the subtractors need the grey level and the depth, not the colour
    return ((frames[i] if not hasattr(frames, "frame") else frames.frame(i, mask=False, color=False))
            for i in index), len(index)


def two_means(x, valid=None, n_iter=12):
    """One-dimensional k-means with k = 2, for every column of ``x`` at once.

    Parameters
    ----------
    x : ndarray, shape (t, p), float32
        t samples of p independent variables (pixels).
    valid : ndarray, shape (t, p), bool, optional
        Samples to use (all by default).

    Returns
    -------
    centres : ndarray, shape (2, p)
        Low and high centre (NaN where a pixel has no valid sample).
    counts : ndarray, shape (2, p)
    stds : ndarray, shape (2, p)
        Within-cluster standard deviations.
    """
    if valid is None:
        valid = np.ones(x.shape, bool)
    with np.errstate(invalid="ignore"):  # pixels without any valid sample end as NaN
        return _two_means(x, valid, n_iter)


def _two_means(x, valid, n_iter):
    lo = np.where(valid, x, np.inf).min(axis=0)
    hi = np.where(valid, x, -np.inf).max(axis=0)
    for _ in range(n_iter):
        low = valid & (x < (lo + hi) / 2)
        high = valid & ~low
        n_low, n_high = low.sum(axis=0), high.sum(axis=0)
        lo = np.where(n_low > 0, np.where(low, x, 0).sum(axis=0) / np.maximum(n_low, 1), lo)
        hi = np.where(n_high > 0, np.where(high, x, 0).sum(axis=0) / np.maximum(n_high, 1), hi)
    var_lo = np.where(low, (x - lo) ** 2, 0).sum(axis=0) / np.maximum(n_low, 1)
    var_hi = np.where(high, (x - hi) ** 2, 0).sum(axis=0) / np.maximum(n_high, 1)
    empty = (n_low + n_high) == 0
    centres = np.stack([np.where(empty, np.nan, lo), np.where(empty, np.nan, hi)])
    return centres, np.stack([n_low, n_high]), np.sqrt(np.stack([var_lo, var_hi]))


def _background_cluster(centres, counts, stds, pick):
    """Background centre and spread of each pixel from its two clusters.

    Where the two clusters are not clearly apart (their gap under four pooled within-cluster
    deviations), the pixel saw one population only and both clusters are merged.
    """
    n = counts.sum(axis=0)
    mean = (centres[0] * counts[0] + centres[1] * counts[1]) / np.maximum(n, 1)
    within = (counts[0] * stds[0] ** 2 + counts[1] * stds[1] ** 2) / np.maximum(n, 1)
    between = counts[0] * counts[1] * (centres[1] - centres[0]) ** 2 / np.maximum(n, 1) ** 2
    merged_std = np.sqrt(within + between)
    apart = (centres[1] - centres[0]) > 4 * np.sqrt(within)
    k = pick(counts)
    centre = np.where(apart, np.take_along_axis(centres, k[None], 0)[0], mean)
    std = np.where(apart, np.take_along_axis(stds, k[None], 0)[0], merged_std)
    return centre, std


def background_depth(z, moved, tail=0.05, n_iter=3, floor=1e-3):
    """The still surface behind each pixel, from its depth samples over a run.

    The arm only ever comes in front of the background, so where the grey level changed
    (``moved``) the background is the far surface; elsewhere everything seen was still (a depth
    edge flickering between two objects, say) and the background starts at the near surface.
    Each surface starts at a quantile of the samples and is refined as the mean of the samples
    within three of its deviations.

    Parameters
    ----------
    z : ndarray, shape (t, p), float32, metres; 0 where invalid
    moved : ndarray, shape (p,), bool

    Returns
    -------
    centre, std : ndarray, shape (p,), metres (NaN where a pixel has no valid sample)
    seen : ndarray, shape (p,)
        Fraction of the run in which the surface showed.
    """
    t = z.shape[0]
    valid = z > 0
    n_valid = valid.sum(axis=0)
    ordered = np.sort(np.where(valid, z, -np.inf), axis=0)
    first = t - n_valid  # index of the nearest valid sample
    k = np.where(moved, t - 1 - np.floor(tail * n_valid), first + np.floor(tail * n_valid))
    k = np.clip(k, first, t - 1).astype(int)
    centre = np.take_along_axis(ordered, k[None], axis=0)[0]

    def refine(centre, width):
        for _ in range(n_iter):
            band = valid & (np.abs(z - centre) <= np.maximum(width, floor))
            n = np.maximum(band.sum(axis=0), 1)
            centre = np.where(band, z, 0).sum(axis=0) / n
            std = np.sqrt(np.where(band, (z - centre) ** 2, 0).sum(axis=0) / n)
            width = 3 * std
        return centre, std, band

    centre, std, _ = refine(centre, 0.03 * np.abs(centre))
    # A still surface spreads only by the sensor's noise, which grows as Z^2; learn its level from
    # the pixels themselves (most see still background) and hold every band to it, so that a
    # pixel whose depths spread widely (the arm in ever other places) is not taken for a surface.
    empty = n_valid == 0
    level = np.nanmedian(np.where(empty, np.nan, std / np.maximum(centre, floor) ** 2))
    noise = np.maximum(level * centre ** 2, floor / 2)
    band = valid & (np.abs(z - centre) <= np.maximum(3 * noise, floor))
    n = np.maximum(band.sum(axis=0), 1)
    centre = np.where(band, z, 0).sum(axis=0) / n
    std = np.sqrt(np.where(band, (z - centre) ** 2, 0).sum(axis=0) / n)
    return (np.where(empty, np.nan, centre), np.where(empty, np.nan, np.maximum(std, floor / 2)),
            band.sum(axis=0) / t)


_NEAR_ARM = np.ones((5, 5), np.uint8)  # "next to": within two pixels
#: A still surface that showed in this share of the training frames is learnt as the pixel's
#: background; a pixel without depth in this share, and no surface learnt, had a background
#: the camera could not range.
BLANK_SHARE = 0.2


class KMeansBackground:
    """Per-pixel k-means (k = 2) background subtractor on grey level and, optionally, depth.

    Parameters
    ----------
    scale : float
        Grey images are resized by this factor before modelling (the paper's speed trick).
    n_sigma : float
        A grey level further than ``n_sigma`` background deviations from the background centre
        (and at least ``min_contrast`` levels) is motion.
    min_contrast : float, 8-bit grey levels
    use_depth : bool
        Model the background depth too (recommended: colour alone misses the arm in front of
        surfaces of its own brightness).
    depth_sigma : float
        A pixel nearer than its background depth by ``depth_sigma`` background deviations (and at
        least ``depth_margin``) is motion.
    depth_margin : float, metres
    compensate_gain : bool
        Divide each image by its global brightness change against the background (flicker).
    max_frames : int
        Training frames used, spread evenly over the recording.
    n_iter : int
        k-means iterations.
    open_size : int, pixels
        Morphological opening of the final mask (1 turns it off).

    Attributes
    ----------
    grey_centre_, grey_std_ : ndarray, shape (h', w'), float32
        Background grey level and its deviation, at the reduced size.
    motion_centre_ : ndarray, shape (h', w'), float32
        The other cluster's grey level.
    depth_centre_, depth_std_ : ndarray, shape (h', w'), float32, metres
        Background depth and its deviation (NaN where unknown); only with ``use_depth``.
    always_moving_ : ndarray, shape (h', w'), bool
        Pixels the arm covered throughout training (their depth never settled); only with
        ``use_depth``.
    depth_valid_ : ndarray, shape (h', w'), float32
        Fraction of the training frames in which a pixel had a depth; only with ``use_depth``.
    shape_ : tuple (h, w)
        Native image size.
    """

    _PARAMS = ("scale", "n_sigma", "min_contrast", "use_depth", "depth_sigma", "depth_margin",
               "compensate_gain", "max_frames", "n_iter", "open_size")

    def __init__(self, *, scale=0.5, n_sigma=4.0, min_contrast=12.0, use_depth=True,
                 depth_sigma=4.0, depth_margin=0.012, compensate_gain=True, max_frames=600,
                 n_iter=12, open_size=3):
        self.scale = scale
        self.n_sigma = n_sigma
        self.min_contrast = min_contrast
        self.use_depth = use_depth
        self.depth_sigma = depth_sigma
        self.depth_margin = depth_margin
        self.compensate_gain = compensate_gain
        self.max_frames = max_frames
        self.n_iter = n_iter
        self.open_size = open_size

    def get_params(self):
        return {k: getattr(self, k) for k in self._PARAMS}

    # ------------------------------------------------------------------ fit
    def fit(self, frames):
        """Learn the background from a training recording.

        Parameters
        ----------
        frames : Recording or sequence of Frame
            The training run: the arm moving over the working area, nothing else moving.

        Returns
        -------
        self
        """
        chosen, count = _training_frames(frames, self.max_frames)
        greys, depths = None, None
        for t, frame in enumerate(chosen):
            if greys is None:
                self.shape_ = frame.depth.shape
                h, w = self.shape_
                self._small = (max(1, round(w * self.scale)), max(1, round(h * self.scale)))
                greys = np.empty((count, self._small[1], self._small[0]), np.float32)
                depths = np.empty_like(greys) if self.use_depth else None
            self._check_frame(frame)
            greys[t] = frame.grey_image(self._small)
            if self.use_depth:
                depths[t] = cv2.resize(frame.depth, self._small, interpolation=cv2.INTER_NEAREST) \
                    / np.float32(frame.depth_scale)
        t, h, w = greys.shape
        flat = greys.reshape(t, -1)
        if self.compensate_gain:
            sample = flat[:, ::7]
            reference = np.maximum(np.median(sample, axis=0), 1.0)
            flat /= np.median(sample / reference, axis=1, keepdims=True)
        grey_spread = flat.std(axis=0)
        centres, counts, stds = two_means(flat, n_iter=self.n_iter)
        # the background is the cluster a pixel shows most of the time
        centre, std = _background_cluster(centres, counts, stds, lambda c: np.argmax(c, axis=0))
        self.grey_centre_ = centre.reshape(h, w).astype(np.float32)
        self.grey_std_ = std.reshape(h, w).astype(np.float32)
        motion = np.where(np.argmax(counts, axis=0) == 0, centres[1], centres[0])
        self.motion_centre_ = motion.reshape(h, w).astype(np.float32)
        if self.use_depth:
            grey_changed = grey_spread > 3 * np.median(grey_spread) + 2.0
            centre, std, seen = background_depth(depths.reshape(t, -1), grey_changed)
            known = seen >= BLANK_SHARE
            # A pixel whose grey level changed and whose far surface showed in under a fifth of
            # the run was covered by the arm throughout training (next to the base, say).
            valid = (depths.reshape(t, -1) > 0).mean(axis=0)
            covered = grey_changed & ~known & (valid >= 0.5)
            self.always_moving_ = covered.reshape(h, w)
            self.depth_valid_ = valid.reshape(h, w).astype(np.float32)
            self.depth_centre_ = np.where(known, centre, np.nan).reshape(h, w).astype(np.float32)
            self.depth_std_ = np.where(known, std, np.nan).reshape(h, w).astype(np.float32)
        self._native_limits = self._threshold = self._blank = None
        return self

    # ------------------------------------------------------------------ predict
    def _fitted(self):
        check_fitted(self, "grey_centre_")

    def _check_frame(self, frame):
        if frame.depth.shape != tuple(self.shape_):
            raise BackgroundModelError(f"frame is {frame.depth.shape[1]}x{frame.depth.shape[0]} but the "
                                       f"background model is {self.shape_[1]}x{self.shape_[0]}")

    def _grey_threshold(self):
        if self._threshold is None:
            self._threshold = np.maximum(self.n_sigma * self.grey_std_, self.min_contrast)
        return self._threshold

    def _native(self, small):
        """A reduced-size per-pixel array at native size (nearest pixel)."""
        h, w = self.shape_
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)

    def _native_surface(self):
        """The learnt background surface's depth (NaN where none was learnt) and the depth gap
        that puts a pixel in front of it, metres, at native size."""
        std = self._native(self.depth_std_)
        return self._native(self.depth_centre_), np.maximum(self.depth_sigma * std,
                                                            self.depth_margin)

    def _rarely_ranged(self):
        """Pixels without depth in a fifth of the training frames or more, at native size; None
        for a model without depth, or one whose file holds no ``depth_valid_``."""
        if not self.use_depth or getattr(self, "depth_valid_", None) is None:
            return None
        return self._native((self.depth_valid_ <= 1 - BLANK_SHARE).astype(np.uint8)).view(bool)

    def _native_depth_limits(self, depth_scale):
        """Per-pixel thresholds at native size for depth images in ``depth_scale`` units per
        metre, made once: a pixel is in front of its background where its depth is below
        ``near`` (uint16; 0 where the background is unknown, the top where the arm covered the
        pixel throughout training), and ``unknown`` (bool) where no background depth was learnt."""
        if self._native_limits is None or self._native_limits[0] != depth_scale:
            centre, gap = self._native_surface()
            # pixels always covered by the arm are in front of any background: near = infinity
            covered = self._native(self.always_moving_.astype(np.uint8)).astype(bool)
            known = np.isfinite(centre)
            near = np.where(known, centre - gap, np.where(covered, np.inf, 0.0))
            # an integer depth d is below x exactly where it is below ceil(x)
            near = np.clip(np.ceil(near * depth_scale), 0, np.iinfo(np.uint16).max)
            self._native_limits = (depth_scale, near.astype(np.uint16), ~known & ~covered)
        return self._native_limits[1:]

    def blank_background(self, depth_scale):
        """Where the camera had no depth behind the arm (native size, bool): no background
        surface was learnt, and the pixel had no depth in a fifth of the training frames or
        more (a far wall, a window, a black surface; a still surface would have shown its
        depth), so its depths came from what moved in front; None for a model without depth,
        or one whose file holds no ``depth_valid_``. A fifth, as a surface that showed in a fifth of the
        run is learnt (``known``)."""
        rare = self._rarely_ranged()
        if rare is None:
            return None
        if self._blank is None:
            _, unknown = self._native_depth_limits(depth_scale)
            self._blank = unknown & rare
        return self._blank

    def sometimes_ranged(self, depth_scale):
        """Where a background surface was learnt though the pixel had no depth in a fifth of
        the training frames or more (native size, bool), with that surface's depth and the
        depth gap that puts a pixel in front of it (metres, native size); None as
        :meth:`blank_background`. A still surface the camera ranges only at times is such a
        pixel, and so is the arm itself where it was the only thing the camera ranged: before
        a background the camera never ranged, the arm's own depth, where it stood often
        enough, is learnt as the surface."""
        rare = self._rarely_ranged()
        if rare is None:
            return None
        centre, gap = self._native_surface()
        return rare & np.isfinite(centre), centre, gap

    def predict(self, frame):
        """The moving-arm mask of a frame.

        Parameters
        ----------
        frame : o3dtrack.io.recording.Frame

        Returns
        -------
        ndarray, shape (h, w), bool, native resolution
        """
        self._fitted()
        self._check_frame(frame)
        h, w = self.shape_
        grey = frame.grey_image(self._small).astype(np.float32)
        if self.compensate_gain:
            ratio = (grey[::4, ::4] / np.maximum(self.grey_centre_[::4, ::4], 1.0)).ravel()
            half = ratio.size // 2  # the (upper) median, a quarter of np.median's time
            grey /= max(float(np.partition(ratio, half)[half]), 1e-3)
        moving = (np.abs(grey - self.grey_centre_) > self._grey_threshold()).astype(np.uint8)
        mask = cv2.resize(moving, (w, h), interpolation=cv2.INTER_NEAREST).view(bool)
        if self.use_depth:
            near, unknown = self._native_depth_limits(frame.depth_scale)
            valid = frame.depth > 0
            in_front = valid & (frame.depth < near)
            # colour decides where depth cannot: at a background of unknown depth, and where the
            # depth is missing -- but there only next to arm that depth confirms (a pixel without
            # depth far from the arm is a stereo shadow or out of range, not the arm). A depth at
            # or behind a known background is background whatever the colour: the arm can only
            # come in front of it.
            allowed = cv2.dilate(in_front.view(np.uint8), _NEAR_ARM).view(bool)  # near the arm
            allowed &= ~valid
            allowed |= valid & unknown  # np.where(valid, unknown, near arm) in a fifth of the time
            mask &= allowed
            mask |= in_front
        if self.open_size > 1:  # drop specks: noise beyond the thresholds, flying pixels
            kernel = np.ones((self.open_size, self.open_size), np.uint8)
            mask = cv2.morphologyEx(mask.view(np.uint8), cv2.MORPH_OPEN, kernel).view(bool)
        return mask

    def apply(self, frame):
        """The frame's depth with the background zeroed: uint16, shape (h, w)."""
        return np.where(self.predict(frame), frame.depth, 0).astype(np.uint16)

    # ------------------------------------------------------------------ persistence
    def save(self, path):
        """Write the model as .npz (arrays and JSON parameters; no pickle)."""
        self._fitted()
        arrays = {k: getattr(self, k) for k in vars(self) if k.endswith("_") and not k.startswith("_")
                  and isinstance(getattr(self, k), np.ndarray)}
        meta = {"kind": "kmeans_background", "params": self.get_params(),
                "shape": list(self.shape_), "small": list(self._small)}
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), **arrays)
        return Path(path)

    @classmethod
    def load(cls, path):
        """Read a model written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("kind") != "kmeans_background":
                    raise BackgroundModelError(f"{path}: not a k-means background model")
                model = cls(**meta["params"])
                for key in data.files:
                    if key != "meta":
                        setattr(model, key, data[key])
        except NPZ_ERRORS as exc:
            raise BackgroundModelError(f"{path}: cannot read background model ({exc})") from None
        model.shape_ = tuple(meta["shape"])
        model._small = tuple(meta["small"])
        model._native_limits = model._threshold = model._blank = None
        return model


class MOG2Background:
    """OpenCV's MOG2 subtractor behind the same interface, as a baseline (grey level only).

    Parameters
    ----------
    scale : float
        Images are resized by this factor, as for :class:`KMeansBackground`.
    var_threshold : float
        MOG2's squared Mahalanobis threshold.
    max_frames : int
    """

    def __init__(self, *, scale=0.5, var_threshold=16.0, max_frames=600):
        self.scale = scale
        self.var_threshold = var_threshold
        self.max_frames = max_frames

    def fit(self, frames):
        chosen, count = _training_frames(frames, self.max_frames)
        self.model_ = cv2.createBackgroundSubtractorMOG2(history=count, varThreshold=self.var_threshold,
                                                         detectShadows=False)
        for frame in chosen:
            self.shape_ = frame.depth.shape
            h, w = self.shape_
            self._small = (max(1, round(w * self.scale)), max(1, round(h * self.scale)))
            self.model_.apply(frame.grey_image(self._small))
        return self

    def predict(self, frame):
        check_fitted(self, "model_", how="fit()")
        h, w = self.shape_
        moving = self.model_.apply(frame.grey_image(self._small), learningRate=0)
        return cv2.resize(moving, (w, h), interpolation=cv2.INTER_NEAREST) > 0

    def apply(self, frame):
        return np.where(self.predict(frame), frame.depth, 0).astype(np.uint16)


class _RaySpace:
    """A space in the robot frame seen by a calibrated camera: for each pixel, the depths at
    which its ray is inside, solved once per camera mode. Subclasses give
    ``_interval(steps, origin)``: the ray parameters (metres of depth) between which a ray
    ``origin + t * steps`` (robot frame; steps (h, w, 3) per metre of depth) is inside."""

    def __init__(self, cam2robot):
        self.cam2robot = np.asarray(cam2robot, dtype=float)
        if self.cam2robot.shape != (4, 4):
            raise ValueError(f"Expected (4, 4) transform, got {self.cam2robot.shape}")
        self._limits = None

    @staticmethod
    def mode(frame):
        """What the per-pixel limits depend on: the frame's intrinsics, depth scale and size."""
        return (np.asarray(frame.K, dtype=float).tobytes(), frame.depth_scale, frame.depth.shape)

    def _depth_limits(self, frame):
        """Per pixel, the depths (uint16 units) at which its ray is inside, made once for a
        camera: (rows, cols) of the window holding every such pixel, and low / high there (low >
        high where the ray misses)."""
        K = np.asarray(frame.K, dtype=float)
        key = self.mode(frame)
        if self._limits is not None and self._limits[0] == key:
            return self._limits[1:]
        h, w = frame.depth.shape
        v, u = np.mgrid[0:h, 0:w]
        ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
        d = ray @ self.cam2robot[:3, :3].T  # robot-frame step per metre of depth
        with np.errstate(divide="ignore", invalid="ignore"):
            lo, hi = self._interval(d, self.cam2robot[:3, 3])
        scale = float(frame.depth_scale)
        top = np.iinfo(np.uint16).max
        low = np.clip(np.ceil(np.maximum(lo, 0.0) * scale), 1, top)
        high = np.clip(np.floor(hi * scale), 0, top)
        rows, cols = np.nonzero(low <= high)
        if rows.size == 0:
            window = (slice(0, 0), slice(0, 0))
        else:
            window = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
        self._limits = (key, window, low[window].astype(np.uint16), high[window].astype(np.uint16))
        return self._limits[1:]


class ArmZone(_RaySpace):
    """The space only the arm can be in: above its static base, within the base's radius, up to
    the shoulder block.

    The block that turns with B on top of the base looks the same at every B where its top face
    covers the base axis, so a per-pixel model learns it as background. Once the camera is
    calibrated, any depth inside this zone is arm: nothing else can stand on the base.

    Parameters
    ----------
    cam2robot : ndarray, shape (4, 4)
    radius : float, metres
        Of the zone, about the base axis (the robot frame's z axis).
    bottom, top : float, metres
        Heights above the table between which the zone lies.
    """

    def __init__(self, cam2robot, *, radius, bottom, top):
        super().__init__(cam2robot)
        self.radius, self.bottom, self.top = float(radius), float(bottom), float(top)

    @classmethod
    def for_arm(cls, arm, cam2robot):
        """The zone of an o3dtrack.arm.model.ArmModel (its ``base_zone``), or None where the arm
        description gives no base."""
        zone = arm.base_zone()
        if zone is None:
            return None
        radius, bottom, top = zone
        return cls(cam2robot, radius=radius, bottom=bottom, top=top)

    def _interval(self, d, o):
        # heights: bottom < o_z + t d_z < top
        t1, t2 = (self.bottom - o[2]) / d[..., 2], (self.top - o[2]) / d[..., 2]
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        flat = d[..., 2] == 0
        inside = (self.bottom < o[2]) & (o[2] < self.top)
        lo = np.where(flat, np.where(inside, 0.0, np.inf), lo)
        hi = np.where(flat, np.where(inside, np.inf, -np.inf), hi)
        # radius: |o_xy + t d_xy|^2 < r^2, a quadratic a t^2 + b t + c < 0
        a = d[..., 0] ** 2 + d[..., 1] ** 2
        b = 2 * (o[0] * d[..., 0] + o[1] * d[..., 1])
        c = o[0] ** 2 + o[1] ** 2 - self.radius ** 2
        root = np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))
        hit = (b * b - 4 * a * c > 0) & (a > 0)
        upright = (a == 0) & (c < 0)  # a vertical ray inside the cylinder: the heights decide
        lo = np.where(hit, np.maximum(lo, (-b - root) / (2 * a)), np.where(upright, lo, np.inf))
        hi = np.where(hit, np.minimum(hi, (-b + root) / (2 * a)), np.where(upright, hi, -np.inf))
        return lo, hi

    def add_to(self, mask, frame):
        """Set ``mask`` (h, w, bool) where the frame's depth lies inside the zone; returns it."""
        window, low, high = self._depth_limits(frame)
        depth = frame.depth[window]
        mask[window] |= (depth >= low) & (depth <= high)
        return mask


class ArmReach(_RaySpace):
    """The space the arm can reach: a ball about its shoulder, as far as any of its key points
    goes within the joint limits, and ``margin`` beyond (the surface about the pin lines, a
    tool held past the tool point).

    Parameters
    ----------
    cam2robot : ndarray, shape (4, 4)
    centre : ndarray, shape (3,), robot frame, metres
    radius : float, metres
    """

    #: Beyond the key points' farthest reach: generous, since the ball only keeps far depth
    #: (the edge of a sensor's range) out, and arms carry tools past their tool point.
    MARGIN = 0.1

    def __init__(self, cam2robot, *, centre, radius):
        super().__init__(cam2robot)
        self.centre, self.radius = np.asarray(centre, float), float(radius)

    @classmethod
    def for_arm(cls, arm, cam2robot, margin=MARGIN):
        """The reach of an o3dtrack.arm.model.ArmModel, from its key points over a grid of its joint
        space."""
        lower, upper = arm.limits[:, 0], arm.limits[:, 1]
        grid = np.stack(np.meshgrid(*[np.linspace(lo, hi, 9) for lo, hi in zip(lower, upper)],
                                    indexing="ij"), -1).reshape(-1, 3)
        grid = grid[arm.within_limits(grid)]
        centre = np.array([0.0, 0.0, arm.shoulder_height])
        far = np.linalg.norm(arm.key_points(grid) - centre, axis=-1).max()
        return cls(cam2robot, centre=centre, radius=far + margin)

    def _interval(self, d, o):
        # |o + t d - centre|^2 < r^2: a t^2 + b t + c < 0
        o = o - self.centre
        a = (d * d).sum(-1)
        b = 2 * (d @ o)
        c = o @ o - self.radius ** 2
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        return (np.where(disc > 0, (-b - root) / (2 * a), np.inf),
                np.where(disc > 0, (-b + root) / (2 * a), -np.inf))

    def holds(self, frame, where, depth, gap, zone=None):
        """Which of the pixels ``where`` (h, w, bool) see, at ``depth`` (h, w, metres), a point
        inside the ball and higher above the table than ``gap`` (h, w, metres), and outside the
        cylinder of ``zone`` (an ArmZone) below its top: (h, w, bool)."""

        where = where & (depth > 0)
        rows, cols = np.nonzero(where)
        point = robot_from_camera(points_from_depth(depth, frame.K, 1.0, np.inf, where),
                                  self.cam2robot)
        inside = (np.linalg.norm(point - self.centre, axis=1) < self.radius) \
            & (point[:, 2] > gap[rows, cols])
        if zone is not None:
            inside &= (np.hypot(point[:, 0], point[:, 1]) >= zone.radius) | (point[:, 2] >= zone.top)
        out = np.zeros(where.shape, bool)
        out[rows[inside], cols[inside]] = True
        return out

    def pixels(self, frame, where):
        """Of the pixels ``where`` (h, w, bool) whose ray crosses the ball: their flat indices
        into the frame and the depths (uint16 units) between which they are inside it."""
        window, low, high = self._depth_limits(frame)
        rows, cols = np.nonzero(where[window] & (low <= high))
        flat = (rows + window[0].start) * frame.depth.shape[1] + cols + window[1].start
        return flat, low[rows, cols], high[rows, cols]


class AnyDepth:
    """In place of an :class:`ArmReach` before a camera is calibrated, when there is no robot
    frame to bound the arm's reach: any depth before a background the camera never ranged is
    something in front of it, and while the camera is calibrated only the arm moves there."""

    @staticmethod
    def mode(frame):
        return frame.depth.shape

    @staticmethod
    def pixels(frame, where):
        """The flat indices of the pixels ``where`` (h, w, bool), and the depths (uint16 units)
        between which they count: any."""
        flat = np.flatnonzero(where)
        return flat, np.uint16(1), np.uint16(np.iinfo(np.uint16).max)


class ArmMask:
    """The arm's mask as the trackers use it: a fitted subtractor's mask, plus the depth inside
    the arm's zone, plus the depth within the arm's reach where the background had none, with
    the holes in the arm's depth filled.

    Parameters
    ----------
    subtractor : fitted KMeansBackground or MOG2Background
    zone : ArmZone, optional
    fill_size : int, pixels
        A pixel without depth that a closing of this size puts inside the mask is arm: the
        camera lost its depth (an edge, a grazing face), not the arm (1 turns it off).
    reach : ArmReach or AnyDepth, optional
        Where the subtractor's background had no depth (its ``blank_background``), the colour
        alone decides, and a dark arm before a dark, unranged background is lost; any depth
        there within the arm's reach is something in front of that background: the arm.
    """

    def __init__(self, subtractor, zone=None, fill_size=5, reach=None):
        self.subtractor, self.zone, self.fill_size = subtractor, zone, fill_size
        self.reach = reach
        self._kernel = np.ones((fill_size, fill_size), np.uint8)
        self._blank = None

    @classmethod
    def for_arm(cls, subtractor, arm, cam2robot):
        """The mask of a calibrated camera: ``subtractor``'s, with the zone and the reach of
        ``arm`` (an o3dtrack.arm.model.ArmModel; no zone where its description gives no base)."""
        return cls(subtractor, ArmZone.for_arm(arm, cam2robot),
                   reach=ArmReach.for_arm(arm, cam2robot))

    @classmethod
    def uncalibrated(cls, subtractor):
        """The mask of a camera being calibrated: ``subtractor``'s, with any depth before a
        background it never ranged (:class:`AnyDepth`), and no hole filling (the calibration
        fits the points the camera measured)."""
        return cls(subtractor, fill_size=1, reach=AnyDepth())

    def _blank_background(self, frame):
        """The pixels whose background the camera never ranged (``blank_background``), and,
        with an :class:`ArmReach`, those whose learnt surface is the arm's own: ranged only at
        times, inside the arm's reach above the table and beside the base (whose block the
        zone takes), in stretches that meet the unranged background (``sometimes_ranged``).
        A still surface's dropouts, at its edges or in the arm's shadow, are not beside it."""
        scale = frame.depth_scale
        blank = self.subtractor.blank_background(scale)
        if not isinstance(self.reach, ArmReach) or not blank.any():
            return blank
        made = self.reach.holds(frame, *self.subtractor.sometimes_ranged(scale), zone=self.zone)
        _, labels = cv2.connectedComponents(made.view(np.uint8), connectivity=8)
        edge = cv2.dilate(blank.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool) & made
        meets = np.unique(labels[edge])
        return blank | np.isin(labels, meets[meets > 0])

    def _before_blank(self, mask, frame):
        """Set ``mask`` where the frame has depth within the arm's reach before a background
        the camera never ranged; specks smaller than the subtractor's opening are left out."""
        blank = getattr(self.subtractor, "blank_background", None)
        if blank is None or blank(frame.depth_scale) is None:
            return
        key = self.reach.mode(frame)
        if self._blank is None or self._blank[0] != key:
            self._blank = (key, *self.reach.pixels(frame, self._blank_background(frame)))
        _, flat, low, high = self._blank
        depth = frame.depth.ravel()[flat]
        flat = flat[(depth >= low) & (depth <= high)]
        if not flat.size:
            return
        width = frame.depth.shape[1]
        rows, cols = flat // width, flat % width
        size = getattr(self.subtractor, "open_size", 1)
        top, left = max(rows.min() - size, 0), max(cols.min() - size, 0)
        found = np.zeros((rows.max() + size + 1 - top, cols.max() + size + 1 - left), np.uint8)
        found[rows - top, cols - left] = 1
        if size > 1:
            found = cv2.morphologyEx(found, cv2.MORPH_OPEN, np.ones((size, size), np.uint8))
        part = mask[top:top + found.shape[0], left:left + found.shape[1]]
        part |= found[:part.shape[0], :part.shape[1]].view(bool)

    def predict(self, frame):
        """The arm mask of a frame: ndarray, shape (h, w), bool."""
        mask = self.subtractor.predict(frame)
        if self.zone is not None:
            self.zone.add_to(mask, frame)
        if self.reach is not None:
            self._before_blank(mask, frame)
        if self.fill_size > 1:
            u, v, w, h = cv2.boundingRect(mask.view(np.uint8))
            if w and h:
                pad = self.fill_size
                rows = slice(max(v - pad, 0), v + h + pad)
                cols = slice(max(u - pad, 0), u + w + pad)
                part = mask[rows, cols]
                closed = cv2.morphologyEx(part.view(np.uint8), cv2.MORPH_CLOSE,
                                          self._kernel).view(bool)
                part |= closed & (frame.depth[rows, cols] == 0)
        return mask

    def apply(self, frame):
        """The frame's depth with everything but the arm zeroed: uint16, shape (h, w)."""
        return np.where(self.predict(frame), frame.depth, 0).astype(np.uint16)


def mask_iou(predicted, truth):
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(predicted, truth).sum()
    return float(np.logical_and(predicted, truth).sum() / union) if union else 1.0
