"""Several estimates of one moment combined into one, each weighed by its typical error near
the pose, with an estimate far from the others left out."""

from __future__ import annotations

import numpy as np

#: an estimate this many standard deviations of its difference from the median of a moment's
#: estimates away from it is left out of their combination: a fit that is merely noisy seldom
#: gets so far, and a lost one does
OUTLIER_SPREADS = 3.0


def combine_estimates(estimates, spreads):
    """One estimate of several of the same moment, angle by angle: the mean of those within
    ``OUTLIER_SPREADS`` of the median, each weighted by one over its spread squared (all of them
    where none is within).

    An estimate's distance from the median is measured in the spread of that difference: its
    own spread and the median's (the middle estimate's, or that of the mean of the middle two),
    added in quadrature. So a fit far better than the others is not left out for differing from
    them by their errors, and two fits that disagree are both kept: which of them is wrong, two
    cannot tell.

    Parameters
    ----------
    estimates : ndarray, shape (k, 3)
    spreads : ndarray, shape (k, 3)
        Each estimate's typical error per angle (``GraphModel.spread_at``).
    """
    estimates, spreads = np.asarray(estimates, float), np.asarray(spreads, float)
    order = np.argsort(estimates, axis=0)
    middle = np.take_along_axis(spreads, order[[(len(order) - 1) // 2, len(order) // 2]], axis=0)
    centre_spread = np.hypot(*middle) / 2 if len(order) % 2 == 0 else middle[0]
    off = np.abs(estimates - np.median(estimates, axis=0))
    keep = off <= OUTLIER_SPREADS * np.hypot(spreads, centre_spread)
    keep |= ~keep.any(axis=0)
    weights = keep / np.maximum(spreads, 1e-9) ** 2  # a spread of 0: a floor, not a division by 0
    return (weights * estimates).sum(axis=0) / weights.sum(axis=0)


def combine_at_pose(estimates, models):
    """:func:`combine_estimates` of the estimates (k, 3) of ``models``, each weighed by its
    spread near the pose they put the arm in (their median; ``spread_at``)."""
    estimates = np.asarray(estimates, float)
    pose = np.median(estimates, axis=0)
    return combine_estimates(estimates, [m.spread_at(pose) for m in models])
