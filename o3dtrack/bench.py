"""Benchmarks behind ``o3dtrack bench``: they measure, and return printable tables."""

from __future__ import annotations

import time

import numpy as np

from o3dtrack.background import mask_iou
from o3dtrack.cloud import arm_cloud
from o3dtrack.io.recording import evenly_spaced


def _table(header, rows):
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]
    line = lambda r: "  ".join(str(v).ljust(w) if i == 0 else str(v).rjust(w)  # noqa: E731
                               for i, (v, w) in enumerate(zip(r, widths)))
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _learnable(train, samples=300, covered=0.8):
    """Pixels the training run showed free of the arm at least 1 - ``covered`` of the time."""
    if train.mask_files is None:
        return None
    index = evenly_spaced(len(train), samples)
    share = np.mean([train.frame(i).mask == 255 for i in index], axis=0)
    return share < covered


def background_table(models, train, test, *, every=3):
    """Fit each subtractor on ``train``, score it on ``test``'s ground-truth masks.

    Returns
    -------
    str
        One row per model: fit seconds, mean and worst arm-mask IoU, median ms per frame; then
        the point cloud made from the first model's mask (ms per frame, points per frame).
    """
    rows, first = [], None
    frames = [test.frame(i) for i in range(0, len(test), every)]
    learnable = _learnable(train)
    for name, model in models.items():
        t0 = time.perf_counter()
        model.fit(train)
        fit_s = time.perf_counter() - t0
        ious, known, ms, masks = [], [], [], []
        for frame in frames:
            t0 = time.perf_counter()
            mask = model.predict(frame)
            ms.append(1000 * (time.perf_counter() - t0))
            truth = frame.mask == 255
            ious.append(mask_iou(mask, truth))
            if learnable is not None:
                known.append(mask_iou(mask & learnable, truth & learnable))
            masks.append(mask)
        first = masks if first is None else first
        rows.append([name, f"{fit_s:.1f}", f"{np.mean(ious):.3f}", f"{np.min(ious):.3f}",
                     f"{np.mean(known):.3f}" if known else "-", f"{np.median(ms):.2f}"])
    table = _table(["subtractor", "fit s", "IoU mean", "IoU min", "IoU learnable", "ms/frame"], rows)
    ms, counts = [], []
    for frame, mask in zip(frames, first):
        t0 = time.perf_counter()
        points = arm_cloud(frame, mask)
        ms.append(1000 * (time.perf_counter() - t0))
        counts.append(len(points))
    note = ("\nIoU learnable: only pixels that the training run showed free of the arm at least a "
            "fifth of the time\n(from its masks/); no per-pixel subtractor can know the others."
            if learnable is not None else "")
    return (f"{table}{note}\n\nscored on {len(frames)} frames of {test.path}\n"
            f"point cloud from the first mask: {np.median(ms):.2f} ms/frame, "
            f"{int(np.median(counts))} points/frame (median)")
