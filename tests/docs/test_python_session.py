"""The Python session of docs/python.md runs as printed, in the folder the quick start leaves
(data/, calib/, models/), and tracks the simulated arm as well as the command line does."""

import re
from pathlib import Path

import numpy as np
import pytest

from o3dtrack.io.output import read_track
from o3dtrack.io.recording import Recording

PAGE = Path(__file__).resolve().parents[2] / "docs" / "python.md"


def python_blocks(text):
    """The ```python blocks of a Markdown page, in order."""
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


@pytest.fixture
def quick_start_folder(tmp_path, monkeypatch, rig_runs, left_model):
    """A folder laid out as the quick start leaves it: the short simulated runs as data/, the
    left camera's calibration (with its background subtractor) in calib/ and its graph model
    as models/graph-left."""
    calib, graph = left_model
    (tmp_path / "data").symlink_to(rig_runs, target_is_directory=True)
    (tmp_path / "calib").symlink_to(calib.parent, target_is_directory=True)
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "graph-left").symlink_to(graph, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_page_has_the_session():
    blocks = python_blocks(PAGE.read_text())
    assert blocks and "o3t.track_source(" in blocks[0] and "o3t.evaluate_track(" in blocks[0]


def test_the_python_session_tracks_the_arm(quick_start_folder, capsys):
    namespace = {}
    for block in python_blocks(PAGE.read_text()):
        exec(compile(block, str(PAGE), "exec"), namespace)
    printed = capsys.readouterr().out

    test = Recording(quick_start_folder / "data" / "test" / "left")
    truth, _ = test.state_at()
    # one row per frame, and the tracked angles against the simulator's robot log: frames 10 s
    # apart from a model of a 40x-fast grid are right to a few degrees in L and R, and B, which
    # the cloud's heading pins, to one or two; another camera's pose or an untrained model errs
    # by tens, and a calibration turned 8 deg about the base axis puts B 8 deg off
    frame, _, angles, _, ok = read_track(quick_start_folder / "track.csv")
    assert frame.tolist() == list(range(len(test))) and ok.sum() >= len(test) - 2
    assert np.abs(angles[ok] - truth[ok]).mean() < 4.0
    metrics = namespace["metrics"]
    assert metrics["frames"] == len(test) and metrics["err_alpha_deg"] < 4.0
    assert metrics["mae_alpha0_deg"] < 3.0
    # 4 deg at the arm's reach of 0.3 m is about 21 mm
    assert metrics["err_pos_mm"] < 25.0
    assert f"err_alpha {metrics['err_alpha_deg']:.2f} deg" in printed

    # the model trained from Python learned the training run's angles, and saved a model
    # directory that loads
    mine = namespace["mine"]
    assert np.mean(mine.metrics_["train_mae_deg_corrected"]) < 3.0
    loaded = namespace["o3t"].load_model(quick_start_folder / "models" / "graph-mine",
                                         namespace["arm"])
    assert loaded.kind == "graph"

    # the monitor's rows: the robot's state beside each estimate, and on a run without a fault
    # a divergence (the largest of the three joints' differences, a few times their mean error)
    # well under the tens of degrees a wrong camera or model gives
    watched = namespace["watched"]
    assert watched.rows == len(test) and watched.mode == "online"
    header = (quick_start_folder / "watch.csv").read_text().splitlines()[0].split(",")
    assert header[-5:] == ["robot_alpha0_deg", "robot_alpha1_deg", "robot_alpha2_deg",
                           "divergence_deg", "divergence_mm"]
    divergence = np.array([c.values[3] for c in watched.checks if c.values[3] is not None])
    assert len(divergence) >= len(test) - 2 and np.median(divergence) < 10.0

    assert "calib/no-such-camera.json: calibration file not found" in printed
