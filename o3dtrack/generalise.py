"""``o3dtrack bench generalise``: the README's chain on arms and rigs the trackers were not built on.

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
from pathlib import Path

import numpy as np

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
    """Simulate one pair and run the chain on it; returns a PairResult."""
    from o3dtrack.calibrate import CalibrationError, pose_error, workspace_error
    from o3dtrack.fusion import FusedTracker, MatchedSources, fit_fused_graph
    from o3dtrack.io.recording import Recording
    from o3dtrack.io.sources import FolderSource
    from o3dtrack.metrics import result_errors
    from o3dtrack.models import GraphModel
    from o3dtrack.pipeline import (
        Camera,
        calibrate_camera,
        clouds_from_recording,
        make_tracker,
        refine_calibration,
    )
    from o3dtrack.refine import RefineError
    from o3dtrack.shape import ShapeError
    from o3dtrack.sim.simulate import simulate_run
    from o3dtrack.tracking import track_source

    start = time.perf_counter()
    variant, vseed, rig, rseed = pair
    out = Path(out)
    common = dict(arm_variant=variant, variant_seed=vseed, rig=rig, rig_seed=rseed,
                  scene_seed=rseed, overwrite=True)
    grid_speed = 4240 / plan.grid_frames  # the whole grid in the frames given
    splits = (("hold", "hold", None, 1.0, 1), ("train", "grid", plan.grid_frames, grid_speed, 2),
              ("test", "squares", plan.test_frames, 1.0, 3))
    for split, kind, frames, speed, seed in splits[:2] if plan.calibration_only else splits:
        simulate_run(out / split, kind, arm, frames=frames, speed=speed, seed=seed, **common,
                     progress=None if progress is None else
                     (lambda done, total, s=split: progress(f"simulate {s}", done, total)))
    result = PairResult(pair)
    cameras, runs = {}, {}
    for cam in CAMERAS:
        calib_path = out / "calib" / f"{cam}.json"
        truth_pose = Recording(out / "hold" / cam).cam2robot
        try:
            calib = calibrate_camera([Recording(out / "hold" / cam)], arm, calib_path,
                                     background=out / "train" / cam, training=out / "train" / cam)
            held = pose_error(calib.cam2robot, truth_pose)[0], \
                workspace_error(calib.cam2robot, truth_pose, arm)
            calib, _ = refine_calibration(calib_path, Recording(out / "train" / cam), arm)
        except (CalibrationError, RefineError, ShapeError) as exc:
            result.calibration[cam] = {"refused": str(exc)}
            log(f"   {cam}: calibration refused: {exc}")
            continue
        rotation = pose_error(calib.cam2robot, truth_pose)[0]
        mean = workspace_error(calib.cam2robot, truth_pose, arm)
        result.calibration[cam] = {"held_rotation_deg": held[0], "held_workspace_mm": held[1] * 1000,
                                   "rotation_deg": rotation, "workspace_mm": mean * 1000}
        log(f"   {cam}: calibration {held[0]:.2f} deg / {held[1] * 1000:.1f} mm held, "
            f"{rotation:.2f} deg / {mean * 1000:.1f} mm refined")
        if plan.calibration_only:
            continue
        cameras[cam] = Camera.load(calib_path, arm)
        rec = Recording(out / "train" / cam)
        runs[cam] = (rec, *clouds_from_recording(rec, cameras[cam]))
    models = {}
    # an arm read from a URDF is also fitted with its meshes as they are
    shapes = (("graph", "learn"), ("tubes", "tubes")) + \
        ((("mesh", "mesh"),) if arm.meshes is not None else ())
    for cam, (rec, clouds, truth) in runs.items():
        for kind, shape in shapes:
            models[kind, cam] = GraphModel(arm, shape=shape).fit(
                clouds, truth, timestamps=rec.timestamps, viewpoint=cameras[cam].cam2robot[:3, 3])
    if len(runs) > 1:  # the rig's cameras as one observer
        models["fused", "+".join(runs)] = fit_fused_graph(
            GraphModel(arm), list(runs.values()), [cameras[cam].cam2robot for cam in runs],
            members=[models["graph", cam] for cam in runs])[0]
    if cnn and runs:
        models.update(_train_cnn(arm, runs, plan, [cameras[cam].cam2robot for cam in runs], log))
    for (kind, cam), model in models.items():
        names = cam.split("+")
        sources = [FolderSource(out / "test" / c) for c in names]
        if len(names) > 1:
            tracker, source = FusedTracker(model, [cameras[c] for c in names]), MatchedSources(sources)
        else:
            tracker, source = make_tracker(model, cameras[cam]), sources[0]
        (out / "tracks").mkdir(parents=True, exist_ok=True)
        run = track_source(source, tracker, out / "tracks" / f"{kind}-{cam}.csv",
                           smoother=model.smoother_, smooth="offline")
        stamps = np.array([t for _, t in run.frames])
        truth = np.radians(Recording(out / "test" / names[0]).state_at(stamps)[0])
        result.tracking[kind, cam] = result_errors(run.final, truth, arm)
        m = result.tracking[kind, cam]
        log(f"   {kind} {cam}: {m['err_alpha_deg']:.2f} deg / {m['err_pos_mm']:.1f} mm")
    result.seconds = time.perf_counter() - start
    return result


def _train_cnn(arm, runs, plan, poses, log):
    """One CNN on both cameras' own clouds (scored on each camera) and, with two or more
    cameras, one on their clouds fused frame by frame with the first as its members
    (``train cnn --fused``)."""
    from o3dtrack.cnn.train import TrainConfig
    from o3dtrack.fusion import fit_fused_cnn
    from o3dtrack.models import CnnModel
    from o3dtrack.pipeline import bending_links, training_set

    config = TrainConfig(epochs=plan.cnn_epochs, max_minutes=plan.cnn_minutes)

    def report(model, name):
        t = model.training_
        log(f"   {name}: {t['stopped']} in {t['history'][-1]['minutes']:.1f} min, best epoch "
            f"{t['best_epoch']}, validation {np.mean(t['best_val_mae_deg']):.2f} deg")
        return model

    rec, first_clouds, first_truth = next(iter(runs.values()))
    clouds, truth, sources = training_set([(c, t) for _, c, t in runs.values()], sources=True)
    links, shape = bending_links(arm, clouds, truth, poses, sources, log=log)
    model = report(CnnModel(arm, config=config).fit(
        clouds, truth, run=(first_clouds, rec.timestamps, first_truth), sources=sources, links=links), "cnn")
    models = {("cnn", cam): model for cam in runs}
    if len(runs) > 1:  # as the fused tracker sees the run
        members = [model.for_camera(k, pose[:3, 3]) for k, pose in enumerate(poses)]
        fused, _ = fit_fused_cnn(CnnModel(arm, config=config), list(runs.values()), poses, members,
                                 shape=shape)
        models["cnn-fused", "+".join(runs)] = report(fused, "cnn-fused")
    return models


def summary_rows(results):
    """Rows of the README table: one per pair, then the means and worst over the pairs."""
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
        per_pair = [[m for (k, _), m in r.tracking.items() if k == kind] for r in results]
        per_pair = [ms for ms in per_pair if ms]
        if not per_pair:
            continue
        alpha = [np.mean([m["err_alpha_deg"] for m in ms]) for ms in per_pair]
        pos = [np.mean([m["err_pos_mm"] for m in ms]) for ms in per_pair]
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
