import numpy as np
import pytest

from o3dtrack.errors import BackgroundModelError, NotFittedError
from o3dtrack.io.recording import Recording
from o3dtrack.vision.background import (
    ArmMask,
    ArmReach,
    ArmZone,
    KMeansBackground,
    MOG2Background,
    background_depth,
    mask_iou,
    two_means,
)
from o3dtrack.vision.cloud import points_from_depth, robot_from_camera


def test_two_means_finds_both_clusters_per_pixel(rng):
    t, p = 400, 50
    low, high = rng.uniform(20, 80, p), rng.uniform(150, 220, p)
    share = rng.uniform(0.2, 0.8, p)
    pick = rng.random((t, p)) < share
    x = np.where(pick, high, low) + rng.normal(0, 3.0, (t, p))
    centres, counts, stds = two_means(x.astype(np.float32))
    np.testing.assert_allclose(centres[0], low, atol=1.0)
    np.testing.assert_allclose(centres[1], high, atol=1.0)
    np.testing.assert_allclose(stds, 3.0, rtol=0.2)
    np.testing.assert_array_equal(counts[1], pick.sum(axis=0))


def test_background_depth_is_the_far_surface_where_things_moved(rng):
    t, p = 300, 40
    wall = rng.uniform(0.8, 1.5, p)
    noise = 0.004 * wall ** 2
    z = wall + rng.normal(0, 1, (t, p)) * noise
    arm = rng.random((t, p)) < 0.45  # the arm in front 45% of the time, at changing depths
    z = np.where(arm, wall - rng.uniform(0.05, 0.3, (t, p)), z).astype(np.float32)
    centre, std, seen = background_depth(z, np.ones(p, bool))
    np.testing.assert_allclose(centre, wall, atol=2e-3)
    np.testing.assert_allclose(seen, 1 - arm.mean(axis=0), atol=0.05)


@pytest.fixture(scope="module")
def fitted(rig_runs, train_backgrounds):
    train = Recording(rig_runs / "train" / "left")
    return {"depth": train_backgrounds["left"],
            "grey": KMeansBackground(use_depth=False).fit(train),
            "mog2": MOG2Background().fit(train)}


def scores(model, recording):
    return [mask_iou(model.predict(f), f.mask == 255) for f in recording]


def test_kmeans_with_depth_finds_the_arm(fitted, rig_runs):
    test = Recording(rig_runs / "test" / "left")
    iou = {name: np.mean(scores(model, test)) for name, model in fitted.items()}
    # pixels the arm covered through all of training (beside the base) cannot be learnt, which
    # caps any per-pixel subtractor near 0.75 on these runs; the links themselves come out whole
    assert iou["depth"] > 0.6
    assert iou["depth"] > iou["grey"] + 0.1 and iou["depth"] > iou["mog2"] + 0.1
    frame = test.frame(3)
    depth = fitted["depth"].apply(frame)
    assert depth.dtype == np.uint16 and (depth > 0).sum() == fitted["depth"].predict(frame).sum() \
        - (fitted["depth"].predict(frame) & (frame.depth == 0)).sum()


def test_kmeans_gets_the_pixels_it_can_learn(fitted, rig_runs):
    """On pixels the training run showed free of the arm, the mask matches the simulator's."""
    from o3dtrack.experiments.bench import learnable_pixels, mask_scores

    train, test = (Recording(rig_runs / run / "left") for run in ("train", "test"))
    learnable = learnable_pixels(train)
    _, score = mask_scores(fitted["depth"], test, learnable)
    _, grey = mask_scores(fitted["grey"], test, learnable)
    assert score["iou_learnable"] > 0.8 and score["iou_learnable"] > score["iou"]
    assert score["iou_learnable"] > grey["iou_learnable"] + 0.2


def test_save_load_round_trip(fitted, rig_runs, tmp_path):
    frame = Recording(rig_runs / "test" / "left").frame(5)
    path = fitted["depth"].save(tmp_path / "bg.npz")
    loaded = KMeansBackground.load(path)
    np.testing.assert_array_equal(loaded.predict(frame), fitted["depth"].predict(frame))
    assert loaded.get_params() == fitted["depth"].get_params()


