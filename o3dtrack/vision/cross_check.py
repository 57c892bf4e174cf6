"""Two calibrated cameras held against each other: how far apart their arm clouds lie where
both see the same surface."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o3dtrack.errors import CalibrationError
from o3dtrack.io.matching import match_times
from o3dtrack.io.recording import evenly_spaced


@dataclass
class CrossCheck:
    """How two calibrated cameras agree on the arm: over frames of the same moment, the
    distance from each camera's arm points to the other's, where both see the same surface.

    Attributes
    ----------
    frames : int
    distance_mm : float
        Mean distance between the two clouds on their common surface.
    offset_mm : ndarray, shape (3,)
        The shift that best lays the second camera's points onto the first's there (robot
        frame; the median over the frames): a calibration error shows as a steady offset,
        noise does not.
    spacing_mm : float
        The clouds' own point spacing (median distance to the nearest neighbour in one cloud),
        what "the same surface" is measured against.
    """

    frames: int
    distance_mm: float
    offset_mm: np.ndarray
    spacing_mm: float

    def describe(self, first, second):
        x, y, z = self.offset_mm
        return (f"{first} and {second} over {self.frames} frames: the arm clouds are "
                f"{self.distance_mm:.1f} mm apart where both see it (their point spacing "
                f"{self.spacing_mm:.1f} mm), offset ({x:.1f}, {y:.1f}, {z:.1f}) mm")


def cross_check(recordings, cameras, *, frames=30):
    """Two calibrated cameras' arm clouds compared on matched frames (:class:`CrossCheck`).

    A point of one cloud is on the common surface where the other cloud has a point within
    three times the clouds' own point spacing; the distance is averaged there, and the offset
    is found by pairing the points again after each shift (a few ICP steps, translation only).
    """
    from scipy.spatial import cKDTree

    first, second = recordings
    match = match_times(first.timestamps, second.timestamps)
    index = [i for i in np.flatnonzero(match >= 0)]
    index = [index[k] for k in evenly_spaced(len(index), frames)] if index else []
    gaps, offsets, spacings, used = [], [], [], 0
    for i in index:
        a = cameras[0].cloud(first.frame(int(i), mask=False, color=False))
        b = cameras[1].cloud(second.frame(int(match[i]), mask=False, color=False))
        if len(a) < 20 or len(b) < 20:
            continue
        tree_a, tree_b = cKDTree(a), cKDTree(b)
        spacing = float(np.median(tree_a.query(a, k=2)[0][:, 1]))
        distance, _ = tree_b.query(a)
        common = distance < 3 * spacing
        if common.sum() < 10:
            continue
        # the offset: nearest pairs alone shrink it toward zero, so re-pair after each shift
        offset = np.zeros(3)
        for _ in range(10):
            shifted, nearest = tree_b.query(a - offset)
            near = shifted < 3 * spacing
            if near.sum() < 10:
                break
            offset = (a[near] - b[nearest[near]]).mean(axis=0)
        used += 1
        spacings.append(spacing)
        gaps.append(distance[common])
        offsets.append(offset)
    if not used:

        raise CalibrationError("the two cameras never see the same part of the arm at the same "
                               "time in these recordings")
    return CrossCheck(used, 1000 * float(np.mean(np.concatenate(gaps))),
                      1000 * np.median(offsets, axis=0),
                      1000 * float(np.median(spacings)))
