"""``o3dtrack bench generalise``: the whole chain on arms and rigs the trackers were not built on.

Each pair (arm variant, rig) is simulated and run as a user would: hold the reference poses,
calibrate each camera with the background subtractor and refine it over the training run, train a
graph model per camera on the learned shape and one on the arm file's tubes, one on both cameras'
clouds fused (and, on some pairs, one CNN on both cameras' clouds and one on their clouds fused),
track the squares test run and score it against the robot log. The trackers never see a variant's surface.

The pairs' seeds (:data:`HELD_OUT`) were used for nothing else: tuning used the detailed arm on the
default rig, the random arms and rigs of seeds 1-3 and 8 and the detailed arm on random rigs 4, 2
and 12 (:data:`TUNING`; random rigs 2, 8 and 12 have cameras behind the arm, 12 both, one of
them low before a background the camera cannot range).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from o3dtrack.experiments.chain import SimRun, SimulatedRig
from o3dtrack.report.tables import Table

#: (arm variant, variant seed, rig, rig seed) of the benchmark's pairs.
HELD_OUT = (
    ("detailed", 0, "random", 201),
    ("random", 202, "random", 202),
    ("random", 203, "random", 203),
    ("random", 204, "default", 0),
    ("detailed", 0, "random", 205),
)
#: Our own arm and rig, for comparison with the trackers' figures on the simulator.
REFERENCE = (("default", 0, "default", 0),)
#: The pairs the methods were tuned on (``--tuning``), reported apart.
TUNING = (
    ("detailed", 0, "default", 0),
    ("random", 1, "random", 1),
    ("random", 2, "random", 2),
    ("random", 3, "random", 3),
    ("detailed", 0, "random", 4),
    ("detailed", 0, "random", 2),
    ("random", 8, "random", 8),
    ("detailed", 0, "random", 12),
)
CAMERAS = ("left", "right")


@dataclass
class Plan:
    """How long each pair's runs are (the full lengths are the demo's)."""

    grid_frames: int = 1500
    test_frames: int = 400
    cnn_pairs: int = 2
    cnn_minutes: float = 12.0
    cnn_epochs: int = 30
    calibration_only: bool = False  # stop each pair after its cameras are calibrated


@dataclass
class PairResult:
    pair: tuple
    calibration: dict = field(default_factory=dict)  # camera -> dict of errors or a refusal
    tracking: dict = field(default_factory=dict)     # (model, camera) -> Table 3 metrics
    seconds: float = 0.0
    failed: str | None = None


def pair_name(pair):
    variant, vseed, rig, rseed = pair
    return f"{variant}{f'-{vseed}' if variant == 'random' else ''} / {rig}" \
           f"{'' if rig == 'default' else f'-{rseed}'}"


def run_pair(out, pair, arm, plan, *, cnn=False, log=print, progress=None):
    """Simulate one pair and run the chain on it (:class:`o3dtrack.experiments.chain.SimulatedRig`);
    returns a PairResult."""
    start = time.perf_counter()
    variant, vseed, rig_kind, rseed = pair
    rig = SimulatedRig(out, arm, scene=dict(arm_variant=variant, variant_seed=vseed, rig=rig_kind,
                                            rig_seed=rseed, scene_seed=rseed),
                       log=log, progress=progress)
    runs = {"hold": SimRun("hold", seed=1),
            # the whole grid in the frames given
            "train": SimRun("grid", frames=plan.grid_frames, speed=4240 / plan.grid_frames, seed=2),
            "test": SimRun("squares", frames=plan.test_frames, seed=3)}
    if plan.calibration_only:
        del runs["test"]
    rig.simulate(runs)
    result = PairResult(pair)
    for cam, calibration in rig.calibrate(refusals=True).items():
        result.calibration[cam] = {
            "held_rotation_deg": calibration.held[0], "held_workspace_mm": calibration.held[1],
            "rotation_deg": calibration.rotation_deg, "workspace_mm": calibration.mean_mm}
    result.calibration.update({cam: {"refused": why} for cam, why in rig.refusals.items()})
    if plan.calibration_only:
        result.seconds = time.perf_counter() - start
        return result
    cams = list(rig.calibrations)
    models = {}
    # an arm read from a URDF is also fitted with its meshes as they are
    shapes = (("graph", "learn"), ("tubes", "tubes")) + \
        ((("mesh", "mesh"),) if arm.meshes is not None else ())
    for cam in cams:
        for kind, shape in shapes:
            models[kind, cam] = rig.train_graph([cam], shape=shape)
    if len(cams) > 1:  # the rig's cameras as one observer
        models["fused", "+".join(cams)] = rig.train_graph(
            cams, members=[models["graph", cam] for cam in cams])
    if cnn and cams:
        models.update(_train_cnn(rig, cams, plan, log))
    for (kind, cam), model in models.items():
        names = cam.split("+")
        track = rig.track(model, names, "test", f"{kind}-{cam}")
        result.tracking[kind, cam] = m = rig.score(track, "test", names[0])
        log(f"   {kind} {cam}: {m['err_alpha_deg']:.2f} deg / {m['err_pos_mm']:.1f} mm")
    result.seconds = time.perf_counter() - start
    return result


def _train_cnn(rig, cams, plan, log):
    """One CNN on the cameras' own clouds (scored on each camera) and, with two or more
    cameras, one on their clouds fused frame by frame with the first as its members
    (``train cnn --fused``)."""
    from o3dtrack.estimators.cnn.train import TrainConfig

    def report(model, name):
        t = model.training_
        log(f"   {name}: {t['stopped']} in {t['history'][-1]['minutes']:.1f} min, best epoch "
            f"{t['best_epoch']}, validation {np.mean(t['best_val_mae_deg']):.2f} deg")
        return model

    config = TrainConfig(epochs=plan.cnn_epochs, max_minutes=plan.cnn_minutes)
    trained = rig.train_cnn(cams, config, fused=len(cams) > 1)
    models = {("cnn", cam): report(trained.cameras, "cnn") for cam in cams}
    if trained.fused is not None:  # as the fused tracker sees the run
        models["cnn-fused", "+".join(cams)] = report(trained.fused, "cnn-fused")
    return models


def summary_rows(results):
    """Rows of the summary table: one per pair, then the means and worst over the pairs."""
    rows = []
    for r in results:
        if r.failed is not None:
            rows.append([pair_name(r.pair), "failed"] + [""] * (len(HEADER) - 2))
            continue
        cal = [c for c in r.calibration.values()]
        refused = sum("refused" in c for c in cal)
        ok = [c for c in cal if "refused" not in c]
        rot = max((c["rotation_deg"] for c in ok), default=float("nan"))
        ws = max((c["workspace_mm"] for c in ok), default=float("nan"))
        row = [pair_name(r.pair), f"{len(ok)}/{len(cal)}" + (" refused" if refused else ""),
               f"{rot:.2f} / {ws:.1f}"]
        for kind in KINDS:
            ms = [m for (k, _), m in r.tracking.items() if k == kind]
            row.append(f"{np.mean([m['err_alpha_deg'] for m in ms]):.2f} / "
                       f"{np.mean([m['err_pos_mm'] for m in ms]):.1f}" if ms else "-")
        rows.append(row)
    for kind in KINDS:
        per_pair = _per_pair(results, kind)
        if not per_pair:
            continue
        alpha, pos = zip(*per_pair)
        column = 3 + KINDS.index(kind)
        for label, a, p in ((f"mean over {len(per_pair)} pairs", np.mean(alpha), np.mean(pos)),
                            ("worst pair", max(alpha), max(pos))):
            row = [f"{kind}: {label}"] + [""] * (len(HEADER) - 1)
            row[column] = f"{a:.2f} / {p:.1f}"
            rows.append(row)
    return rows


#: The trackers scored: the graph fit on the learned shape, on the arm file's tubes, the CNN,
#: on a URDF arm's meshes as they are, and the learned-shape graph fit and a CNN of both
#: cameras' clouds fused, each combined with the cameras' own estimates (one track for the pair).
KINDS = ("graph", "tubes", "cnn", "mesh", "fused", "cnn-fused")
HEADER = ["arm / rig", "cameras calibrated", "calibration worst (deg / mm mean)",
          "graph (deg / mm)", "graph on tubes", "CNN", "graph on meshes", "graph, fused",
          "CNN, fused"]


def urdf_pairs(pairs):
    """The pairs' rigs with an arm read from a URDF: drawn with its own meshes, not a variant."""
    return tuple(dict.fromkeys(("default", 0, rig, seed) for _, _, rig, seed in pairs))