def test_errors(fitted, rig_runs, tmp_path):
    frame = Recording(rig_runs / "test" / "left").frame(0)
    with pytest.raises(NotFittedError, match="not fitted"):
        KMeansBackground().predict(frame)
    small = type(frame)(0, 0.0, frame.color[:100, :100], frame.depth[:100, :100], frame.K,
                        1000.0)
    with pytest.raises(BackgroundModelError, match="frame is 100x100 but the background model is 640x480"):
        fitted["depth"].predict(small)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(BackgroundModelError, match="cannot read background model"):
        KMeansBackground.load(tmp_path / "bad.npz")


def test_arm_zone_is_the_space_above_the_base(arm, rig_runs):
    """The zone's per-pixel depth limits pick exactly the pixels whose point lies inside the
    cylinder above the base, and those see the arm's moving parts."""
    test = Recording(rig_runs / "test" / "left")
    zone = ArmZone.for_arm(arm, test.cam2robot)
    assert zone.radius == arm.base_radius and zone.bottom > arm.base_height
    seen = 0
    for frame in test:
        inside = zone.add_to(np.zeros(frame.depth.shape, bool), frame)
        points = robot_from_camera(points_from_depth(frame.depth, frame.K,
                                                     frame.depth_scale, depth_max=10.0),
                                   test.cam2robot)
        r, z = np.hypot(points[:, 0], points[:, 1]), points[:, 2]
        expected = (r < zone.radius) & (z > zone.bottom) & (z < zone.top)
        got = inside[frame.depth > 0]
        # only a point within a depth step (1 mm) of the zone's surface may fall either way
        edge = (np.abs(r - zone.radius) < 1e-3) | (np.abs(z - zone.bottom) < 1e-3) \
            | (np.abs(z - zone.top) < 1e-3)
        np.testing.assert_array_equal(got[~edge], expected[~edge])
        assert (frame.mask[inside] == 255).mean() > 0.95  # the turret and the lower arm's root
        seen += inside.sum()
    assert seen > 200 * len(test)


def test_arm_mask_completes_what_no_pixel_can_learn(arm, fitted, rig_runs):
    """With the calibration's zone, the mask reaches the turret the per-pixel model misses."""
    from o3dtrack.experiments.bench import mask_scores

    test = Recording(rig_runs / "test" / "left")
    alone = mask_scores(fitted["depth"], test, None)[1]["iou"]
    mask = ArmMask.for_arm(fitted["depth"], arm, test.cam2robot)
    completed = mask_scores(mask, test, None)[1]["iou"]
    assert completed > 0.85 and completed > alone + 0.1
    # a calibration 10 mm off puts the base's top face or the table into the mask
    shifted = test.cam2robot.copy()
    shifted[2, 3] += 0.01
    off = mask_scores(ArmMask.for_arm(fitted["depth"], arm, shifted), test, None)[1]["iou"]
    assert off < completed - 0.02
    # without depth holes filled and without a zone it is the subtractor's mask
    frame = test.frame(2)
    np.testing.assert_array_equal(ArmMask(fitted["depth"], fill_size=1).predict(frame),
                                  fitted["depth"].predict(frame))


def _unranged(frame, region):
    """The frame as its camera would see it before a black wall beyond its range in ``region``
    (h, w, bool): no depth there but the arm's, and everything there black, the arm too."""
    arm = frame.mask == 255
    depth = np.where(region & ~arm, 0, frame.depth).astype(np.uint16)
    color = np.where(region[..., None], 10, frame.color).astype(np.uint8)
    return type(frame)(frame.index, frame.timestamp, color, depth, frame.K, frame.depth_scale,
                       mask=frame.mask)


