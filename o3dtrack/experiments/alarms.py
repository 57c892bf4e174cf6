"""``o3dtrack bench alarms``: the safety monitor's false alarms per hour and detection delays,
over an hour and more of clean simulated motion, with one camera and with two fused.

A rig is simulated and set up as a user would set it up: hold the calibration poses, calibrate
each camera and refine it over the grid training run, train a graph model on the left camera
and one on both cameras fused. Then clean runs are simulated (moves between random poses, and
the squares, at several speeds and seeds), tracked once each, and the monitor is run over them
at each sensitivity of the sequential test (:data:`NATS`) and with the fixed thresholds of
``--thresholds error``:

- on the runs as they are, every alarm is false;
- faults are put into each run at random moments: a step offset of 2, 3 or 6 degrees in one
  joint of the robot's log (a slipped belt, lost steps), the log frozen as the arm moves off
  (a stalled controller), the arm stopped in the images as the log moves off (a collision,
  a blocked motor: the frame of that moment repeats with the later times), and a drift of 1
  degree per second in one joint. The delay is from the fault's start to the first alarm.

The sensitivity is chosen on the tuning runs (:data:`TUNING_RUNS`): the lowest evidence at which
neither setup raised a false alarm on them, one step up the grid for room. The held-out runs
(:data:`HELD_OUT_RUNS`, at least an hour) were used for nothing else and give the figures.
"""

from __future__ import annotations

import os
import pickle
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from o3dtrack.experiments.chain import SimRun, SimulatedRig
from o3dtrack.experiments.faults import (
    FAULT_KINDS,
    FAULTS_PER_RUN,
    WARM_S,
    WINDOW_S,
    Fault,
    faulty_log,
    plan_faults,
    run_tracker,
)
from o3dtrack.experiments.faults import held as held_step
from o3dtrack.io.matching import recording_steps
from o3dtrack.io.result import TrackResult
from o3dtrack.report.tables import Table
from o3dtrack.tracking.monitor import ALARM_NATS, Monitor, RobotLog, SequentialTest, Thresholds
from o3dtrack.vision.camera import Camera

#: The sensitivities of the sequential test the curve is drawn at (nats of evidence).
NATS = (8.0, 12.0, 16.0, 22.0, 27.0, 33.0, 40.0, 50.0)
#: The runs the default sensitivity is chosen on.
TUNING_RUNS = {
    "tune-1": SimRun("wander", seed=1, motion_seed=1),
    "tune-2": SimRun("wander", speed=1.5, seed=2, motion_seed=2),
    "tune-3": SimRun("squares", seed=3),
    "tune-4": SimRun("wander", speed=0.75, seed=4, motion_seed=4),
    "tune-5": SimRun("squares", speed=1.25, seed=5),
    # looked at while the bench was made: a tuning run since
    "wander-1": SimRun("wander", speed=1.5, seed=101, motion_seed=101),
}
#: The runs the figures come from (61 minutes): used for nothing else.
def _wander(k):
    return SimRun("wander", speed=(1.0, 1.5, 0.75)[k % 3], seed=100 + k, motion_seed=100 + k)


HELD_OUT_RUNS = {
    **{f"wander-{k}": _wander(k) for k in range(2, 16)},
    **{f"squares-{k}": SimRun("squares", speed=(1.0, 1.25)[k % 2], seed=120 + k)
       for k in range(1, 5)},
    "wander-16": _wander(16),
}
#: The tuning runs the monitor's errors are learned from in the variant that learns them from
#: normal runs (as ``train monitor`` does), and those the sensitivity is chosen on.
SCALE_RUNS = ("tune-1", "tune-2", "tune-3")
CHOICE_RUNS = ("tune-4", "tune-5", "wander-1")
#: Where the sequential test's expected errors come from: the model's own (the parts of its
#: training run, held out), or normal runs (``train monitor``).
VARIANTS = ("normal runs", "training run")
#: The two setups: their names and the cameras they watch with.
SETUPS = {"one camera": ("left",), "two fused": ("left", "right")}


