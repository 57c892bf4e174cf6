import numpy as np
import pytest

from o3dtrack.correction import CorrectionError, HuberNystroem


def test_learns_a_smooth_bias_and_ignores_outliers(rng, tmp_path):
    x = rng.uniform([0.3, 0.2, 0.1], [2.8, 1.8, 1.5], (800, 3))
    bias = 0.03 * np.sin(2 * x[:, [1, 2, 0]]) + 0.01  # a smooth, angle-dependent fit error
    y = x - bias + rng.normal(0, 0.002, x.shape)
    y[::25] += rng.normal(0, 0.3, (len(y[::25]), 3))  # 4% gross outliers (lost fits)
    model = HuberNystroem(n_components=150, alpha=0.1).fit(x, y)
    test = rng.uniform([0.3, 0.2, 0.1], [2.8, 1.8, 1.5], (200, 3))
    truth = test - (0.03 * np.sin(2 * test[:, [1, 2, 0]]) + 0.01)
    before = np.abs(test - truth).mean()
    after = np.abs(model.predict(test) - truth).mean()
    assert after < 0.25 * before
    model.save(tmp_path / "c.npz")
    np.testing.assert_allclose(HuberNystroem.load(tmp_path / "c.npz").predict(test), model.predict(test))


def test_unfitted_and_bad_shapes(tmp_path):
    with pytest.raises(CorrectionError, match="not fitted"):
        HuberNystroem().predict(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"Expected angles of shape \(n, 3\), got \(4,\)"):
        HuberNystroem().fit(np.zeros(4), np.zeros(4))
    (tmp_path / "x.npz").write_bytes(b"junk")
    with pytest.raises(CorrectionError, match="cannot read correction model"):
        HuberNystroem.load(tmp_path / "x.npz")
