"""The faults the monitor's bench puts into a run: a hand before the arm, lost steps and
collisions, each judged against what a tracker that reads the truth makes of it."""

import numpy as np
import pytest

from o3dtrack.experiments.faults import bench_monitor, occluded
from o3dtrack.io.recording import Recording
from o3dtrack.io.result import TrackResult
from o3dtrack.sim.simulate import make_trajectory, simulate
from o3dtrack.tracking.monitor import Thresholds


def test_an_occluder_is_nearer_the_camera_than_the_arm_it_covers(rig_runs):
    frame = Recording(rig_runs / "test" / "left").frame(3)
    v, u = np.argwhere(frame.mask == 255)[0]
    covered = occluded(frame, (u, v), radius_px=20, in_front_m=0.15)
    ring = (np.add.outer((np.arange(480) - v) ** 2, (np.arange(640) - u) ** 2) <= 400)
    arm_depth = np.median(frame.depth[ring & (frame.depth > 0)]) / frame.depth_scale
    assert np.all(covered.depth[ring] / frame.depth_scale == pytest.approx(arm_depth - 0.15, abs=2e-3))
    assert np.array_equal(covered.depth[~ring], frame.depth[~ring])


def test_faults_injected_into_fused_cameras_stop_every_camera_and_cover_only_the_first(arm,
                                                                                       tmp_path):
    simulate(tmp_path, make_trajectory("squares", arm, duration=10.0), fps=6.0, seed=4, clutter=0)
    left, right = Recording(tmp_path / "left"), Recording(tmp_path / "right")
    truth_deg, _ = left.state_at()
    images = [{hash(rec.frame(i).depth.tobytes()): i for i in range(len(rec))}
              for rec in (left, right)]
    seen = []

    class Truthful:
        """Reads the arm's true angles off the first camera's image it is given: a stopped
        image gives the angles of its moment; a covered one, those of its frame."""

        def __init__(self):
            self.arm = arm

        def reset(self):
            pass

        def track(self, step):
            first, second = step.frames
            k = images[0].get(hash(first.depth.tobytes()))
            seen.append((step.timestamp, k, images[1].get(hash(second.depth.tobytes())),
                         second.timestamp))
            angles = truth_deg[first.index if k is None else k]
            return None, TrackResult.from_angles(np.radians(angles), arm)

    result = bench_monitor([left, right], Truthful(), None, Thresholds(deg=1.0, mm=5.0), faults=3)
    interval = np.median(np.diff(left.timestamps))
    # each step pairs the right camera's own frame nearest in time, untouched by any fault
    assert all(j is not None and abs(t2 - t) <= interval / 2 for t, _, j, t2 in seen)
    assert result["false_alarms"] == 0 and result["held_deg"] < 0.01
    slips = [f for f in result["faults"] if f.kind == "lost steps"]
    stops = [f for f in result["faults"] if f.kind == "collision" and f.due is not None]
    assert len(slips) == 3 and all(f.delay is not None and f.delay <= 0.5 for f in slips)
    assert stops and all(f.delay is not None and f.delay <= 0.5 for f in stops)
    # the hand: the first camera's image changed, no alarm from a tracker it does not fool
    covered = [k for _, k, _, _ in seen if k is None]
    assert len(covered) >= 3 * round(1.0 / interval) - 3
    assert [o["alarms"] for o in result["occlusions"]] == [0, 0, 0]
