"""``o3dtrack demo``: the paper's whole experiment on simulated data, into one output folder.

Simulate the training (grid), test (squares) and calibration (hold) runs from both cameras; fit
each camera's background subtractor and calibrate it; train a graph model per camera and one CNN
on both cameras' clouds (they share the robot frame); track the training and test runs with both
models, smooth them with the models' Kalman filters; print Table 3 (camera x model x run) and
Table 4 (ms per stage), and write the CSVs, plots, snapshots and a report.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o3dtrack.background import ArmMask, KMeansBackground
from o3dtrack.bench import _table, learnable_pixels, mask_scores, one_thread, stage_table
from o3dtrack.calibrate import calibrate_recordings, pose_error
from o3dtrack.io.output import TrackWriter
from o3dtrack.io.recording import Recording
from o3dtrack.metrics import tool_mm_from_deg, tracking_errors
from o3dtrack.pipeline import (GraphTracker, clouds_from_recording, filtered, save_graph_model,
                               smoothed, train_graph)
from o3dtrack.robot import ArmModel
from o3dtrack.sim.simulate import azimuth_deg, default_rig, make_trajectory, simulate

BACKGROUND_HEADER = ["camera", "IoU k-means alone", "IoU mean", "IoU min", "IoU learnable",
                     "ms/frame"]
CAMERAS = ("left", "right")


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


PLANS = {"quick": DemoPlan(10.0, 4.0, 6.0, 8, 1.5, 1, "3-5"),
         "full": DemoPlan(1.0, 1.0, 6.0, 30, 15.0, 2, "30-40")}


class Demo:
    """The demo's steps, writing into ``out``; ``log`` receives one line per step."""

    def __init__(self, out, *, quick=False, seed=0, log=print, progress=None):
        self.out = Path(out)
        self.plan = PLANS["quick" if quick else "full"]
        self.quick = quick
        self.seed = seed
        self.log = log
        self.progress = progress  # progress(description, total) -> callable(done), or None
        self.arm = ArmModel.load()
        self.rig = {c.name: c for c in default_rig()}
        self.times = {}

    def _bar(self, desc, total):
        return self.progress(desc, total) if self.progress else (lambda done: None)

    def _step(self, name):
        self.log(f"== {name}")
        self._t0 = time.monotonic()

    def _done(self, name):
        self.times[name] = time.monotonic() - self._t0

    # ------------------------------------------------------------------ steps
    def simulate(self):
        self._step("simulate the training, test and calibration runs (both cameras)")
        toward = azimuth_deg(self.rig["left"])
        runs = {"train": ("grid", self.plan.grid_speed, 6.0, 1),
                "test": ("squares", self.plan.squares_speed, 6.0, 2),
                "calib": ("hold", 1.0, self.plan.hold_fps, 3)}
        for split, (kind, speed, fps, seed) in runs.items():
            folder = self.out / "data" / split
            if all((folder / c / "frames.csv").is_file() for c in CAMERAS):
                self.log(f"   {folder}: already there, kept")
                continue
            natural = make_trajectory(kind, self.arm, fps=fps, toward_deg=toward)
            motion = make_trajectory(kind, self.arm, fps=fps, toward_deg=toward,
                                     duration=natural.duration / speed)
            total = int(round(motion.duration * fps)) + 1
            report = simulate(folder, motion, fps=fps, seed=self.seed + seed,
                              progress=self._bar(f"simulate {split}", total))
            self.log(f"   {folder}: {report.frames} frames x 2 cameras, "
                     f"{report.frames_per_second:.0f} frames/s per camera")
        self._done("simulate")

    def calibrate(self):
        self._step("fit the background subtractors and calibrate each camera")
        self.calib, self.background, self.calib_rows, self.background_rows = {}, {}, [], []
        for cam in CAMERAS:
            train = Recording(self.out / "data" / "train" / cam)
            background = KMeansBackground().fit(train)
            rec = Recording(self.out / "data" / "calib" / cam)
            calib = calibrate_recordings([rec], self.arm, background=background)
            calib.background = f"{cam}.background.npz"
            folder = self.out / "calib"
            folder.mkdir(parents=True, exist_ok=True)
            background.save(folder / calib.background)
            calib.save(folder / f"{cam}.json")
            rot, origin, workspace = pose_error(calib.cam2robot, rec.cam2robot)
            mask = ArmMask.for_arm(background, self.arm, calib.cam2robot)
            self.calib[cam], self.background[cam] = calib, mask
            test = Recording(self.out / "data" / "test" / cam)
            frames = [test.frame(i) for i in range(0, len(test), 5)]
            learnable = learnable_pixels(train)
            _, alone = mask_scores(background, frames, learnable)
            _, score = mask_scores(mask, frames, learnable)
            self.background_rows.append([cam, f"{alone['iou']:.3f}", f"{score['iou']:.3f}",
                                         f"{score['iou_min']:.3f}", f"{score['iou_learnable']:.3f}",
                                         f"{score['ms']:.2f}"])
            self.calib_rows.append([cam, f"{calib.residual_mm:.2f}", f"{rot:.2f}",
                                    f"{origin * 1000:.1f}", f"{workspace * 1000:.1f}"])
        self.log(_table(BACKGROUND_HEADER, self.background_rows))
        table = _table(["camera", "residual mm", "rotation err deg", "origin err mm",
                        "worst in working space mm"], self.calib_rows)
        self.log(table)
        self._done("calibrate")

    def clouds(self):
        self._step("arm clouds in the robot frame (background, point cloud)")
        self.data = {}
        for split in ("train", "test"):
            for cam in CAMERAS:
                rec = Recording(self.out / "data" / split / cam)
                clouds, truth, _ = clouds_from_recording(
                    rec, self.calib[cam].cam2robot, self.background[cam],
                    progress=self._bar(f"clouds {split}/{cam}", len(rec)))
                self.data[split, cam] = (rec, clouds, truth)
        self._done("clouds")

    def train_graph(self):
        self._step("train the graph models (one per camera)")
        self.graph = {}
        for cam in CAMERAS:
            rec, clouds, truth = self.data["train", cam]
            tracker, metrics = train_graph(clouds, truth, self.arm, timestamps=rec.timestamps,
                                           progress=self._bar(f"train graph {cam}", len(clouds)))
            tracker.cam2robot, tracker.background = self.calib[cam].cam2robot, self.background[cam]
            save_graph_model(self.out / "models" / f"graph-{cam}", tracker,
                             training={"recording": str(rec.path), **metrics})
            self.graph[cam] = tracker
            self.log(f"   {cam}: training MAE per angle {metrics['train_mae_deg_raw']} deg raw, "
                     f"{metrics['train_mae_deg_corrected']} deg corrected")
        self._done("train graph")

    def train_cnn(self):
        from o3dtrack.cnn.train import TrainConfig, save_cnn_model, train_cnn
        from o3dtrack.pipeline import SMOOTHER, CnnTracker, fit_cnn_smoother

        self._step(f"train the CNN on both cameras' clouds (up to {self.plan.cnn_epochs} epochs, "
                   f"{self.plan.cnn_minutes:g} min)")
        clouds, truth = [], []
        for cam in CAMERAS:
            _, c, t = self.data["train", cam]
            use = np.flatnonzero(np.isfinite(t).all(axis=1)
                                 & np.array([len(p) >= 80 for p in c]))[::self.plan.cnn_every]
            clouds += [c[i] for i in use]
            truth.append(t[use])
        config = TrainConfig(epochs=self.plan.cnn_epochs, max_minutes=self.plan.cnn_minutes,
                             seed=self.seed)
        bar = self._bar("train cnn (epochs)", config.epochs)
        result = train_cnn(clouds, np.concatenate(truth), self.arm, config=config,
                           progress=lambda epoch, step, steps, *_: bar(epoch + step / steps),
                           log=lambda line: self.log(f"   {line}"))
        path = save_cnn_model(self.out / "models" / "cnn", result, config,
                              {"recordings": [str(self.data["train", c][0].path) for c in CAMERAS],
                               "frames": len(clouds)})
        rec, c, _ = self.data["train", "left"]
        smoother = fit_cnn_smoother(result.net, result.coder, c, rec.timestamps)
        smoother.save(path / SMOOTHER)
        self.cnn = {cam: CnnTracker(self.arm, self.calib[cam].cam2robot, self.background[cam],
                                    result.net, result.coder) for cam in CAMERAS}
        self.cnn_smoother = smoother
        self.cnn_result = result
        self.log(f"   {result.stopped}; best epoch {result.best_epoch}, validation MAE "
                 f"{result.best_val_mae_deg} deg")
        self._done("train cnn")

    def track(self):
        self._step("track the runs with both models and smooth them")
        self.metrics, self.kalman_rows = {}, []
        toward = azimuth_deg(self.rig["left"])
        for model in ("graph", "cnn"):
            for cam in CAMERAS:
                tracker = self.graph[cam] if model == "graph" else self.cnn[cam]
                smoother = tracker.smoother if model == "graph" else self.cnn_smoother
                for split in ("train", "test"):
                    rec, clouds, truth = self.data[split, cam]
                    if isinstance(tracker, GraphTracker):
                        tracker.fitter.reset()
                    bar = self._bar(f"track {model} {split}/{cam}", len(clouds))
                    raw = []
                    for i, points in enumerate(clouds):
                        raw.append(tracker.estimate(points))
                        bar(i + 1)
                    online = smoother.online()
                    stamps = rec.timestamps
                    variants = {"raw": raw,
                                "online": [filtered(r, online, self.arm, t) for r, t in zip(raw, stamps)],
                                "offline": smoothed(raw, smoother, self.arm, stamps)}
                    path = self.out / "tracks" / f"{model}-{cam}-{split}.csv"
                    path.parent.mkdir(parents=True, exist_ok=True)
                    with TrackWriter(path) as writer:
                        for i, r in enumerate(variants["offline"]):
                            writer.write(i, float(rec.timestamps[i]), r)
                    scores = {k: self._score(v, truth) for k, v in variants.items()}
                    pointing = np.abs(np.degrees(truth[:, 0]) - toward) < 5
                    scores["pointing"] = self._score(variants["offline"], truth, pointing)
                    self.metrics[model, cam, split] = scores
                    if split == "test":
                        self.kalman_rows.append([model, cam] + [f"{scores[k]['err_alpha_deg']:.2f}"
                                                                for k in ("raw", "online", "offline")])
        self._done("track")

    def _score(self, results, truth, select=None):
        ok = np.array([r.status == "ok" for r in results])
        angles = np.array([np.degrees(r.angles) if r.status == "ok" else np.full(3, np.nan)
                           for r in results])
        tool = np.array([r.tool * 1000 if r.status == "ok" else np.full(3, np.nan)
                         for r in results])
        inside = np.isfinite(truth).all(axis=1)
        truth_tool = tool_mm_from_deg(self.arm, np.degrees(truth))
        if select is not None:
            keep = select & inside
            angles, tool, ok, truth, truth_tool = (a[keep] for a in (angles, tool, ok, truth,
                                                                     truth_tool))
        return tracking_errors(angles, np.degrees(truth), tool, truth_tool, ok)

    def outputs(self):
        self._step("plots, snapshots and Table 4")
        from o3dtrack.io.output import read_track
        from o3dtrack.plots import plot_run
        from o3dtrack.render import SnapshotRenderer, skeleton_points

        for model in ("graph", "cnn"):
            for cam in CAMERAS:
                rec = self.data["test", cam][0]
                _, stamps, angles, tool, _ = read_track(self.out / "tracks" / f"{model}-{cam}-test.csv")
                truth_deg, _ = rec.state_at(stamps)
                truth_tool = tool_mm_from_deg(self.arm, truth_deg)
                plot_run(self.out / "plots", stamps, angles, tool, truth_deg, truth_tool,
                         title=f"{model}, {cam} camera, test run:", prefix=f"{model}-{cam}-")
        rec, clouds, _ = self.data["test", "left"]
        _, _, angles, _, ok = read_track(self.out / "tracks" / "graph-left-test.csv")
        with SnapshotRenderer() as renderer:
            for i in range(0, len(clouds), max(len(clouds) // 8, 1)):
                skeleton = skeleton_points(self.arm, np.radians(angles[i])) if ok[i] else None
                renderer.render(clouds[i], skeleton, self.out / "snapshots" / f"graph-left-{i:05d}.png")
        one_thread()  # the paper's Table 4 is one thread; everything after this step is light
        self.table4 = stage_table(rec, {"graph": (self.graph["left"], self.graph["left"].smoother),
                                        "cnn": (self.cnn["left"], self.cnn_smoother)},
                                  frames=100 if self.quick else 300)
        self._done("outputs")

    # ------------------------------------------------------------------ report
    def report(self):
        rows = []
        for (model, cam, split), scores in self.metrics.items():
            m = scores["offline"]
            rows.append([cam, model, split, *(f"{m[f'mae_alpha{j}_deg']:.2f}" for j in range(3)),
                         f"{m['err_alpha_deg']:.2f}", *(f"{m[f'mae_{a}_mm']:.1f}" for a in "xyz"),
                         f"{m['err_pos_mm']:.1f}", str(m["misses"])])
        table3 = _table(["camera", "model", "run", "MAE B", "MAE L", "MAE R", "err_alpha",
                         "MAE x", "MAE y", "MAE z", "err_pos", "misses"], rows)
        pointing = _table(["model", "camera", "err_alpha deg", "err_pos mm", "frames"],
                          [[model, cam, f"{s['pointing']['err_alpha_deg']:.2f}",
                            f"{s['pointing']['err_pos_mm']:.1f}", str(s["pointing"]["frames"])]
                           for (model, cam, split), s in self.metrics.items() if split == "test"])
        kalman = _table(["model", "camera", "raw", "online filter", "offline smoother"],
                        self.kalman_rows)
        targets = self._targets()
        text = "\n\n".join([
            f"o3dtrack demo ({'quick' if self.quick else 'full'}), simulated D435 data",
            "Arm mask (every 5th test frame against the simulator's masks): the k-means "
            "subtractor (grey + depth), then, with the calibration, depth inside the arm's zone "
            "above its base and the holes in the arm's depth filled\n"
            + _table(BACKGROUND_HEADER, self.background_rows)
            + "\nk-means alone: the per-pixel subtractor's mask. learnable: pixels the training "
            "run showed free of the arm at least a fifth of the time; no per-pixel model can know "
            "the others (the turret on the base, which looks the same at every B)",
            "Calibration (3 poses, against the simulator's camera_pose.json)\n"
            + _table(["camera", "residual mm", "rotation err deg", "origin err mm",
                      "worst in working space mm"], self.calib_rows),
            "Table 3: errors (deg, mm) after Kalman smoothing (offline)\n" + table3,
            "Test run, arm pointing at the left camera (B within 5 deg of its azimuth)\n" + pointing,
            "Kalman smoothing, test err_alpha (deg)\n" + kalman,
            "Table 4: ms per frame, one thread (left camera, test run)\n" + self.table4,
            "Targets\n" + targets,
            "Step times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in self.times.items())])
        (self.out / "report.txt").write_text(text + "\n")
        summary = {f"{m}/{c}/{s}": {k: v for k, v in sc["offline"].items()}
                   for (m, c, s), sc in self.metrics.items()}
        (self.out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
        return text

    def _targets(self):
        lines = []

        def check(name, value, limit, unit, at_least=False):
            met = value >= limit if at_least else value <= limit
            unit = f" {unit}" if unit else ""
            lines.append(f"{name}: {value:.2f}{unit} (target {'>=' if at_least else '<='} "
                         f"{limit:g}{unit}): {'met' if met else 'NOT met'}")

        for model, (alpha, pos) in {"graph": (1.0, 5.0), "cnn": (1.5, 8.0)}.items():
            for cam in CAMERAS:
                m = self.metrics[model, cam, "test"]["offline"]
                check(f"{model} {cam} err_alpha", m["err_alpha_deg"], alpha, "deg")
                check(f"{model} {cam} err_pos", m["err_pos_mm"], pos, "mm")
        for row in self.background_rows:
            check(f"arm mask {row[0]} IoU", float(row[2]), 0.9, "", at_least=True)
            check(f"arm mask {row[0]} ms per frame", float(row[5]), 2.0, "ms")
        for row in self.calib_rows:
            check(f"calibration {row[0]} rotation", float(row[2]), 0.5, "deg")
            check(f"calibration {row[0]} origin", float(row[3]), 3.0, "mm")
        if self.quick:
            lines.append("(quick runs play the motions 4-10x faster, with up to 10 deg between "
                         "frames, and train on 425 frames: a first look at the chain, not the "
                         "accuracy; the full demo measures the targets)")
        return "\n".join(lines)

    def run(self):
        self.simulate()
        self.calibrate()
        self.clouds()
        self.train_graph()
        self.train_cnn()
        self.track()
        self.outputs()
        return self.report()
