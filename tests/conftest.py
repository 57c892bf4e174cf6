"""Shared fixtures: the arm, short simulated runs of the default rig, its cameras calibrated and a
model trained on them, each made once per run (under pytest-xdist by one worker, for all); and
the share of the cores each process of a run may use."""

import os
import shutil

import numpy as np
import pytest

from o3dtrack.arm.loader import load_arm
from o3dtrack.arm.model import azimuth_deg
from o3dtrack.sim.simulate import default_rig, make_trajectory, simulate


def thread_share():
    """The threads a test process may run: every core in a plain run; under pytest-xdist (``-n``)
    an equal share for each worker, since more busy threads than cores leave OpenMP's threads
    spinning while they wait on each other (a torch training then takes many times as long)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return max(1, (cores or 1) // max(1, workers))


def pytest_configure(config):
    """Under pytest-xdist, hold each worker, and the commands it starts, to its share of the
    cores: BLAS now, OpenMP (torch) when it loads, unless the environment already says."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return
    threads = thread_share()
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, str(threads))
    from threadpoolctl import threadpool_limits

    threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")


def _made_once(tmp_path_factory, name, make):
    """``make(folder)`` into a new temporary folder, and the folder. Under pytest-xdist the first
    worker to ask makes it in the folder the run's workers share while the others wait for it,
    and all of them read what it made."""
    try:
        import fcntl
    except ImportError:  # no POSIX file locks: each worker makes its own
        fcntl = None
    if "PYTEST_XDIST_WORKER" not in os.environ or fcntl is None:
        folder = tmp_path_factory.mktemp(name)
        make(folder)
        return folder
    shared = tmp_path_factory.getbasetemp().parent
    folder, done = shared / name, shared / f"{name}.done"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # held until the file is closed
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # what a worker that failed left
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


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
    def make(out):
        rig = default_rig()
        grid = make_trajectory("grid", arm)
        simulate(out / "train", make_trajectory("grid", arm, duration=grid.duration / 40), seed=1)
        squares = make_trajectory("squares", arm, toward_deg=azimuth_deg(rig[0]))
        simulate(out / "test", squares, frames=12, fps=0.1, seed=2)
        simulate(out / "hold", make_trajectory("hold", arm), fps=1.5, seed=3)
    return _made_once(tmp_path_factory, "rig", make)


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
    def make(out):
        run_cli("calibrate", rig_runs / "hold" / "left", "--background",
                rig_runs / "train" / "left", "-o", out / "left.json", "--frames", "6")
        run_cli("train", "graph", "--train", rig_runs / "train" / "left", "--calib",
                out / "left.json", "-o", out / "graph")
    out = _made_once(tmp_path_factory, "left", make)
    return out / "left.json", out / "graph"


@pytest.fixture(scope="session")
def right_calib(rig_runs, tmp_path_factory):
    """The right camera calibrated (with its background) from its holds, as ``left_model``'s
    calibration is for the left."""
    def make(out):
        run_cli("calibrate", rig_runs / "hold" / "right", "--background",
                rig_runs / "train" / "right", "-o", out / "right.json", "--frames", "6")
    return _made_once(tmp_path_factory, "right", make) / "right.json"


@pytest.fixture(scope="session")
def train_backgrounds(left_model, right_calib):
    """Each camera's k-means background subtractor (grey and depth), fitted on its short training
    grid: those its calibration fitted and saved beside it."""
    from o3dtrack.vision.background import KMeansBackground

    return {name: KMeansBackground.load(calib.with_name(f"{name}.background.npz"))
            for name, calib in (("left", left_model[0]), ("right", right_calib))}
