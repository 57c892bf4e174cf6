"""Trackers, the tracking loop and the models, on the short rig runs with their known angles."""

import numpy as np
import pytest

from o3dtrack.errors import ModelError, NotFittedError
from o3dtrack.io.output import read_track
from o3dtrack.io.recording import Recording
from o3dtrack.io.result import TrackResult
from o3dtrack.io.sources import BadFrame, Source
from o3dtrack.tracking.loop import smoothing_mode, track_source
from o3dtrack.tracking.models import GraphModel, load_model
from o3dtrack.tracking.trackers import make_tracker
from o3dtrack.tracking.training import training_frames, training_set
from o3dtrack.vision.camera import Camera
from o3dtrack.vision.cloud import MIN_ARM_POINTS


def test_a_result_from_angles_is_clipped_to_the_limits_with_its_tool(arm):
    result = TrackResult.from_angles(np.radians([190.0, 60.0, 30.0]), arm, residual=0.002)
    assert result.status == "ok" and np.degrees(result.angles[0]) == pytest.approx(180.0)
    np.testing.assert_allclose(result.tool, arm.tool_from_angles(result.angles))


def test_training_frames_are_those_the_trackers_accept(rng):
    clouds = [np.zeros((n, 3)) for n in (MIN_ARM_POINTS - 1, MIN_ARM_POINTS, 500, 500, 500)]
    angles = np.ones((5, 3))
    angles[3] = np.nan
    assert training_frames(clouds, angles).tolist() == [1, 2, 4]
    assert training_frames(clouds, angles, every=2).tolist() == [1, 4]


def test_a_training_set_joins_the_accepted_frames_of_each_run(rng):
    runs = []
    for k in range(2):
        clouds = [np.full((n, 3), 10.0 * k + i) for i, n in enumerate((MIN_ARM_POINTS - 1, 500, 500))]
        angles = np.arange(9, dtype=float).reshape(3, 3) + 100 * k
        runs.append((clouds, angles))
    clouds, angles = training_set(runs)
    assert [c[0, 0] for c in clouds] == [1, 2, 11, 12]  # the short cloud of each run left out
    np.testing.assert_array_equal(angles, np.vstack([runs[0][1][1:], runs[1][1][1:]]))


def test_an_unfitted_model_says_so(arm, tmp_path):
    with pytest.raises(NotFittedError, match="GraphModel is not fitted"):
        GraphModel(arm).save(tmp_path / "m")
    with pytest.raises(ModelError, match="no manifest.json"):
        load_model(tmp_path, arm)


class _Frames(Source):
    """A source of given items (frames and BadFrame), as a camera would deliver them."""

    def __init__(self, items):
        super().__init__("test")
        self.items, self.length = items, len(items)

    def __iter__(self):
        return iter(self.items)


def test_the_loop_tracks_every_frame_and_keeps_a_row_for_each_bad_one(rig_runs, left_model, arm,
                                                                      tmp_path):
    calib, model_path = left_model
    model = load_model(model_path, arm)
    tracker = make_tracker(model, Camera.load(calib, arm))
    rec = Recording(rig_runs / "test" / "left")
    frames = [rec.frame(i, mask=False) for i in range(6)]
    empty = frames[2]
    frames[2] = type(empty)(empty.index, empty.timestamp, empty.color, np.zeros_like(empty.depth),
                            empty.K, empty.depth_scale)
    frames[4] = BadFrame(4, frames[4].timestamp, "unreadable")
    bad = []
    run = track_source(_Frames(frames), tracker, tmp_path / "out.csv", smoother=model.smoother_,
                       on_bad_frame=bad.append)
    assert run.mode == "offline" and [b.index for b in bad] == [4]
    assert [r.status for r in run.final] == ["ok", "ok", "no_depth", "ok", "bad_frame", "ok"]
    index, stamps, angles, _, ok = read_track(tmp_path / "out.csv")
    assert index.tolist() == list(range(6)) and ok.tolist() == [r.status == "ok" for r in run.final]
    truth, _ = rec.state_at()
    # frames 10 s apart from a model of a 40x-fast grid: right to a few degrees, not better
    assert np.abs(angles[ok] - truth[:6][ok]).mean() < 5.0
    np.testing.assert_allclose(angles[ok], np.degrees([r.angles for r, k in zip(run.final, ok)
                                                       if k]), atol=1e-3)


def test_smoothing_follows_the_source(arm):
    class Smoother:
        pass

    assert smoothing_mode("auto", Smoother(), live=True) == "online"
    assert smoothing_mode("auto", Smoother(), live=False) == "offline"
    assert smoothing_mode("offline", None, live=False) == "none"
    with pytest.raises(ValueError, match="Expected smooth in"):
        smoothing_mode("sometimes", Smoother(), live=False)