@dataclass
class Tracked:
    """One run tracked by one setup: its frame times, the robot's true log, the results, and
    for each stopped-arm fault the results of its window tracked with the images held."""

    stamps: np.ndarray
    log: tuple
    results: list
    faults: list
    stopped: dict = field(default_factory=dict)  # fault index -> (stamps, results)

    @property
    def hours(self):
        return float(self.stamps[-1] - self.stamps[0]) / 3600.0


# ---------------------------------------------------------------------------- tracking
def _steps(recordings, indices, held=None):
    """The time steps ``indices`` of a run's recordings (``recording_steps``); with ``held``
    (a step index) every step from it on shows that step's images at its own time (the arm
    stopped)."""
    if held is None:
        yield from recording_steps(recordings, indices)
        return
    yield from recording_steps(recordings, [i for i in indices if i < held])
    stopped = next(recording_steps(recordings, [held]))
    stamps = recordings[0].timestamps
    yield from (held_step(stopped, i, stamps[i]) for i in indices if i >= held)


def _compact(results):
    """Results without what the bench does not need (they cross processes)."""
    return [TrackResult(r.status, r.angles, r.tool, r.residual) for r in results]


def track_run(task):
    """Simulate one run if it is not there, and track it with each setup (a process of its
    own: ``task`` is (out, name, run, seed, setups, scene)). Returns {setup: Tracked}."""
    from o3dtrack.arm.loader import load_arm
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import tracker_for

    out, name, run, seed, setups, scene = task
    arm = load_arm()
    rig = SimulatedRig(out, arm, scene=scene)
    rig.simulate({name: run}, keep=True)
    done = {}
    for setup, (model_dir, cams) in setups.items():
        recordings = [rig.recording(name, c) for c in cams]
        model = load_model(model_dir, arm)
        tracker = tracker_for(model, [Camera.load(Path(out) / "calib" / f"{c}.json", arm)
                                      for c in cams])
        first = recordings[0]
        stamps = np.asarray(first.timestamps, float)
        log = tuple(np.asarray(a, float) for a in first.robot_state)
        results, _ = run_tracker(tracker, _steps(recordings, range(len(first))), None,
                                 Monitor(arm, None, None))
        faults = plan_faults(stamps, log, seed)
        tracked = Tracked(stamps, log, _compact(results), faults)
        for k, fault in enumerate(faults):
            if fault.kind != "stopped arm":
                continue
            i0 = int(np.searchsorted(stamps, fault.start))
            begin = int(np.searchsorted(stamps, fault.start - WARM_S))
            end = int(np.searchsorted(stamps, fault.start + WINDOW_S))
            seg, _ = run_tracker(tracker, _steps(recordings, range(begin, end), held=i0), None,
                                 Monitor(arm, None, None))
            tracked.stopped[k] = (stamps[begin:end], _compact(seg))
        done[setup] = tracked
    return name, done


# ---------------------------------------------------------------------------- the monitor
def _alarms(arm, log, rule, stamps, results, after=None):
    """The times of a monitor's alarms over tracked results, against the robot's log."""
    monitor = Monitor(arm, RobotLog(*log), rule)
    out = []
    for k, (t, r) in enumerate(zip(stamps, results)):
        check = monitor.check(k, t, r)
        if check.event is not None and check.event["event"] == "diverged":
            if after is None or t >= after:
                out.append(float(t))
                if after is not None:
                    break
    return out


def fault_delays(arm, tracked, rule):
    """Each fault's delay (seconds from its start to the first alarm; None: none within
    :data:`WINDOW_S`), in the order of ``tracked.faults``."""
    delays = []
    for k, fault in enumerate(tracked.faults):
        if fault.kind == "stopped arm":
            stamps, results = tracked.stopped[k]
        else:
            keep = (tracked.stamps >= fault.start - WARM_S) & (tracked.stamps < fault.start + WINDOW_S)
            stamps = tracked.stamps[keep]
            results = [r for r, kept in zip(tracked.results, keep) if kept]
        alarm = _alarms(arm, faulty_log(tracked.log, fault), rule, stamps, results,
                        after=fault.start)
        delays.append(alarm[0] - fault.start if alarm else None)
    return delays


