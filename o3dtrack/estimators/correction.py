"""Correction of the graph fit (paper section 2.2, Fig. 7): learnt maps from fit to robot state.

Each learns, on the training run, the difference between the robot's logged angles and the fit's
angles, as a function of the fit's angles, and adds it back: ``y = x + f(x)``. Three regressors,
as the paper compared them:

- ``huber``: scikit-learn's HuberRegressor on Nyström RBF features (the paper's best, the default);
- ``sgd``: SGDRegressor (Huber loss) on the same features;
- ``mlp``: MLPRegressor on the standardised angles.

They are fitted with scikit-learn; the learnt state is copied out into plain arrays and saved as
``.npz`` with a JSON header (no pickle: a model file cannot run code), and prediction is a few
numpy lines over those arrays.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.kernel_approximation import Nystroem
from sklearn.linear_model import HuberRegressor, SGDRegressor
from sklearn.neural_network import MLPRegressor

from o3dtrack.errors import NPZ_ERRORS, CorrectionError, check_fitted


class _Correction:
    """Shared shape: keyword parameters, ``fit`` -> self, arrays ending in ``_``, .npz save/load."""

    kind = ""
    _params = ()
    _arrays = ()

    def get_params(self):
        return {k: getattr(self, k) for k in self._params}

    def fit(self, X, y):
        """Learn from fit angles ``X`` (n, 3) and true angles ``y`` (n, 3), radians."""
        X, y = _check(X), _check(y)
        if len(X) != len(y):
            raise ValueError(f"Expected as many targets as inputs, got {len(y)} and {len(X)}")
        self.mean_, self.scale_ = X.mean(axis=0), X.std(axis=0) + 1e-9
        with warnings.catch_warnings():  # an iteration cap reached is no reason to alarm the user
            warnings.simplefilter("ignore", ConvergenceWarning)
            self._fit_delta((X - self.mean_) / self.scale_, y - X)
        return self

    def predict(self, X):
        """Corrected angles (n, 3), radians, for fit angles ``X`` (n, 3)."""
        check_fitted(self, "mean_")
        X = _check(X)
        return X + self._delta((X - self.mean_) / self.scale_)

    def save(self, path):
        arrays = {k: np.asarray(getattr(self, k)) for k in ("mean_", "scale_", *self._arrays)}
        meta = {"kind": self.kind, "params": self.get_params()}
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path):
        """A saved correction (of whichever kind the file holds)."""
        return load_correction(path)

    @classmethod
    def _from_file(cls, data, meta):
        model = cls(**meta["params"])
        for key in ("mean_", "scale_", *cls._arrays):
            setattr(model, key, data[key])
        return model


class HuberNystroem(_Correction):
    """Huber regression of the fit's error on Nyström RBF features of the standardised angles.

    Parameters
    ----------
    n_components : int
        Nyström landmarks.
    gamma : float or None
        RBF width on standardised inputs (default 1 / n_features).
    epsilon, alpha : float
        HuberRegressor's outlier threshold and L2 penalty.
    seed : int

    Attributes
    ----------
    mean_, scale_ : ndarray, shape (3,)
    components_ : ndarray, shape (m, 3)
    normalization_ : ndarray, shape (m, m)
    gamma_ : float
    coef_ : ndarray, shape (3, m)
    intercept_ : ndarray, shape (3,)
    """

    kind = "huber_nystroem"
    _params = ("n_components", "gamma", "epsilon", "alpha", "seed")
    _arrays = ("components_", "normalization_", "gamma_", "coef_", "intercept_")

    def __init__(self, *, n_components=100, gamma=None, epsilon=1.35, alpha=10.0, seed=0):
        self.n_components = n_components
        self.gamma = gamma
        self.epsilon = epsilon
        self.alpha = alpha
        self.seed = seed

    def _features(self, Z):
        d2 = ((Z[:, None, :] - self.components_[None]) ** 2).sum(axis=2)
        return np.exp(-float(self.gamma_) * d2) @ self.normalization_.T

    def _fit_features(self, Z):
        self.gamma_ = 1.0 / Z.shape[1] if self.gamma is None else float(self.gamma)
        nys = Nystroem(kernel="rbf", gamma=self.gamma_, n_components=min(self.n_components, len(Z)),
                       random_state=self.seed).fit(Z)
        self.components_, self.normalization_ = nys.components_, nys.normalization_
        return self._features(Z)

    def _regressor(self):
        return HuberRegressor(epsilon=self.epsilon, alpha=self.alpha, max_iter=500)

    def _fit_delta(self, Z, delta):
        F = self._fit_features(Z)
        fitted = [self._regressor().fit(F, delta[:, j]) for j in range(delta.shape[1])]
        self.coef_ = np.array([r.coef_ for r in fitted])
        self.intercept_ = np.array([np.ravel(r.intercept_)[0] for r in fitted])

    def _delta(self, Z):
        return self._features(Z) @ self.coef_.T + self.intercept_


class SGDNystroem(HuberNystroem):
    """Stochastic-gradient linear regression (Huber loss) on the same Nyström features."""

    kind = "sgd_nystroem"
    _params = ("n_components", "gamma", "epsilon", "alpha", "seed")

    def __init__(self, *, n_components=100, gamma=None, epsilon=0.01, alpha=1e-4, seed=0):
        super().__init__(n_components=n_components, gamma=gamma, epsilon=epsilon, alpha=alpha,
                         seed=seed)

    def _regressor(self):
        return SGDRegressor(loss="huber", epsilon=self.epsilon, alpha=self.alpha, max_iter=2000,
                            tol=1e-6, random_state=self.seed)


class MLPCorrection(_Correction):
    """A small ReLU network on the standardised angles (scikit-learn's MLPRegressor, Adam).

    Attributes
    ----------
    w0_, b0_, w1_, b1_, ... : ndarray
        Layer weights and biases.
    delta_scale_ : ndarray, shape (3,)
        The training errors' spread, the network's output unit.
    """

    kind = "mlp"
    _params = ("hidden", "alpha", "seed")

    def __init__(self, *, hidden=(64, 64), alpha=1e-4, seed=0):
        self.hidden = tuple(hidden)
        self.alpha = alpha
        self.seed = seed

    @property
    def _arrays(self):
        return tuple(f"{p}{i}_" for i in range(len(self.hidden) + 1) for p in ("w", "b"))

    def _fit_delta(self, Z, delta):
        mlp = MLPRegressor(hidden_layer_sizes=self.hidden, alpha=self.alpha, max_iter=1000,
                           early_stopping=True, random_state=self.seed, tol=1e-6)
        # the errors are a few milli-radians: scale them to unit size for the optimiser
        self.delta_scale_ = delta.std(axis=0) + 1e-9
        mlp.fit(Z, delta / self.delta_scale_)
        for i, (w, b) in enumerate(zip(mlp.coefs_, mlp.intercepts_)):
            setattr(self, f"w{i}_", w)
            setattr(self, f"b{i}_", b)

    def _delta(self, Z):
        h = Z
        for i in range(len(self.hidden) + 1):
            h = h @ getattr(self, f"w{i}_") + getattr(self, f"b{i}_")
            if i < len(self.hidden):
                h = np.maximum(h, 0.0)
        return h * self.delta_scale_

    def save(self, path):
        arrays = {k: getattr(self, k) for k in ("mean_", "scale_", "delta_scale_", *self._arrays)}
        meta = {"kind": self.kind, "params": {**self.get_params(), "hidden": list(self.hidden)}}
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def _from_file(cls, data, meta):
        model = cls(**meta["params"])
        for key in ("mean_", "scale_", "delta_scale_", *model._arrays):
            setattr(model, key, data[key])
        return model


#: The correction regressors by name (``o3dtrack train graph --correction``).
CORRECTIONS = {"huber": HuberNystroem, "sgd": SGDNystroem, "mlp": MLPCorrection}


def load_correction(path):
    """Any saved correction model, by the kind written in its file."""
    kinds = {cls.kind: cls for cls in CORRECTIONS.values()}
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            cls = kinds.get(meta.get("kind"))
            if cls is None:
                raise ValueError(f"unknown kind {meta.get('kind')!r}")
            return cls._from_file(data, meta)
    except NPZ_ERRORS as exc:
        raise CorrectionError(f"{path}: cannot read correction model ({exc})") from None


def _check(X):
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"Expected angles of shape (n, 3), got {X.shape}")
    return X
