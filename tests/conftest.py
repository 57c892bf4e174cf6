import numpy as np
import pytest

from o3dtrack.robot import ArmModel
from o3dtrack.sim.simulate import azimuth_deg, default_rig, make_trajectory, simulate


@pytest.fixture(scope="session")
def arm():
    return ArmModel.load()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def rig_runs(tmp_path_factory, arm):
    """Short simulated runs of one rig, with D435 noise: a fast grid (training), a few squares
    frames (test) and the arm held still in the three calibration poses, for both cameras."""
    out = tmp_path_factory.mktemp("rig")
    rig = default_rig()
    grid = make_trajectory("grid", arm)
    simulate(out / "train", make_trajectory("grid", arm, duration=grid.duration / 40), seed=1)
    squares = make_trajectory("squares", arm, toward_deg=azimuth_deg(rig[0]))
    simulate(out / "test", squares, frames=12, fps=0.1, seed=2)
    simulate(out / "hold", make_trajectory("hold", arm), fps=1.5, seed=3)
    return out


def run_cli(*args, check=True):
    """Run ``python -m o3dtrack ARGS``; (returncode, stdout, stderr). Never a traceback."""
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "o3dtrack", *map(str, args)],
                            capture_output=True, text=True)
    assert "Traceback" not in result.stderr, result.stderr
    if check:
        assert result.returncode == 0, result.stderr
    return result.returncode, result.stdout, result.stderr


@pytest.fixture(scope="session")
def left_model(rig_runs, tmp_path_factory):
    """The left camera calibrated (with its background) and a graph model trained on the short grid."""
    out = tmp_path_factory.mktemp("left")
    calib = out / "left.json"
    run_cli("calibrate", rig_runs / "hold" / "left", "--background", rig_runs / "train" / "left",
            "-o", calib, "--frames", "6")
    run_cli("train", "graph", "--train", rig_runs / "train" / "left", "--calib", calib,
            "-o", out / "graph")
    return calib, out / "graph"