def _per_pair(results, kind):
    """(err_alpha deg, err_pos mm) of ``kind`` on each pair it was scored on, the pair's cameras
    averaged."""
    per_pair = [[m for (k, _), m in r.tracking.items() if k == kind] for r in results]
    return [(float(np.mean([m["err_alpha_deg"] for m in ms])),
             float(np.mean([m["err_pos_mm"] for m in ms]))) for ms in per_pair if ms]


def tables(results, which, description):
    """The run's summary table (:func:`summary_rows`) and its headline rows: each tracker's mean
    over the pairs, for the results pages."""
    headline = []
    for kind in ("graph", "cnn", "fused", "cnn-fused"):
        per_pair = _per_pair(results, kind)
        if per_pair:
            alpha, pos = np.mean(per_pair, axis=0)
            headline.append([KIND_NAMES[kind], f"{which} arms and rigs, mean of "
                             f"{len(per_pair)} pairs", f"{alpha:.2f}", f"{pos:.1f}"])
    return [Table("generalise", f"Generalisation: {description}", HEADER, summary_rows(results),
                  "Calibration against the true camera pose; tracking Kalman-smoothed (offline), "
                  "both cameras averaged; each cell deg / mm."),
            Table("headline", "Headline", ["model", "on", "err_alpha (deg)", "err_pos (mm)"],
                  headline)]


#: How the headline names each tracker of :data:`KINDS`.
KIND_NAMES = {"graph": "graph", "tubes": "graph on tubes", "cnn": "cnn", "mesh": "graph on meshes",
              "fused": "graph, two cameras fused", "cnn-fused": "cnn, two cameras fused"}
