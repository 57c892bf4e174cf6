import numpy as np
import pytest

from o3dtrack.errors import NotFittedError, SmootherError
from o3dtrack.estimators.smoothing import KalmanSmoother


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


def test_a_signal_echoed_through_the_filters_steps_differs_from_it_as_the_filtered_difference(
        rng):
    """The filter is linear and its gains do not depend on the estimates: another signal put
    through the same steps (the robot's state, for the monitor) comes out so that the two
    outputs differ by the filter's output for the two inputs' difference, over misses, a gap
    and a start afresh. Where the other signal has no value, it starts again at its next."""
    truth, measured = _run(rng, n=400)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    stamps = np.arange(400) / 6.0
    stamps[200:] += 10.0
    reference = truth + np.where(np.arange(400)[:, None] >= 300, 0.05, 0.0)  # a slip at 300
    out, echoed = model.filter_echoed(measured, reference, stamps)
    np.testing.assert_array_equal(out, model.filter(measured, stamps))
    np.testing.assert_allclose(out - echoed, model.filter(measured - reference, stamps),
                               atol=1e-12)
    # the echo lags the slip as the filter would: neither at once nor never
    step = echoed[300:320, 0] - truth[300:320, 0]
    assert 0.0 < step[0] < 0.04 and abs(step[-1] - 0.05) < 0.005
    reference[250] = np.nan  # the other signal missing at a frame with an estimate
    _, echoed = model.filter_echoed(measured, reference, stamps)
    assert np.isnan(echoed[250]).all()
    np.testing.assert_allclose(echoed[251], reference[251])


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


