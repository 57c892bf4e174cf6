import numpy as np
import pytest

from o3dtrack.errors import CorrectionError, NotFittedError
from o3dtrack.estimators.correction import CORRECTIONS, HuberNystroem, load_correction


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


def test_held_out_fits_are_corrected_without_their_own_part_of_the_run(rng):
    from o3dtrack.tracking.models import HELD_OUT_FOLDS, held_out_predictions

    n = 1000
    truth = rng.uniform([0.3, 0.2, 0.1], [2.8, 1.8, 1.5], (n, 3))
    truth = truth[np.argsort(truth[:, 0])]  # the run sweeps B: each part is a range of B
    raw = truth + 0.02 + rng.normal(0, 0.002, truth.shape)  # a bias every part shares
    part = np.arange(n) * HELD_OUT_FOLDS // n
    raw[part == 2] += 0.05  # and one only the third part's poses have: no other part can teach it
    raw[::97] = np.nan  # no fit
    held = held_out_predictions("huber", raw, truth)
    assert np.isnan(held[::97]).all() and np.isfinite(np.delete(held, np.s_[::97], 0)).all()
    error = np.abs(held - truth)
    others = (part != 2) & np.isfinite(raw).all(axis=1)
    # the shared bias is learnt from the other parts, the third part's own is not: held out
    assert np.nanmean(error[part == 2]) > 0.03
    assert np.nanmean(error[others]) < 0.4 * np.nanmean(error[part == 2])
    # corrected by a correction fitted on the whole run, the third part would look fine
    whole = CORRECTIONS["huber"]().fit(raw[np.isfinite(raw).all(axis=1)],
                                       truth[np.isfinite(raw).all(axis=1)])
    third = (part == 2) & np.isfinite(raw).all(axis=1)
    assert np.abs(whole.predict(raw[third]) - truth[third]).mean() < 0.6 * np.nanmean(error[part == 2])