@dataclass
class Measured:
    """What one rule made of a set of tracked runs."""

    hours: float
    false_alarms: int
    delays: dict  # fault label -> list of delays (None: missed)

    @property
    def per_hour(self):
        return self.false_alarms / self.hours if self.hours else np.nan

    def summary(self, label):
        values = self.delays.get(label, [])
        caught = [d for d in values if d is not None]
        if not caught:
            return len(values), 0, np.nan, np.nan
        return len(values), len(caught), float(np.median(caught)), float(np.max(caught))


def measure(arm, runs, rule):
    """A rule over tracked runs (a list of Tracked): false alarms on the runs as they are and
    each fault's delay."""
    hours, alarms, delays = 0.0, 0, {}
    for tracked in runs:
        hours += tracked.hours
        alarms += len(_alarms(arm, tracked.log, rule, tracked.stamps, tracked.results))
        for fault, delay in zip(tracked.faults, fault_delays(arm, tracked, rule)):
            delays.setdefault(fault.label, []).append(delay)
    return Measured(hours, alarms, delays)


def choose_nats(curves):
    """The default sensitivity from the tuning runs' curves ({setup: {nats: Measured}}): the
    lowest of :data:`NATS` at which no setup raised a false alarm, one step up for room."""
    clean = [n for n in NATS if all(curve[n].false_alarms == 0 for curve in curves.values())]
    if not clean:
        return NATS[-1]
    k = NATS.index(clean[0])
    return NATS[min(k + 1, len(NATS) - 1)]


# ---------------------------------------------------------------------------- the bench
LABELS = tuple(Fault(kind, size, 0.0).label for kind, size in FAULT_KINDS)


def _fmt(value):
    return "-" if value is None or not np.isfinite(value) else f"{value:.2f}"


def _delay_cells(measured):
    cells = []
    for label in LABELS:
        cases, caught, median, worst = measured.summary(label)
        cells.append(f"{_fmt(median)} / {_fmt(worst)}" + ("" if caught == cases else
                                                         f" ({cases - caught} missed)"))
    return cells


