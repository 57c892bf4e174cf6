import numpy as np
import pytest

from o3dtrack.background import (
    ArmMask,
    ArmZone,
    BackgroundModelError,
    KMeansBackground,
    MOG2Background,
    background_depth,
    mask_iou,
    two_means,
)
from o3dtrack.cloud import points_from_depth, robot_from_camera
from o3dtrack.errors import NotFittedError
from o3dtrack.io import Recording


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
def fitted(rig_runs):
    train = Recording(rig_runs / "train" / "left")
    return {"depth": KMeansBackground().fit(train),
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
    from o3dtrack.bench import learnable_pixels, mask_scores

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
    from o3dtrack.bench import mask_scores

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
