import numpy as np
import pytest

from o3dtrack.errors import NotFittedError
from o3dtrack.smoothing import KalmanSmoother, SmootherError


def _run(rng, n=900, noise=0.01):
    t = np.arange(n) / 6.0
    truth = np.stack([1.5 + 0.6 * np.sin(0.2 * t), 0.9 + 0.3 * np.sin(0.13 * t + 1),
                      0.5 + 0.2 * np.cos(0.17 * t)], axis=1)
    measured = truth + rng.normal(0, noise, truth.shape)
    measured[::40] = np.nan  # misses
    return truth, measured


def test_em_learns_the_noise_and_smoothing_beats_the_raw_estimates(rng):
    truth, measured = _run(rng)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    # the observation noise EM finds is the noise put in (0.01 rad per angle)
    np.testing.assert_allclose(np.sqrt(np.diag(model.observation_covariance_)), 0.01, rtol=0.25)
    raw = np.nanmean(np.abs(measured - truth))
    offline = np.abs(model.smooth(measured) - truth).mean()
    online = np.abs(model.filter(measured)[20:] - truth[20:]).mean()
    assert offline < 0.5 * raw and online < 0.8 * raw and offline < online
    # misses get an estimate too (interpolated offline)
    assert np.isfinite(model.smooth(measured)).all()


def test_online_filter_never_looks_ahead(rng):
    truth, measured = _run(rng, n=200)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    changed = measured.copy()
    changed[150:] += 0.5
    np.testing.assert_array_equal(model.filter(measured)[:150], model.filter(changed)[:150])
    assert not np.allclose(model.smooth(measured)[140:150], model.smooth(changed)[140:150])


def test_round_trip_and_errors(rng, tmp_path):
    _, measured = _run(rng, n=200)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    model.save(tmp_path / "k.json")
    loaded = KalmanSmoother.load(tmp_path / "k.json")
    np.testing.assert_allclose(loaded.smooth(measured), model.smooth(measured))
    with pytest.raises(NotFittedError, match="not fitted"):
        KalmanSmoother().smooth(measured)
    with pytest.raises(SmootherError, match="at least 10"):
        KalmanSmoother().fit(np.full((30, 3), np.nan))
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(SmootherError, match="cannot read smoother|malformed"):
        KalmanSmoother.load(tmp_path / "bad.json")


def test_after_a_gap_in_the_frame_times_the_filter_starts_afresh(rng):
    """After a 10 s gap the arm may be anywhere: with the frame times, the filter follows the new
    estimates at once; assuming one frame interval, it lags behind them."""
    truth, measured = _run(rng, n=400)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    stamps = np.arange(400) / 6.0
    stamps[200:] += 10.0
    jumped = measured.copy()
    jumped[200:] += 0.4  # the arm moved during the gap
    with_times = model.filter(jumped, stamps)
    without = model.filter(jumped)
    err = lambda out: np.nanmean(np.abs(out[200:205] - (truth[200:205] + 0.4)))  # noqa: E731
    assert err(with_times) < 0.03 < err(without)
    smoothed = model.smooth(jumped, stamps)
    assert np.nanmean(np.abs(smoothed[195:205] - np.where(np.arange(195, 205)[:, None] >= 200,
                                                          truth[195:205] + 0.4, truth[195:205]))) < 0.01


def test_stretches_of_one_or_two_frames_pass_through(rng):
    _, measured = _run(rng, n=200)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    few = measured[1:4]
    stamps = np.array([0.0, 10.0, 10.2])  # a lone frame, then a stretch of two
    np.testing.assert_allclose(model.smooth(few, stamps), few)


def test_the_online_filter_holds_over_a_long_run_at_a_cameras_top_rate(rng):
    """Fitted at 6 FPS, run at 90 FPS for 20000 frames (3.7 minutes, a few frames dropped): the
    covariance stays positive definite and the filter keeps to the motion, within the noise."""
    _, measured = _run(rng, n=900, noise=0.003)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    online = model.online()
    t, errors = 0.0, []
    for _ in range(20000):
        t += (1 + (rng.random() < 0.05)) / 90
        truth = np.array([1.5, 0.9, 0.5]) + 0.3 * np.sin(0.5 * t)
        errors.append(np.abs(online.update(truth + rng.normal(0, 0.003, 3), t) - truth).max())
    assert np.linalg.eigvalsh(online._cov).min() > 0
    assert np.mean(errors[-1000:]) < 0.003