def _lost_run(rng, n=900):
    """A run whose fits lose the forearm (R) now and then, as a camera behind the arm does when
    the lower arm hides it: in stretches of 15 frames R is 0.3-0.6 rad off and the fit's residual
    is high; elsewhere the estimates are within 0.01 rad, at a low residual."""
    truth, measured = _run(rng, n=n)
    residuals = rng.normal(0.003, 0.0002, n)
    lost = np.zeros(n, bool)
    for start in rng.choice(np.arange(20, n - 40, 60), n // 120, replace=False):
        lost[start:start + 15] = True
    measured[lost, 2] = truth[lost, 2] + rng.choice([-1, 1], lost.sum()) * rng.uniform(0.3, 0.6,
                                                                                      lost.sum())
    residuals[lost] = rng.normal(0.008, 0.001, lost.sum())
    return truth, measured, residuals, lost


def test_fits_of_a_high_residual_are_trusted_as_little_as_they_were_in_training(rng, tmp_path):
    truth, measured, residuals, lost = _lost_run(rng)
    model = KalmanSmoother(dt=1 / 6).fit(measured).learn_noise(measured, truth, residuals)
    scales = model.noise_scale([0.003, 0.008, np.nan])
    # what was learned: at the lost fits' residual R is far worse than a typical fit, B and L
    # are not; an unknown residual keeps the EM's noise
    assert scales[1, 2] > 100 and np.all(scales[1, :2] < 3) and np.all(scales[0] < 2)
    np.testing.assert_array_equal(scales[2], 1.0)
    # on a new run: smoothed with the residuals, R crosses the lost stretches with the motion
    # before and after them; without, it follows the lost fits part of the way
    truth, measured, residuals, lost = _lost_run(rng)
    plain = np.abs(model.smooth(measured) - truth)[lost, 2].mean()
    weighed = np.abs(model.smooth(measured, residuals=residuals) - truth)[lost, 2].mean()
    online = np.abs(model.filter(measured, residuals=residuals) - truth)[lost, 2].mean()
    assert weighed < 0.3 * plain and weighed < 0.03 and online < 0.5 * plain
    # where the fits are good the smoothing is as it was
    good = np.abs(model.smooth(measured, residuals=residuals) - truth)[~lost].mean()
    assert good < 1.2 * np.abs(model.smooth(measured) - truth)[~lost].mean() + 0.001
    model.save(tmp_path / "k.json")
    np.testing.assert_allclose(KalmanSmoother.load(tmp_path / "k.json").smooth(
        measured, residuals=residuals), model.smooth(measured, residuals=residuals))
    data = model.to_dict()
    data["noise_by_residual"]["residual"] = data["noise_by_residual"]["residual"][::-1]
    with pytest.raises(SmootherError, match="noise by residual"):
        KalmanSmoother.from_dict(data)


def test_too_few_training_estimates_leave_the_noise_fixed(rng):
    truth, measured, residuals, _ = _lost_run(rng, n=200)
    model = KalmanSmoother(dt=1 / 6).fit(measured).learn_noise(measured[:100], truth[:100],
                                                               residuals[:100])
    assert model.noise_scales_ is None
    np.testing.assert_allclose(model.smooth(measured, residuals=residuals), model.smooth(measured))


def test_the_tracking_loop_gives_the_smoother_each_estimates_residual(rng, arm):
    from dataclasses import replace

    from o3dtrack.io.result import TrackResult
    from o3dtrack.tracking.loop import filtered, smoothed

    truth, measured, residuals, _ = _lost_run(rng)
    model = KalmanSmoother(dt=1 / 6).fit(measured).learn_noise(measured, truth, residuals)
    truth, measured, residuals, lost = _lost_run(rng)
    results = [TrackResult("ok", m, None, r) for m, r in zip(measured, residuals)]
    blind = [replace(r, residual=None) for r in results]

    def lost_error(out):
        return np.abs(np.array([r.angles for r in out]) - truth)[lost, 2].mean()

    assert lost_error(smoothed(results, model, arm)) < 0.3 * lost_error(smoothed(blind, model, arm))
    with_residuals, without = model.online(), model.online()
    assert lost_error([filtered(r, with_residuals, arm) for r in results]) < \
        0.5 * lost_error([filtered(r, without, arm) for r in blind])


def _lasting_errors(rng, truth, noise=0.01, keep=0.8):
    """Errors that last a few frames, as a fit's that follows the pose: AR(1), ``noise`` rad
    per angle, each frame keeping ``keep`` of the last frame's error."""
    errors = np.zeros_like(truth)
    errors[0] = rng.normal(0, noise, 3)
    for i in range(1, len(truth)):
        errors[i] = keep * errors[i - 1] + rng.normal(0, noise * np.sqrt(1 - keep ** 2), 3)
    return errors


@pytest.mark.slow
def test_noise_learned_from_the_truth_smooths_lasting_errors_better_than_em(rng, tmp_path):
    truth, _ = _run(rng, n=600)
    measured = truth + _lasting_errors(rng, truth)
    model = KalmanSmoother(dt=1 / 6).fit(measured)
    online = model.filter(measured)
    model.learn_from_truth(measured, truth)
    Q, R = model.smooth_covariances_
    # the observation noise is the errors' own: 0.01 rad per angle
    np.testing.assert_allclose(np.sqrt(np.diag(R)), 0.01, rtol=0.25)
    np.testing.assert_array_equal(model.filter(measured), online)  # the online filter keeps EM's

    # a run it was not learned on: the same arm's motion, other errors
    test_truth, _ = _run(rng, n=600)
    test = test_truth + _lasting_errors(rng, test_truth)
    learned = np.abs(model.smooth(test) - test_truth).mean()
    model.smooth_covariances_ = None
    by_em = np.abs(model.smooth(test) - test_truth).mean()
    assert learned < 0.9 * by_em

    # kept with the smoother, and a smoother saved without it smooths with EM's noise
    model.learn_from_truth(measured, truth)
    model.save(tmp_path / "kalman.json")
    loaded = KalmanSmoother.load(tmp_path / "kalman.json")
    np.testing.assert_allclose(loaded.smooth(test), model.smooth(test))
    # too few frames with a truth: nothing learned
    assert KalmanSmoother(dt=1 / 6).fit(measured).learn_from_truth(
        measured[:100], truth[:100]).smooth_covariances_ is None