def bench_alarms(out, arm, *, minutes=None, tuning=True, workers=None, scene=None, log=None,
                 progress=None):
    """Run the bench (see the module) into ``out``; returns its tables and the figure's data.

    Parameters
    ----------
    out : str or Path
    arm : o3dtrack.arm.model.ArmModel
    minutes : float, optional
        Take held-out runs until they last this long (default: all of :data:`HELD_OUT_RUNS`).
    tuning : bool
        Also run the tuning runs and choose the sensitivity on them.
    workers : int, optional
        Processes tracking runs side by side (default: the machine's cores).
    scene : dict, optional
        ``simulate_run``'s scene options (an arm variant, a random rig).
    log, progress : callables, optional
    """
    out = Path(out)
    log = log or (lambda line: None)
    rig = SimulatedRig(out, arm, scene=scene, log=log, progress=progress)
    log("the rig: hold, grid training run, calibration, models")
    rig.simulate({"hold": SimRun("hold"), "train": SimRun("grid")}, keep=True)
    models = {"one camera": out / "models" / "left", "two fused": out / "models" / "fused"}
    if not all((p / "manifest.json").is_file() for p in models.values()):
        rig.calibrate(keep=True)
        left = rig.train_graph(["left"])
        right = rig.train_graph(["right"])
        fused = rig.train_graph(["left", "right"], members=[left, right])
        left.save(models["one camera"], training={"recording": str(rig.path("train", "left"))})
        fused.save(models["two fused"], training={"fused": True})
        shutil.rmtree(out / "tracks", ignore_errors=True)  # tracked by other models
    setups = {name: (str(models[name]), cams) for name, cams in SETUPS.items()}
    held = dict(HELD_OUT_RUNS)
    if minutes is not None:
        held, total = {}, 0.0
        for name, run in HELD_OUT_RUNS.items():
            if total >= 60 * minutes:
                break
            held[name] = run
            total += (run.frames or _frames(run, arm)) / run.fps
    runs = {**(TUNING_RUNS if tuning else {}), **held}
    # each run's faults are seeded by its place among all the runs, whichever are run
    place = {name: k for k, name in enumerate({**TUNING_RUNS, **HELD_OUT_RUNS})}
    tasks = [(str(out), name, run, place[name], setups, scene) for name, run in runs.items()]
    tracked = {}
    cache = out / "tracks"
    cache.mkdir(parents=True, exist_ok=True)
    for name in runs:
        if (cache / f"{name}.pickle").is_file():
            tracked[name] = pickle.loads((cache / f"{name}.pickle").read_bytes())
    todo = [task for task in tasks if task[1] not in tracked]
    cores = workers or os.cpu_count() or 1
    workers = max(1, min(len(todo), cores))
    log(f"{len(runs)} clean runs ({len(runs) - len(todo)} tracked before), tracked by "
        f"{', '.join(SETUPS)}" + (f", {workers} at a time" if todo else ""))
    with ProcessPoolExecutor(workers) as pool:
        for k, (name, done) in enumerate(pool.map(track_run, todo)):
            tracked[name] = done
            (cache / f"{name}.pickle").write_bytes(pickle.dumps(done))
            if progress is not None:
                progress("clean runs", k + 1, len(todo))
    from o3dtrack.tracking.chain import calibrate_monitor
    from o3dtrack.tracking.models import load_model

    fitted = {name: load_model(path, arm) for name, path in models.items()}
    scales = {setup: {"training run": fitted[setup].error_scale_} for setup in SETUPS}
    if tuning:
        for setup in SETUPS:
            scales[setup]["normal runs"] = calibrate_monitor(
                [run_errors(tracked[n][setup]) for n in SCALE_RUNS], arm)
    variants = [v for v in VARIANTS if all(v in scales[s] for s in SETUPS)]
    fixed = {setup: Thresholds.for_model(fitted[setup], arm, measure="error") for setup in SETUPS}
    jobs = {}
    for setup in SETUPS:
        held_runs = [tracked[n][setup] for n in held]
        jobs[(setup, "thresholds", None, "held-out")] = (held_runs, fixed[setup])
        for variant in variants:
            for nats in NATS:
                rule = SequentialTest(scales[setup][variant], nats=nats)
                jobs[(setup, variant, nats, "held-out")] = (held_runs, rule)
                if tuning:
                    jobs[(setup, variant, nats, "tuning")] = (
                        [tracked[n][setup] for n in CHOICE_RUNS], rule)
    workers = cores
    log(f"the monitor over the runs: {len(jobs)} rules and run sets, {workers} at a time")
    measured = {}
    with ProcessPoolExecutor(workers) as pool:
        for k, (key, result) in enumerate(zip(jobs, pool.map(_measure_job, jobs.values()))):
            measured[key] = result
            if progress is not None:
                progress("the monitor", k + 1, len(jobs))
    chosen = None
    if tuning:
        chosen = choose_nats({setup: {n: measured[(setup, variants[0], n, "tuning")]
                                      for n in NATS} for setup in SETUPS})
    hours = measured[(next(iter(SETUPS)), "thresholds", None, "held-out")].hours
    where = "our default arm and rig" if not scene else (
        f"the {scene.get('arm_variant', 'default')} arm {scene.get('variant_seed', 0)} on the "
        f"{scene.get('rig', 'default')} rig {scene.get('rig_seed', 0)}")
    tables = _tables(measured, variants, chosen, fixed, hours, len(held), where)
    figure = {setup: {variant: {"nats": list(NATS), "per_hour": [
        measured[(setup, variant, n, "held-out")].per_hour for n in NATS],
        **{label: [measured[(setup, variant, n, "held-out")].summary(label)[2] for n in NATS]
           for label in LABELS}} for variant in variants} for setup in SETUPS}
    return tables, figure, chosen


def _measure_job(job):
    from o3dtrack.arm.loader import load_arm

    runs, rule = job
    return measure(load_arm(), runs, rule)


def run_errors(tracked):
    """A tracked clean run's trusted estimates against its log, as ``normal_run_errors`` gives
    them: true poses, errors (radians) and residuals (metres)."""
    from o3dtrack.tracking.chain import estimate_errors

    log = RobotLog(*tracked.log)
    return estimate_errors(tracked.results, [log.at(t)[0] for t in tracked.stamps])


def _frames(run, arm):
    from o3dtrack.sim.simulate import make_trajectory

    return int(round(make_trajectory(run.kind, arm, speed=run.speed, fps=run.fps,
                                     motion_seed=run.motion_seed).duration * run.fps)) + 1


