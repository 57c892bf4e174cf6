"""Every command on the short simulated rig runs, through click's CliRunner: what it writes, and
bad input as one line and an exit status (the scenes and their truth come from conftest)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from o3dtrack.arm.loader import load_arm
from o3dtrack.io.output import read_track
from o3dtrack.io.recording import Recording
from o3dtrack.vision.calibration import Calibration, pose_error, workspace_error

from conftest import run_cli

COMMANDS = (["simulate"], ["info"], ["calibrate"], ["cloud"], ["train"], ["train", "graph"],
            ["train", "cnn"], ["track"], ["snapshot"], ["plot"], ["evaluate"], ["bench"],
            ["bench", "background"], ["bench", "graph"], ["bench", "cnn"], ["bench", "live"],
            ["bench", "soak"], ["demo"])


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_help_of_every_command(command):
    _, out, _ = run_cli(*command, "--help")
    assert out.startswith(f"Usage: o3dtrack {' '.join(command)}")


@pytest.mark.parametrize("command", [["track"], ["monitor"]], ids=" ".join)
def test_the_queue_default_in_the_help_is_the_live_sources(command):
    """The help is written out (the command line does not import the camera code to show it);
    the default it names must be the one a live source gets, and its wait at 90 FPS."""
    from o3dtrack.io.sources import LIVE_QUEUE

    _, out, _ = run_cli(*command, "--help")
    said = " ".join(out.split())
    assert f"[default: {LIVE_QUEUE}, {round(1000 * LIVE_QUEUE / 90)} ms at 90 FPS]" in said


def test_the_entry_point_runs_as_a_module():
    result = subprocess.run([sys.executable, "-m", "o3dtrack", "--version"], capture_output=True,
                            text=True)
    assert result.returncode == 0 and result.stdout.startswith("o3dtrack, version")


def test_without_open3d_it_says_what_to_install(tmp_path):
    # simulate draws the scene with Open3D (info reads a recording without it)
    code = ("import sys; sys.modules['open3d'] = None; from o3dtrack.cli import main; "
            f"sys.argv = ['o3dtrack', 'simulate', '-o', {str(tmp_path / 'run')!r}, '--frames', '1']; main()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert "Open3D is not installed: pip install 'o3dtrack[cpu]'" in result.stderr


def test_simulate_writes_two_recordings_and_replaces_only_when_asked(tmp_path):
    run_cli("simulate", "-o", tmp_path / "data", "--trajectory", "squares", "--frames", 3)
    for name in ("left", "right"):
        assert len(Recording(tmp_path / "data" / name)) == 3
    code, _, err = run_cli("simulate", "-o", tmp_path / "data", "--frames", 2, check=False)
    assert code == 1 and "not empty" in err  # nothing is replaced silently
    run_cli("simulate", "-o", tmp_path / "data", "--frames", 2, "--overwrite")
    assert len(Recording(tmp_path / "data" / "left")) == 2
    code, _, err = run_cli("simulate", "-o", tmp_path / "d", "--cameras", "top", check=False)
    assert code == 1 and err.strip() == "o3dtrack: error: unknown camera top: the rig has left, right"


def test_simulate_other_arms_and_rigs(tmp_path, arm):
    from o3dtrack.sim.scene import ArmSurface
    from o3dtrack.sim.variants import arm_parts, random_rig

    run_cli("simulate", "-o", tmp_path / "a", "--frames", 2, "--arm-variant", "random", "--variant-seed",
            7, "--rig", "random", "--rig-seed", 7)
    run_cli("simulate", "-o", tmp_path / "b", "--frames", 2, "--arm-variant", "random", "--variant-seed",
            7, "--rig", "random", "--rig-seed", 7)
    for name in ("left", "right"):
        a, b = Recording(tmp_path / "a" / name), Recording(tmp_path / "b" / name)
        np.testing.assert_array_equal(a.frame(1).depth, b.frame(1).depth)  # same seeds, same files
        np.testing.assert_allclose(a.cam2robot, random_rig(7)[("left", "right").index(name)].cam2robot)
        position = a.cam2robot[:3, 3]
        assert 0.7 <= np.hypot(*position[:2]) <= 1.4 and 0.2 <= position[2] <= 0.8
        assert (a.frame(1).mask == 255).sum() > 300  # the arm in view
    # a variant's parts differ from the plain arm's, and seeds differ from each other
    plain = ArmSurface(arm).moving(arm.reference_poses[1]).vertices
    for variant, seed in (("detailed", 0), ("random", 1), ("random", 2)):
        moved = ArmSurface(arm, arm_parts(arm, variant, seed)).moving(arm.reference_poses[1]).vertices
        assert moved.shape != plain.shape or np.abs(moved - plain).max() > 0.005
    assert not np.array_equal(ArmSurface(arm, arm_parts(arm, "random", 1)).parts[1].vertices,
                              ArmSurface(arm, arm_parts(arm, "random", 2)).parts[1].vertices)


def test_simulate_refuses_a_pose_out_of_the_limits_in_one_line(tmp_path):
    code, _, err = run_cli("simulate", "-o", tmp_path / "x", "--trajectory", "hold", "--pose", "90,140,10",
                           check=False)
    assert code == 1
    assert err.strip() == "o3dtrack: error: alpha1 = 140.00 deg is outside its range [-4.00, 135.60] deg"
    code, _, err = run_cli("simulate", "-o", tmp_path / "x", "--trajectory", "hold", "--pose", "90,40",
                           check=False)
    assert code == 2 and "expected 3 comma-separated numbers, got 2" in err


def test_info_describes_the_recording_and_a_missing_one_in_one_line(rig_runs, tmp_path):
    _, out, _ = run_cli("info", rig_runs / "test" / "left")
    rec = Recording(rig_runs / "test" / "left")
    assert f"{len(rec)} frames, 640x480, fx=384.0" in out and "camera pose: yes; masks: yes" in out
    code, _, err = run_cli("info", tmp_path / "nothing", check=False)
    assert code == 1 and "nothing: not found (expected a frame folder" in err.strip()


def test_calibrate_writes_the_calibration_and_its_background(rig_runs, left_model):
    calib_path, _ = left_model
    calib = Calibration.load(calib_path)
    assert calib.background_path().exists() and calib.intrinsic["width"] == 640
    rec = Recording(rig_runs / "hold" / "left")
    rotation, origin, _ = pose_error(calib.cam2robot, rec.cam2robot)
    assert rotation < 1.0 and origin < 0.005  # 6 frames a pose of the short run: looser than 30


@pytest.mark.slow
def test_calibrate_refines_over_the_training_run(rig_runs, left_model, tmp_path):
    calib_path, _ = left_model
    _, out, _ = run_cli("calibrate", rig_runs / "hold" / "left", "--background",
                        calib_path.with_name("left.background.npz"), "-o", tmp_path / "r.json",
                        "--frames", 6, "--refine", rig_runs / "train" / "left")
    refined = Calibration.load(tmp_path / "r.json")
    assert "refined over" in out and refined.details["refined"]["frames"] > 50
    assert refined.details["training_views"] > 0  # the run's frames joined the holds
    truth = Recording(rig_runs / "hold" / "left").cam2robot
    rotation, origin, _ = pose_error(refined.cam2robot, truth)
    # this run's 107 frames are too few for the refinement to beat the holds (about 0.1 deg and
    # 6 mm mean over the working space, against 2-4 mm from the holds), and too few to pin it:
    # distances that differ in the last bit move it by about 2 mm. tests/arm/test_shape.py and
    # `bench generalise` hold it to the truth on runs long enough
    assert rotation < 0.5 and workspace_error(refined.cam2robot, truth, load_arm()) < 0.011
    code, _, err = run_cli("calibrate", rig_runs / "hold" / "left", "-o", tmp_path / "n.json",
                           "--refine", rig_runs / "train" / "left", check=False)
    assert code == 2 and "refining needs the arm's mask: give --background too" in err


def test_calibrate_with_a_wrong_pose_is_one_line_and_writes_nothing(rig_runs, left_model, tmp_path):
    calib_path, _ = left_model
    code, _, err = run_cli("calibrate", rig_runs / "hold" / "left", "--pose", "90,10,100",
                           "--background", calib_path.with_name("left.background.npz"),
                           "-o", tmp_path / "x.json", "--frames", 8, check=False)
    assert code == 1
    assert err.strip().splitlines()[-1].startswith(
        "o3dtrack: error: the skeleton does not fit the cloud: residual")
    assert not (tmp_path / "x.json").exists()


def test_cloud_of_two_cameras_lies_on_one_arm(rig_runs, left_model, tmp_path):
    calib_path, _ = left_model
    # the right camera with its true pose (and the left camera's subtractor would not fit it)
    right = Recording(rig_runs / "test" / "right")
    Calibration("right", right.cam2robot, [[90, 60, 30]], 0.0, right.intrinsic).save(
        tmp_path / "right.json")
    _, out, _ = run_cli("cloud", rig_runs / "test" / "left", rig_runs / "test" / "right",
                        "--calib", calib_path, "--calib", tmp_path / "right.json", "--frame", 2,
                        "-o", tmp_path / "arm.ply")
    lines = out.splitlines()
    points = int(lines[0].split(":")[1].split()[0])
    assert 1000 < points < 15000 and "(no background model: all points)" in lines[1]
    assert (tmp_path / "arm.ply").stat().st_size > 10000
    # the left camera's arm points lie on the right camera's scene (it sees the arm too)
    assert float(lines[2].split("points")[1].split()[0]) < 10.0
    code, _, err = run_cli("cloud", rig_runs / "test" / "left", "--calib", calib_path, "--calib",
                           calib_path, check=False)
    assert code == 2 and "give one --calib per recording" in err


def test_train_track_evaluate_plot_chain(rig_runs, left_model, tmp_path):
    """Graph model directory, the track CSV, Table 3 metrics and plots, on the short rig runs."""
    calib, model = left_model
    assert {p.name for p in model.iterdir()} == {"manifest.json", "correction.npz", "kalman.json",
                                                 "shape.npz", "errors.npz", "held_out_errors.npz"}
    _, out, _ = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model", model,
                        "-o", tmp_path / "out.csv", "--json-lines", "--snapshots",
                        tmp_path / "snaps", "--every", 5)
    rows = [json.loads(line) for line in out.splitlines()]
    frame, _, angles, _, ok = read_track(tmp_path / "out.csv")
    assert len(rows) == len(frame) == 12 and ok.sum() >= 10
    assert sorted(p.name for p in (tmp_path / "snaps").iterdir()) == ["00000.png", "00005.png",
                                                                     "00010.png"]
    truth, _ = Recording(rig_runs / "test" / "left").state_at()
    _, out, _ = run_cli("evaluate", tmp_path / "out.csv", "--truth", rig_runs / "test" / "left")
    err_alpha = float(out.split("err_alpha")[1].split()[0])
    assert err_alpha == pytest.approx(np.abs(angles[ok] - truth[ok]).mean(), abs=0.01)
    # trained on a 40x-fast grid of 106 frames, tested on frames 10 s apart: a working chain,
    # not the accuracy the full runs measure
    assert err_alpha < 5.0
    pytest.importorskip("matplotlib")
    _, out, _ = run_cli("plot", tmp_path / "out.csv", "--truth", rig_runs / "test" / "left",
                        "-o", tmp_path / "plots")
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == ["angles.png",
                                                                      "positions.png",
                                                                      "tool_3d.png"]


def test_track_errors_are_one_line(rig_runs, left_model, tmp_path):
    calib, model = left_model
    code, _, err = run_cli("track", rig_runs / "test" / "left", "--calib", tmp_path / "none.json",
                           "--model", model, "-o", tmp_path / "o.csv", check=False)
    assert code == 1 and err.strip() == f"o3dtrack: error: {tmp_path / 'none.json'}: calibration " \
                                        "file not found"
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "manifest.json").write_text('{"kind": "forest"}')
    code, _, err = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model",
                           tmp_path / "m", "-o", tmp_path / "o.csv", check=False)
    assert code == 1 and "unknown model kind 'forest'" in err and len(err.splitlines()) == 1


def test_snapshot_draws_the_estimate(rig_runs, left_model, tmp_path):
    import cv2

    calib, model = left_model
    _, out, _ = run_cli("snapshot", rig_runs / "test" / "left", "--calib", calib, "--model", model,
                        "--frame", 5, "-o", tmp_path / "s.png", "--size", "320x240")
    image = cv2.imread(str(tmp_path / "s.png"))
    assert image.shape == (240, 320, 3) and "angles" in out
    red = (image[..., 2] > 150) & (image[..., 1] < 90)  # BGR: the skeleton
    assert red.sum() > 50


@pytest.mark.slow
def test_train_cnn_and_track_with_it(rig_runs, left_model, arm, tmp_path):
    """The CNN through the commands: a model directory (weights, manifest, Kalman), then track."""
    pytest.importorskip("torch")
    calib, _ = left_model
    model = tmp_path / "cnn"
    # a network shape that cannot be built is refused before any cloud is made
    code, _, err = run_cli("train", "cnn", "--train", rig_runs / "train" / "left", "--calib", calib,
                           "-o", model, "--patch", "8", "--channels", "8,8", check=False)
    assert code == 2 and "Expected 4 positive stage widths" in err and not model.exists()
    _, out, err = run_cli("train", "cnn", "--train", rig_runs / "train" / "left", "--calib", calib,
                          "-o", model, "--epochs", 2, "--batch-size", 8, "--max-minutes", 2)
    assert "best epoch" in out and "epoch 2:" in err
    assert {p.name for p in model.iterdir()} == {"manifest.json", "weights.safetensors", "kalman.json",
                                                 "errors.npz", "held_out_errors.npz"}
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["kind"] == "cnn" and len(manifest["history"]) == 2
    # the frames trained on are those the tracker accepts
    from o3dtrack.tracking.training import clouds_from_recording, training_frames
    from o3dtrack.vision.camera import Camera

    clouds, truth = clouds_from_recording(Recording(rig_runs / "train" / "left"),
                                          Camera.load(calib, arm))
    assert manifest["training"]["frames"] == len(training_frames(clouds, truth))
    run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model", model,
            "-o", tmp_path / "out.csv")
    _, _, _, _, ok = read_track(tmp_path / "out.csv")
    assert len(ok) == 12 and ok.sum() >= 10
    _, out, _ = run_cli("bench", "cnn", "--test", rig_runs / "test" / "left", "--calib", calib,
                        "--model", model, "--frames", 4)
    assert "sparse, native PyTorch layers" in out and "4 frames, one at a time" in out
    _, out, _ = run_cli("bench", "--test", rig_runs / "test" / "left", "--calib", calib,
                        "--model", left_model[1], "--model", model, "--frames", 5)
    table = {line.split()[0]: line.split()[1:] for line in out.splitlines() if line.strip()}
    assert "graph:" in out and "cnn:" in out and len(table["FPS"]) == 2
    assert all(float(v) > 0 for v in table["FPS"])
    reader = [line.split()[-2:] for line in out.splitlines() if "with a reader thread: FPS" in line]
    assert len(reader) == 1 and all(float(v) > 0 for v in reader[0])
    _, out, _ = run_cli("bench", "live", "--test", rig_runs / "test" / "left", "--calib", calib,
                        "--model", left_model[1], "--model", model, "--fps", 20, "--seconds", 1)
    rows = [line.split() for line in out.splitlines() if line.startswith(("graph:", "cnn:"))]
    # each model through the SDK pipeline's one-frame queue and a live source's
    assert sorted((r[0], r[2]) for r in rows) == [("cnn:", "1"), ("cnn:", "4"), ("graph:", "1"),
                                                  ("graph:", "4")]
    for _, _, _, offered, tracked, dropped, *_ in rows:
        assert int(offered) == 20 and int(tracked) + int(dropped) == 20 and int(tracked) > 0
    # a model directory with weights of another shape is refused in one line
    manifest["network"]["channels"] = [8, 8, 8, 8]
    (model / "manifest.json").write_text(json.dumps(manifest))
    code, _, err = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model", model,
                           "-o", tmp_path / "bad.csv", check=False)
    assert code == 1 and "do not match" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_bench_graph_prints_table_2_and_the_corrections(rig_runs, left_model):
    calib, _ = left_model
    _, out, _ = run_cli("bench", "graph", "--train", rig_runs / "train" / "left", "--test",
                        rig_runs / "test" / "left", "--calib", calib, "--sweep-frames", 10,
                        "--baseline", "paper")
    rows = [line.split() for line in out.splitlines() if line.strip()]
    sweep = [r for r in rows if len(r) == 8 and r[0] in ("20", "40", "60")]
    assert len(sweep) == 12 and all(float(r[-1]) < 20 for r in sweep if r[0] == "40")
    assert any(r[0] == "huber" for r in rows)
    # the paper's method beside this one, on the same clouds: both timed and scored
    ours = next(r for r in rows if r[:2] == ["o3dtrack", "(learned"])
    paper = next(r for r in rows if r[:2] == ["paper", "(KMeans"])
    assert float(ours[-7]) > 0 and float(paper[-7]) > 0  # ms per frame
    assert float(ours[-2]) < 5.0  # corrected MAE, degrees
    assert "speed-up" in out


def test_bench_background_scores_the_masks(rig_runs, left_model):
    calib, _ = left_model
    _, out, _ = run_cli("bench", "background", rig_runs / "train" / "left",
                        rig_runs / "test" / "left", "--calib", calib, "--every", 4)
    iou = {line.split("  ")[0]: float(line.split()[-4]) for line in out.splitlines()
           if line.startswith(("k-means", "OpenCV"))}
    trackers = iou["k-means, grey + depth + arm zone and reach, holes filled"]
    assert trackers > 0.8 and trackers > iou["k-means, grey + depth"]


def test_train_graph_with_the_arm_files_tubes(rig_runs, left_model, tmp_path):
    calib, _ = left_model
    run_cli("train", "graph", "--train", rig_runs / "train" / "left", "--calib", calib,
            "-o", tmp_path / "tubes", "--shape", "tubes")
    assert not (tmp_path / "tubes" / "shape.npz").exists()
    _, out, _ = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model",
                        tmp_path / "tubes", "-o", tmp_path / "t.csv")
    _, out, _ = run_cli("evaluate", tmp_path / "t.csv", "--truth", rig_runs / "test" / "left")
    assert float(out.split("err_alpha")[1].split()[0]) < 5.0


@pytest.mark.slow
def test_bench_generalise_runs_the_chain_on_another_arm(tmp_path):
    """One tuning pair (the detailed arm, the default rig) on runs far too short for accuracy:
    the chain and its table, with calibration errors against the true camera poses."""
    _, out, err = run_cli("bench", "generalise", "-o", tmp_path, "--tuning", "--pairs", 1,
                          "--grid-frames", 150, "--test-frames", 50, "--cnn-pairs", 0)
    row = next(line for line in out.splitlines() if line.startswith("detailed / default"))
    assert "2/2" in row
    rotation, workspace = (float(v) for v in row.split()[4:7:2])
    assert rotation < 2.0 and workspace < 10.0
    assert "graph: mean over 1 pairs" in out and "refined" in err
    assert "fused: mean over 1 pairs" in out and "fused left+right:" in err