def test_arm_mask_takes_depth_within_reach_before_a_background_without_depth(arm, rig_runs):
    """A dark arm before a dark wall the camera cannot range: colour cannot tell them apart and
    the background has no depth to be in front of, so the subtractor alone loses the arm
    there. The mask takes any depth within the arm's reach there, and nothing beyond it; the
    mask of a camera being calibrated takes any depth there."""
    train, test = (Recording(rig_runs / run / "left") for run in ("train", "test"))
    h, w = train.frame(0).depth.shape
    region = np.zeros((h, w), bool)
    region[: h // 2] = True  # the upper half: the links above the base
    model = KMeansBackground().fit([_unranged(f, region) for f in train])
    assert model.blank_background(train.depth_scale)[: h // 2].mean() > 0.9
    mask = ArmMask.for_arm(model, arm, test.cam2robot)
    plain = ArmMask(model, ArmZone.for_arm(arm, test.cam2robot))
    uncalibrated = ArmMask.uncalibrated(model)
    arm_made = model.sometimes_ranged(train.depth_scale)[0] & region
    found = kept = wrong = total = 0
    bare = bare_wrong = made = made_found = 0
    for frame in test:
        frame = _unranged(frame, region)
        arm_px = (frame.mask == 255) & region & (frame.depth > 0)
        got = mask.predict(frame)
        found += (got & arm_px).sum()
        kept += (plain.predict(frame) & arm_px).sum()
        wrong += (got & ~(frame.mask == 255) & (frame.depth > 0)).sum()
        total += arm_px.sum()
        got = uncalibrated.predict(frame)
        bare += (got & arm_px).sum()
        bare_wrong += (got & ~(frame.mask == 255) & (frame.depth > 0)).sum()
        made += (arm_px & arm_made).sum()
        made_found += (mask.predict(frame) & arm_px & arm_made).sum()
    assert kept < 0.3 * total  # what the subtractor alone keeps of the arm there
    # the short training run covers some pixels with the arm in most of its frames: those
    # stay the subtractor's to judge
    assert found > 0.75 * total
    assert wrong < 0.02 * total
    # where the short run's arm stood often enough for its depth to be learnt as the surface,
    # the surface is inside the arm's reach and was ranged only at times: it is the arm's
    assert made > 0.01 * total
    assert made_found > 0.9 * made
    # before calibration (no robot frame, no reach) any depth before the wall is taken
    assert bare > 0.5 * total
    assert bare_wrong < 0.02 * total
    # depth beyond the arm's reach before that wall (the edge of the sensor's range) is not arm
    frame = _unranged(test.frame(0), region)
    reach = ArmReach.for_arm(arm, test.cam2robot)
    far = frame.depth.copy()
    far[region & (frame.mask != 255)] = int((np.linalg.norm(test.cam2robot[:3, 3]) + reach.radius
                                             + 0.3) * frame.depth_scale)
    far_frame = type(frame)(0, 0.0, frame.color, far, frame.K, frame.depth_scale, mask=frame.mask)
    got = mask.predict(far_frame)
    assert not (got & region & (frame.mask != 255)).any()
    # a subtractor whose file holds no share of frames with depth per pixel has no pixels
    # ranged only at times: the mask is the zone's and the subtractor's alone
    del model.depth_valid_
    model._blank = None
    np.testing.assert_array_equal(mask.predict(frame), plain.predict(frame))


def test_arm_reach_holds_every_pose_of_the_arm(arm):
    """The reach ball's per-pixel depth limits hold each key point of the arm at any pose."""
    rng = np.random.default_rng(4)
    cam2robot = np.eye(4)
    cam2robot[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looking along +x, from behind
    cam2robot[:3, 3] = [-0.8, 0.0, 0.2]
    reach = ArmReach.for_arm(arm, cam2robot)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    frame = type("F", (), {"K": K, "depth_scale": 1000.0, "depth": np.zeros((480, 640), np.uint16)})
    window, low, high = reach._depth_limits(frame)
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    states = rng.uniform(lo, hi, (5000, 3))
    points = arm.key_points(states[arm.within_limits(states)]).reshape(-1, 3)
    cam = (points - cam2robot[:3, 3]) @ cam2robot[:3, :3]
    u = np.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    z = np.round(cam[:, 2] * 1000).astype(int)
    seen = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
    assert seen.mean() > 0.9
    u, v, z = u[seen], v[seen], z[seen]
    rows, cols = v - window[0].start, u - window[1].start
    assert (rows >= 0).all() and (cols >= 0).all()
    assert ((low[rows, cols] <= z) & (z <= high[rows, cols])).all()
    # and the ball is no bigger than the arm's reach and its margin
    farthest = np.linalg.norm(points - reach.centre, axis=1).max()
    assert farthest + ArmReach.MARGIN - 0.01 < reach.radius <= farthest + ArmReach.MARGIN + 0.01