def _tables(measured, variants, chosen, fixed, hours, runs, where):
    header = ["setup", "rule", "false alarms / h"] + [f"{label} s" for label in LABELS]
    rows = []
    for setup in SETUPS:
        for variant in variants:
            m = measured[(setup, variant, ALARM_NATS, "held-out")]
            rows.append([setup, f"sequential, {ALARM_NATS:g} nats, errors of the {variant}",
                         f"{m.per_hour:.2f} ({m.false_alarms})", *_delay_cells(m)])
        m = measured[(setup, "thresholds", None, "held-out")]
        rows.append([setup, f"thresholds {fixed[setup].deg:.2f} deg / {fixed[setup].mm:.1f} mm",
                     f"{m.per_hour:.2f} ({m.false_alarms})", *_delay_cells(m)])
    summary = Table("alarms", f"False alarms and detection delays: {where}, held-out runs",
                    header, rows,
                    f"{hours:.2f} hours of clean simulated motion in {runs} held-out runs (moves "
                    f"between random poses and the squares, several speeds and seeds) at 6 FPS, "
                    f"{where}, graph models; each fault {FAULTS_PER_RUN} times "
                    "per run at random moments. Delays: median / worst seconds from the fault's "
                    "start to the alarm (a frame comes every 0.17 s, and an alarm needs two). The "
                    "sequential test weighs each frame against the errors the model made on normal "
                    f"runs it was not trained on ({', '.join(SCALE_RUNS)}, as `train monitor` "
                    "learns them), or on the parts of its training run each held out of the "
                    "correction (what a model has before `train monitor`). The thresholds are "
                    "`--thresholds error`, 5 x the model's mean error.")
    curve_rows = []
    for setup in SETUPS:
        for variant in variants:
            for n in NATS:
                m = measured[(setup, variant, n, "held-out")]
                tune = measured.get((setup, variant, n, "tuning"))
                curve_rows.append([setup, variant, f"{n:g}", f"{m.per_hour:.2f} ({m.false_alarms})",
                                   "-" if tune is None else str(tune.false_alarms),
                                   *[_fmt(m.summary(label)[2]) for label in LABELS]])
    note = ("Each sensitivity of the sequential test: false alarms per hour on the held-out runs "
            f"(their count), false alarms on the tuning runs {', '.join(CHOICE_RUNS)}, and the "
            "median delay of each fault on the held-out runs. ")
    if chosen is not None:
        note += (f"On the tuning runs, with the errors of normal runs, the lowest sensitivity "
                 f"at which neither setup raised a false alarm, one step up for room, is "
                 f"{chosen:g} nats; the default (`monitor --nats`) is {ALARM_NATS:g}.")
    curve = Table("curve", f"False alarms against delay, by sensitivity: {where}",
                  ["setup", "errors of the", "nats", "false alarms / h (held-out)",
                   "false alarms (tuning)"] + [f"{label} median s" for label in LABELS],
                  curve_rows, note)
    return [summary, curve]


def plot_curve(figure, path):
    """The false alarms per hour against the median delay of three faults, a point per
    sensitivity, one panel per setup; solid: errors of normal runs, dashed: of the training
    run; the star marks the default."""
    from o3dtrack.report.plots import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(figure), figsize=(6.5 * len(figure), 4.8), squeeze=False)
    colours = {"step 3 deg": "tab:blue", "step 6 deg": "tab:orange", "frozen log": "tab:green"}
    for ax, (setup, by_variant) in zip(axes[0], figure.items()):
        for variant, data in by_variant.items():
            per_hour = np.asarray(data["per_hour"], float)
            k = data["nats"].index(ALARM_NATS) if ALARM_NATS in data["nats"] else None
            for label, colour in colours.items():
                delays = np.asarray(data[label], float)
                ax.plot(delays, per_hour, marker="o", color=colour,
                        linestyle="-" if variant == VARIANTS[0] else "--",
                        label=f"{label}, errors of the {variant}")
                if k is not None:
                    ax.plot([delays[k]], [per_hour[k]], marker="*", markersize=14, color="black")
        ax.set_xlabel("median detection delay, s")
        ax.set_ylabel("false alarms per hour")
        ax.set_title(f"{setup} (star: the default, {ALARM_NATS:g} nats)")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
