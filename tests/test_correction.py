import numpy as np
import pytest

from o3dtrack.correction import CORRECTIONS, CorrectionError, HuberNystroem, load_correction
from o3dtrack.errors import NotFittedError


@pytest.mark.parametrize("kind", sorted(CORRECTIONS))
def test_learns_a_smooth_bias_and_ignores_outliers(kind, rng, tmp_path):
    x = rng.uniform([0.3, 0.2, 0.1], [2.8, 1.8, 1.5], (800, 3))
    bias = 0.03 * np.sin(2 * x[:, [1, 2, 0]]) + 0.01  # a smooth, angle-dependent fit error
    y = x - bias + rng.normal(0, 0.002, x.shape)
    y[::25] += rng.normal(0, 0.3, (len(y[::25]), 3))  # 4% gross outliers (lost fits)
    params = {"huber": {"n_components": 150, "alpha": 0.1}, "sgd": {"n_components": 150}, "mlp": {}}
    model = CORRECTIONS[kind](**params[kind]).fit(x, y)
    test = rng.uniform([0.3, 0.2, 0.1], [2.8, 1.8, 1.5], (200, 3))
    truth = test - (0.03 * np.sin(2 * test[:, [1, 2, 0]]) + 0.01)
    before = np.abs(test - truth).mean()
    after = np.abs(model.predict(test) - truth).mean()
    assert after < {"huber": 0.25, "sgd": 0.5, "mlp": 0.5}[kind] * before
    model.save(tmp_path / "c.npz")
    loaded = load_correction(tmp_path / "c.npz")
    assert type(loaded) is type(model)
    np.testing.assert_allclose(loaded.predict(test), model.predict(test))


def test_unfitted_and_bad_shapes(tmp_path):
    with pytest.raises(NotFittedError, match="not fitted"):
        HuberNystroem().predict(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"Expected angles of shape \(n, 3\), got \(4,\)"):
        HuberNystroem().fit(np.zeros(4), np.zeros(4))
    (tmp_path / "x.npz").write_bytes(b"junk")
    with pytest.raises(CorrectionError, match="cannot read correction model"):
        HuberNystroem.load(tmp_path / "x.npz")


def test_lost_training_fits_are_found_from_the_runs_own_error(rng):
    from o3dtrack.models import _lost_fits

    truth = rng.uniform([0.3, 0.2, 0.1], [2.8, 1.8, 1.5], (1000, 3))
    raw = truth + 0.01 * np.sin(2 * truth) + rng.normal(0, np.radians(0.5), truth.shape)
    lost = np.zeros(len(raw), bool)
    lost[rng.choice(len(raw), 80, replace=False)] = True
    raw[lost, 2] += np.radians(15.0)  # the forearm fitted in the wrong basin
    raw[5] = np.nan  # a frame without a fit is neither
    use = np.isfinite(raw).all(axis=1)
    found = _lost_fits(raw, truth, use)
    assert found[lost].mean() > 0.95
    assert found[~lost & use].mean() < 0.03
    assert not found[5]
    # near-perfect fits: none of them is lost
    assert not _lost_fits(truth + 1e-9, truth, np.ones(len(truth), bool)).any()
