import numpy as np
import pytest

from o3dtrack.arm.loader import load_arm
from o3dtrack.arm.model import azimuth_deg
from o3dtrack.sim.simulate import default_rig, make_trajectory, simulate


@pytest.fixture(scope="session")
def arm():
    return load_arm()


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
    """Run ``o3dtrack ARGS`` in this process with click's CliRunner; (exit code, stdout,
    stderr). Never a traceback: every failure must be one line and an exit status. The thread
    pools a benchmark pins to one thread are given back afterwards."""
    import traceback

    from click.testing import CliRunner
    from threadpoolctl import threadpool_limits

    from o3dtrack.cli.main import cli

    torch_threads = _torch_threads()
    with threadpool_limits(limits=None):
        result = CliRunner().invoke(cli, [str(a) for a in args], prog_name="o3dtrack")
    _torch_threads(torch_threads)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise AssertionError("".join(traceback.format_exception(*result.exc_info)))
    assert "Traceback" not in result.stderr, result.stderr
    if check:
        assert result.exit_code == 0, result.stderr
    return result.exit_code, result.stdout, result.stderr


def _torch_threads(count=None):
    import sys

    torch = sys.modules.get("torch")
    if torch is None:
        return None
    if count is not None:
        torch.set_num_threads(count)
    return torch.get_num_threads()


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
