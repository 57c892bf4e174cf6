"""``o3dtrack demo``: the paper's whole experiment on simulated data, into one output folder.

The same library calls a user makes, in the paper's order: simulate the training (grid), test
(squares) and calibration (hold) runs from both cameras; fit each camera's background subtractor
and calibrate it (the full plan refines it over the training run, as ``calibrate --refine``);
train a graph model per camera and one CNN on both cameras' clouds (they share the robot frame);
track the training and test runs with both models, smoothed by the models'
Kalman filters; print Table 3 (camera x model x run) and Table 4 (ms per stage), and write the
CSVs, plots, snapshots and a report.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o3dtrack.arm.loader import load_arm
from o3dtrack.arm.model import azimuth_deg
from o3dtrack.experiments.bench import (
    learnable_pixels,
    mask_scores,
    one_thread,
    stage_table,
)
from o3dtrack.experiments.chain import SimRun, SimulatedRig
from o3dtrack.report.metrics import result_errors
from o3dtrack.report.plots import plot_track
from o3dtrack.report.results import write_results
from o3dtrack.report.snapshots import SnapshotWriter
from o3dtrack.report.tables import Table, text_table
from o3dtrack.sim.camera import D435_BASELINE, D435_FX, D435_SUBPIXEL
from o3dtrack.tracking.trackers import make_tracker

CAMERAS = ("left", "right")
MODELS = ("graph", "cnn")
BACKGROUND_HEADER = ["camera", "IoU k-means alone", "IoU mean", "IoU min", "IoU learnable",
                     "ms/frame"]
CALIBRATION_HEADER = ["camera", "residual mm", "rotation err deg", "origin err mm",
                      "worst in working space mm"]

#: The targets the full demo is held to, on the test run after offline smoothing: the paper's
#: own errors on real data were 1.78-2.64 deg / 11.7-18.3 mm (graph) and 2.18-3.23 deg /
#: 14.6-21.8 mm (CNN); simulated data should do better than real data.
TRACKING_TARGETS = {"graph": {"err_alpha_deg": 1.0, "err_pos_mm": 5.0},
                    "cnn": {"err_alpha_deg": 1.5, "err_pos_mm": 8.0}}
#: The arm mask against the simulator's masks, and its time per frame on one thread.
MASK_IOU_TARGET = 0.9
MASK_MS_TARGET = 2.0
#: Calibration against the simulator's true camera pose.
CALIBRATION_ROTATION_TARGET_DEG = 0.5
CALIBRATION_ORIGIN_TARGET_MM = 3.0
#: Test frames the arm mask is scored on: every this many.
MASK_EVERY = 5
#: B within this many degrees of a camera's azimuth: the arm points at it.
POINTING_DEG = 5.0

# The quick plan's expectations: looser bounds that a working chain meets on the quick runs and
# a broken one (a wrong calibration, a model that did not learn, a wrong frame: off by the
# run's spread, tens of degrees) fails. The arm mask sees the same test frames as in the full
# plan, and the graph model, which trains to convergence on any run, interpolates between the
# quick training frames well enough: both are held to the full targets. The CNN and the
# calibration are not, for the reasons below.
#: Degrees between consecutive training frames of the quick plan, at most (the grid at 10x).
QUICK_TRAIN_STEP_DEG = 10.0
#: The tool's lever about the shoulder, metres (lower arm + forearm + effector, 142 + 159 + 57
#: mm): turns a joint error into a tool error.
_TOOL_LEVER_M = 0.357
#: The D435's RMS depth noise at 1 m, Z^2 s / (f B), metres: the cameras stand about 1 m away.
_DEPTH_NOISE_1M_M = D435_SUBPIXEL / (D435_FX * D435_BASELINE)
#: The poses the calibration's holds span, metres: about the lower arm and forearm's length.
_CALIBRATION_SPAN_M = 0.30
#: The CNN trains for the few epochs its minute and a half allows on the machine: it has learned
#: the training poses to about their spacing, where one that did not learn answers the run's
#: spread. The tool's bound is the joints' bound on the tool's lever.
QUICK_TRACKING_EXPECTATIONS = {"cnn": {
    "err_alpha_deg": QUICK_TRAIN_STEP_DEG,
    "err_pos_mm": round(1000 * _TOOL_LEVER_M * np.radians(QUICK_TRAIN_STEP_DEG))}}
#: The quick plan calibrates from the three holds alone, without refining over the training
#: run: its pose is as good as twice the depth noise, in the origin, and that noise across the
#: span of the poses, in the rotation. A calibration a few degrees off fails it.
QUICK_CALIBRATION_ORIGIN_MM = round(2000 * _DEPTH_NOISE_1M_M, 1)
QUICK_CALIBRATION_ROTATION_DEG = round(float(np.degrees(2 * _DEPTH_NOISE_1M_M
                                                        / _CALIBRATION_SPAN_M)), 1)
#: What the quick plan's runs can show, said before its checks.
QUICK_NOTE = ("The quick runs play the motions 4-10x faster, with up to 10 deg between frames, "
              "train on 425 frames and do not refine the calibration: they show that the chain "
              "works, not its accuracy. The graph model and the arm mask are held to the full "
              "demo's targets; the CNN and the calibration to the quick run's own expectations, "
              "which a broken installation, a wrong calibration or a model that did not learn "
              "fails. The full demo measures the targets.")


@dataclass(frozen=True)
class Check:
    """One of the demo's checks: a target (the full demo's limit) or, for the quick plan, a quick
    expectation (a looser bound that says the chain works)."""

    name: str
    limit: float
    unit: str = ""
    at_least: bool = False
    target: bool = True

    def row(self, value):
        """[check, measured, limit, verdict]: the limit says which kind of check it is, and so
        does the verdict ('met' / 'NOT met' for a target, 'as expected' / 'NOT as expected' for
        a quick expectation)."""
        ok = value >= self.limit if self.at_least else value <= self.limit
        unit = f" {self.unit}" if self.unit else ""
        kind = "target" if self.target else "quick expectation"
        verdict = ("met" if ok else "NOT met") if self.target else \
            ("as expected" if ok else "NOT as expected")
        return [self.name, f"{value:.2f}{unit}",
                f"{kind} {'>=' if self.at_least else '<='} {self.limit:g}{unit}", verdict]


def verdicts(tracking, masks, calibrations, *, quick):
    """The demo's checks on what it measured, as rows [check, measured, limit, verdict].

    Parameters
    ----------
    tracking : dict
        (model, camera) -> the test run's offline errors, with ``err_alpha_deg`` and
        ``err_pos_mm``.
    masks : dict
        camera -> (mean IoU, ms per frame) of the arm mask.
    calibrations : dict
        camera -> (rotation error deg, origin error mm) against the true pose.
    quick : bool
        The quick plan: the CNN and the calibration are held to the quick expectations.
    """
    rows = []
    for (model, cam), m in tracking.items():
        expected = quick and model in QUICK_TRACKING_EXPECTATIONS
        limits = (QUICK_TRACKING_EXPECTATIONS if expected else TRACKING_TARGETS)[model]
        for key, unit in (("err_alpha_deg", "deg"), ("err_pos_mm", "mm")):
            check = Check(f"{model} {cam} {key.rsplit('_', 1)[0]}", limits[key], unit,
                          target=not expected)
            rows.append(check.row(m[key]))
    for cam, (iou, ms) in masks.items():
        rows.append(Check(f"arm mask {cam} IoU", MASK_IOU_TARGET, at_least=True).row(iou))
        rows.append(Check(f"arm mask {cam} ms per frame", MASK_MS_TARGET, "ms").row(ms))
    rotation, origin = ((QUICK_CALIBRATION_ROTATION_DEG, QUICK_CALIBRATION_ORIGIN_MM) if quick
                        else (CALIBRATION_ROTATION_TARGET_DEG, CALIBRATION_ORIGIN_TARGET_MM))
    for cam, (rotation_deg, origin_mm) in calibrations.items():
        rows.append(Check(f"calibration {cam} rotation", rotation, "deg", target=not quick)
                    .row(rotation_deg))
        rows.append(Check(f"calibration {cam} origin", origin, "mm", target=not quick)
                    .row(origin_mm))
    return rows


@dataclass
class DemoPlan:
    """Run lengths and training budget."""

    grid_speed: float
    squares_speed: float
    hold_fps: float
    cnn_epochs: int
    cnn_minutes: float
    cnn_every: int
    minutes: str
    #: refine each camera's calibration over its training run (``calibrate --refine``): minutes of
    #: work, and a short run holds too few poses to improve on the holds
    refine: bool = False


PLANS = {"quick": DemoPlan(10.0, 4.0, 6.0, 8, 1.5, 1, "3-5"),
         "full": DemoPlan(1.0, 1.0, 6.0, 30, 15.0, 2, "30-40", refine=True)}


class Demo:
    """The demo's steps, writing into ``out``, with the quick or the full plan (or ``plan``).

    ``log`` receives one line per step; ``progress(description, total)``, if given, returns a
    callable that takes the count done; ``command`` is the command line its results.json is
    headed by (default: this process's).
    """

    def __init__(self, out, *, quick=False, plan=None, seed=0, log=print, progress=None,
                 command=None):
        self.out = Path(out)
        self.command = command
        self.plan = plan or PLANS["quick" if quick else "full"]
        self.quick, self.seed, self.log, self.progress = quick, seed, log, progress
        self.arm = load_arm()
        self._bars = {}
        self.rig = SimulatedRig(self.out, self.arm, cameras=CAMERAS, log=log,
                                progress=self._bar_on_first_call)
        self.times = {}

    def _bar(self, desc, total):
        return self.progress(desc, total) if self.progress else (lambda done, *_: None)

    def _bar_on_first_call(self, desc, done, total):
        """A ``progress(description, done, total)`` for calls that tell the total only as they
        report: a step's bar opens at its first report."""
        if desc not in self._bars:
            self._bars[desc] = self._bar(desc, total)
        self._bars[desc](done)

    def _step(self, name):
        self.log(f"== {name}")
        self._t0 = time.monotonic()

    def _done(self, name):
        self.times[name] = time.monotonic() - self._t0

    def _recording(self, split, cam):
        return self.rig.path(split, cam)

    # ------------------------------------------------------------------ steps
    def simulate(self):
        self._step("simulate the training, test and calibration runs (both cameras)")
        self.rig.simulate({"train": SimRun("grid", self.plan.grid_speed, seed=self.seed + 1),
                           "test": SimRun("squares", self.plan.squares_speed, seed=self.seed + 2),
                           "calib": SimRun("hold", fps=self.plan.hold_fps, seed=self.seed + 3)},
                          keep=True)
        self._done("simulate")

    def calibrate(self):
        self._step("fit the background subtractors and calibrate each camera")
        self.cameras, self.calib_rows, self.background_rows = {}, [], []
        calibrations = self.rig.calibrate("calib", "train", refine=self.plan.refine)
        for cam, c in calibrations.items():
            camera = self.cameras[cam] = c.camera
            self.calib_rows.append([cam, f"{c.residual_mm:.2f}", f"{c.rotation_deg:.2f}",
                                    f"{c.origin_mm:.1f}", f"{c.worst_mm:.1f}"])
            test, train = self.rig.recording("test", cam), self.rig.recording("train", cam)
            frames = [test.frame(i) for i in range(0, len(test), MASK_EVERY)]
            learnable = learnable_pixels(train)
            _, alone = mask_scores(camera.mask.subtractor, frames, learnable)
            _, score = mask_scores(camera.mask, frames, learnable)
            self.background_rows.append([cam, f"{alone['iou']:.3f}", f"{score['iou']:.3f}",
                                         f"{score['iou_min']:.3f}", f"{score['iou_learnable']:.3f}",
                                         f"{score['ms']:.2f}"])
        self.log(text_table(BACKGROUND_HEADER, self.background_rows))
        self.log(text_table(CALIBRATION_HEADER, self.calib_rows))
        self._done("calibrate")

    def clouds(self):
        self._step("training clouds in the robot frame (background, point cloud)")
        self.train = self.rig.training_runs()
        self._done("clouds")

    def train_graph(self):
        self._step("train the graph models (one per camera)")
        self.models = {}
        for cam in CAMERAS:
            run = self.train[cam]
            model = self.rig.train_graph([cam], progress=self._bar(f"train graph {cam}",
                                                                  len(run.clouds)))
            model.save(self.out / "models" / f"graph-{cam}",
                       training={"recording": str(run.recording.path)})
            self.models["graph", cam] = model
            self.log(f"   {cam}: training MAE per angle {model.metrics_['train_mae_deg_raw']} deg "
                     f"raw, {model.metrics_['train_mae_deg_corrected']} deg corrected")
        self._done("train graph")

    def train_cnn(self):
        from o3dtrack.estimators.cnn.train import TrainConfig

        self._step(f"train the CNN on both cameras' clouds (up to {self.plan.cnn_epochs} epochs, "
                   f"{self.plan.cnn_minutes:g} min)")
        config = TrainConfig(epochs=self.plan.cnn_epochs, max_minutes=self.plan.cnn_minutes,
                             seed=self.seed)
        bar = self._bar("train cnn (epochs)", config.epochs)
        trained = self.rig.train_cnn(
            list(CAMERAS), config, every=self.plan.cnn_every,
            progress=lambda epoch, step, steps, *_: bar(epoch + 1 if step == steps else epoch))
        model = trained.cameras
        model.save(self.out / "models" / "cnn",
                   training={"recordings": [str(self.train[c].recording.path) for c in CAMERAS],
                             "frames": trained.frames})
        for cam in CAMERAS:
            self.models["cnn", cam] = model
        t = model.training_
        self.log(f"   {t['stopped']}; best epoch {t['best_epoch']}, validation MAE "
                 f"{t['best_val_mae_deg']} deg")
        self._done("train cnn")

    def track(self):
        self._step("track the runs with both models and smooth them")
        self.metrics, self.kalman_rows = {}, []
        # B at which the arm points at the left camera (its true pose)
        toward = azimuth_deg(self.rig.recording("test", "left"))
        for model_kind in MODELS:
            for cam in CAMERAS:
                model = self.models[model_kind, cam]
                for split in ("train", "test"):
                    length = len(self.rig.recording(split, cam))
                    snapshots = None
                    if (model_kind, cam, split) == ("graph", "left", "test"):
                        snapshots = SnapshotWriter(self.out / "snapshots", self.arm,
                                                   every=max(length // 8, 1),
                                                   recording=self.rig.recording(split, cam))
                    run = self.rig.track(model, [cam], split, f"{model_kind}-{cam}-{split}",
                                         on_frame=snapshots, progress=self._bar(
                                             f"track {model_kind} {split}/{cam}", length))
                    if snapshots is not None:
                        snapshots.close()
                    truth = np.radians(self.rig.recording(split, cam).state_at()[0])
                    scores = {"raw": result_errors(run.raw, truth, self.arm),
                              "online": result_errors(run.online, truth, self.arm),
                              "offline": result_errors(run.final, truth, self.arm)}
                    pointing = np.abs(np.degrees(truth[:, 0]) - toward) < POINTING_DEG
                    scores["pointing"] = result_errors(run.final, truth, self.arm, pointing)
                    self.metrics[model_kind, cam, split] = scores
                    if split == "test":
                        self.kalman_rows.append([model_kind, cam] + [
                            f"{scores[k]['err_alpha_deg']:.2f}" for k in ("raw", "online",
                                                                          "offline")])
        self._done("track")

    def outputs(self):

        self._step("plots and Table 4")
        for model_kind in MODELS:
            for cam in CAMERAS:
                plot_track(self.out / "tracks" / f"{model_kind}-{cam}-test.csv",
                           self.out / "plots", self.arm, truth=self._recording("test", cam),
                           title=f"{model_kind}, {cam} camera, test run:",
                           prefix=f"{model_kind}-{cam}-")
        one_thread()  # the paper's Table 4 is one thread; everything after this step is light
        trackers = {kind: make_tracker(self.models[kind, "left"], self.cameras["left"])
                    for kind in MODELS}
        self.table4 = stage_table(self.rig.recording("test", "left"), trackers,
                                  frames=100 if self.quick else 300)
        self.table4.title = "Table 4: ms per frame, one thread (left camera, test run)"
        self._done("outputs")

    # ------------------------------------------------------------------ report
    def tables(self):
        """What the demo measured, as tables (``report/results.py`` makes pages of them)."""
        rows = []
        for (model, cam, split), scores in self.metrics.items():
            m = scores["offline"]
            rows.append([cam, model, split, *(f"{m[f'mae_alpha{j}_deg']:.2f}" for j in range(3)),
                         f"{m['err_alpha_deg']:.2f}", *(f"{m[f'mae_{a}_mm']:.1f}" for a in "xyz"),
                         f"{m['err_pos_mm']:.1f}", str(m["misses"])])
        plan = "quick" if self.quick else "full"
        runs = (f"{self.plan.grid_speed:g}x and {self.plan.squares_speed:g}x speed" if self.quick
                else "at their own speed")
        return [
            Table("background", f"Arm mask (every {MASK_EVERY}th test frame against the "
                  "simulator's masks): the k-means subtractor (grey + depth), then, with the "
                  "calibration, depth inside the arm's zone above its base and the holes in the "
                  "arm's depth filled", BACKGROUND_HEADER, self.background_rows,
                  "k-means alone: the per-pixel subtractor's mask. learnable: pixels the training "
                  "run showed free of the arm at least a fifth of the time; no per-pixel model "
                  "can know the others (the turret on the base, which looks the same at every B)"),
            Table("calibration", f"Calibration (3 poses"
                  f"{', refined over the training run' if self.plan.refine else ''}, against the "
                  "simulator's camera_pose.json)", CALIBRATION_HEADER, self.calib_rows),
            Table("table3", "Table 3: errors (deg, mm) after Kalman smoothing (offline)",
                  ["camera", "model", "run", "MAE B", "MAE L", "MAE R", "err_alpha", "MAE x",
                   "MAE y", "MAE z", "err_pos", "misses"], rows,
                  f"The {plan} demo's runs, {runs}: training (grid) and test (squares)."),
            Table("pointing", f"Test run, arm pointing at the left camera (B within "
                  f"{POINTING_DEG:g} deg of its azimuth)",
                  ["model", "camera", "err_alpha deg", "err_pos mm", "frames"],
                  [[model, cam, f"{s['pointing']['err_alpha_deg']:.2f}",
                    f"{s['pointing']['err_pos_mm']:.1f}", str(s["pointing"]["frames"])]
                   for (model, cam, split), s in self.metrics.items() if split == "test"]),
            Table("kalman", "Kalman smoothing, test err_alpha (deg)",
                  ["model", "camera", "raw", "online filter", "offline smoother"],
                  self.kalman_rows),
            self.table4,
            Table("targets", "Targets and quick expectations" if self.quick else "Targets",
                  ["check", "measured", "limit", "verdict"], self._targets(),
                  QUICK_NOTE if self.quick else ""),
            Table("headline", "Headline", ["model", "on", "err_alpha (deg)", "err_pos (mm)"],
                  [[model, f"{plan} demo, test run, {cam} camera",
                    f"{self.metrics[model, cam, 'test']['offline']['err_alpha_deg']:.2f}",
                    f"{self.metrics[model, cam, 'test']['offline']['err_pos_mm']:.1f}"]
                   for model in MODELS for cam in CAMERAS]),
        ]

    def report(self):
        """Write report.txt, metrics.json and results.json; returns the report's text."""
        tables = self.tables()
        parts = [f"o3dtrack demo ({'quick' if self.quick else 'full'}), simulated D435 data"]
        for table in tables:
            if table.name == "targets":
                lines = [f"{name}: {value} ({limit}): {verdict}"
                         for name, value, limit, verdict in table.rows]
                parts.append("\n".join([table.title] + ([table.note] if table.note else [])
                                       + lines))
            elif table.name != "headline":
                note = f"\n{table.note}" if table.note and table.name != "table3" else ""
                parts.append(f"{table.title}\n{table.text()}{note}")
        parts.append("Step times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in self.times.items()))
        text = "\n\n".join(parts)
        (self.out / "report.txt").write_text(text + "\n")
        summary = {f"{m}/{c}/{s}": dict(sc["offline"]) for (m, c, s), sc in self.metrics.items()}
        (self.out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
        write_results(self.out, "demo", tables, command=self.command, plan="quick" if self.quick else "full",
                      step_seconds={k: round(v, 1) for k, v in self.times.items()})
        return text

    def _targets(self):
        """Rows (check, measured, limit, verdict) of the demo's checks: see :func:`verdicts`."""
        return verdicts({(model, cam): self.metrics[model, cam, "test"]["offline"]
                         for model in TRACKING_TARGETS for cam in CAMERAS},
                        {row[0]: (float(row[2]), float(row[5])) for row in self.background_rows},
                        {row[0]: (float(row[2]), float(row[3])) for row in self.calib_rows},
                        quick=self.quick)

    def run(self):
        self.simulate()
        self.calibrate()
        self.clouds()
        self.train_graph()
        self.train_cnn()
        self.track()
        self.outputs()
        return self.report()
