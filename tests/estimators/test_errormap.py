"""A fit's error as a function of the pose, learned from errors of known size."""

import numpy as np
import pytest

from o3dtrack.estimators.errormap import BANDWIDTHS, ErrorMap


def _errors(rng, poses, scale_deg):
    """Gaussian errors (n, 3), radians, of the standard deviation ``scale_deg`` per pose."""
    return np.radians(scale_deg)[:, None] * rng.standard_normal((len(poses), 3))


def test_the_map_learns_where_the_errors_are_large(rng, tmp_path):
    # a sweep of the base angle; the fit errs 0.3 degrees on one side, 1.2 on the other
    n = 3000
    poses = np.stack([np.linspace(0.3, 2.8, n), rng.uniform(0.6, 2.2, n),
                      rng.uniform(0.0, 1.2, n)], axis=1)
    scale = np.where(poses[:, 0] < 1.5, 0.3, 1.2)
    emap = ErrorMap.fit(poses, _errors(rng, poses, scale))
    # far from the step, the spread is the noise's standard deviation
    low, high = emap.spread([0.6, 1.4, 0.6]), emap.spread([2.4, 1.4, 0.6])
    np.testing.assert_allclose(np.degrees(low), 0.3, rtol=0.25)
    np.testing.assert_allclose(np.degrees(high), 1.2, rtol=0.25)
    # a step so sharp is told with a kernel narrower than the sweep
    assert emap.bandwidth < BANDWIDTHS[-1]
    # far from every training pose: the run's overall error
    far = emap.spread([20.0, 20.0, 20.0])
    np.testing.assert_allclose(far, np.sqrt(np.pi / 2) * np.abs(emap.errors).mean(axis=0))
    emap.save(tmp_path / "errors.npz")
    again = ErrorMap.load(tmp_path / "errors.npz")
    np.testing.assert_allclose(again.spread([0.6, 1.4, 0.6]), low, rtol=1e-5)
    assert again.bandwidth == emap.bandwidth


def test_errors_that_do_not_depend_on_the_pose_give_the_same_spread_everywhere(rng):
    n = 2000
    poses = rng.uniform(0.0, 2.5, (n, 3))
    emap = ErrorMap.fit(poses, _errors(rng, poses, np.full(n, 0.5)))
    spreads = np.degrees(np.sqrt(np.pi / 2) * emap.mean_abs(rng.uniform(0.0, 2.5, (200, 3))))
    np.testing.assert_allclose(spreads, 0.5, rtol=0.2)


def test_too_few_frames_give_no_map_and_a_bad_file_a_clear_error(tmp_path):
    from o3dtrack.errors import ModelError

    assert ErrorMap.fit(np.zeros((5, 3)), np.ones((5, 3))) is None
    bad = tmp_path / "errors.npz"
    bad.write_text("not a map")
    with pytest.raises(ModelError, match="unreadable error map"):
        ErrorMap.load(bad)
