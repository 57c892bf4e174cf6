"""The live 3D view: a tracking run's .rrd read back holds what the run wrote to its CSV."""

import csv
import json
import sys

import numpy as np
import pytest

from conftest import run_cli

#: The CSV holds degrees to 3 decimals: a logged angle rounds to it.
CSV_DEG = 0.0005 + 1e-9


def _entities(path):
    """Each entity's record batches of an .rrd, by entity path."""
    rr = pytest.importorskip("rerun")
    found = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        found.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return found


def _column(batches, name):
    """(frame, value) of every row of the entity's component ``name``."""
    rows = []
    for batch in batches:
        rows += zip(batch.column("frame").to_pylist(), batch.column(name).to_pylist())
    return rows


def test_a_tracking_run_s_rrd_holds_its_clouds_skeletons_and_the_csv_s_angles(rig_runs,
                                                                               left_model,
                                                                               tmp_path):
    pytest.importorskip("rerun")
    calib, model = left_model
    folder = rig_runs / "test" / "left"
    out, rrd = tmp_path / "run.csv", tmp_path / "view" / "run.rrd"
    # online: the view shows the estimates as they come, the CSV the same ones
    run_cli("track", folder, "--calib", calib, "--model", model, "-o", out, "--smooth", "online",
            "--max-frames", "4", "--view", rrd)
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    entities = _entities(rrd)
    for name in ("/world/cloud", "/world/skeleton", "/status", "/angles/alpha0",
                 "/angles/alpha1", "/angles/alpha2"):
        assert name in entities, f"{name} not in {sorted(entities)}"
    ok = {int(r["frame"]): r for r in rows if r["status"] == "ok"}
    assert ok, "no frame tracked"
    for k in range(3):
        logged = {frame: value[0] for frame, value in
                  _column(entities[f"/angles/alpha{k}"], "Scalars:scalars")}
        assert sorted(logged) == sorted(ok)
        for frame, row in ok.items():
            assert logged[frame] == pytest.approx(float(row[f"alpha{k}_deg"]), abs=CSV_DEG)
    statuses = {frame: text[0] for frame, text in _column(entities["/status"], "TextLog:text")}
    assert sorted(statuses) == sorted(int(r["frame"]) for r in rows)
    assert all(statuses[int(r["frame"])].split(",")[0] == r["status"] for r in rows)
    clouds = _column(entities["/world/cloud"], "Points3D:positions")
    assert {frame for frame, points in clouds if points} >= set(ok)
    for points in (np.asarray(p) for _, p in clouds if p):
        assert points.shape[0] > 0 and points.shape[1] == 3
        # the arm stands on the table, in reach of its base (robot frame, metres)
        assert np.all(np.linalg.norm(points[:, :2], axis=1) < 0.5)
    # the skeleton ends at the tool, where the CSV puts it (mm to 3 decimals)
    skeletons = {frame: strips for frame, strips in
                 _column(entities["/world/skeleton"], "LineStrips3D:strips") if strips}
    assert sorted(skeletons) == sorted(ok)
    for frame, strips in skeletons.items():
        assert np.asarray(strips[0]).shape == (6, 3)
        expected = [float(ok[frame][c]) / 1000 for c in ("x_mm", "y_mm", "z_mm")]
        assert strips[0][-1] == pytest.approx(expected, abs=0.0005e-3 + 1e-7)


def test_a_view_that_is_neither_spawn_nor_an_rrd_is_refused(rig_runs, left_model, tmp_path):
    calib, model = left_model
    code, _, err = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model",
                           model, "-o", tmp_path / "run.csv", "--view", tmp_path / "run.txt",
                           check=False)
    assert code == 2 and "--view" in err and not (tmp_path / "run.csv").exists()


def test_without_rerun_the_view_says_which_extra_to_install(rig_runs, left_model, tmp_path,
                                                            monkeypatch):
    calib, model = left_model
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun fails, as where it is missing
    code, _, err = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model",
                           model, "-o", tmp_path / "run.csv", "--max-frames", "1", "--view",
                           tmp_path / "run.rrd", check=False)
    assert code == 1
    assert err.strip().splitlines()[-1] == ("o3dtrack: error: the live view needs rerun-sdk: pip "
                                            "install 'o3dtrack[view]'")


def test_monitor_s_alarm_is_in_the_view_at_its_frame(rig_runs, left_model, tmp_path):
    from o3dtrack.experiments.faults import lost_steps
    from o3dtrack.io.recording import Recording
    from o3dtrack.tracking.monitor import RobotLog

    pytest.importorskip("rerun")
    calib, model = left_model
    test = rig_runs / "test" / "left"
    # the robot reports R 40 degrees off from the 6th frame on: the arm slipped
    timestamps = Recording(test).timestamps
    log = RobotLog.from_csv(test / "robot_state.csv")
    slipped = lost_steps(log, 2, 40.0, timestamps[5] - 1.0)
    robot, rrd = tmp_path / "slipped.csv", tmp_path / "mon.rrd"
    np.savetxt(robot, np.column_stack([slipped.times, slipped.angles]), delimiter=",",
               header="timestamp_s,alpha0_deg,alpha1_deg,alpha2_deg", comments="", fmt="%.6f")
    code, _, err = run_cli("monitor", test, "--calib", calib, "--model", model, "-o",
                           tmp_path / "mon.csv", "--robot", robot, "--smooth", "none",
                           "--max-deg", "20", "--max-mm", "150", "--confirm", "0",
                           "--exit-on-alarm", "--view", rrd, check=False)
    assert code == 3, err
    events = [json.loads(line) for line in err.splitlines() if line.startswith('{"event"')]
    alarms = [(frame, json.loads(text[0])) for frame, text in
              _column(_entities(rrd)["/alarms"], "TextLog:text")]
    assert alarms == [(e["frame"], e) for e in events] and alarms[-1][1]["event"] == "diverged"
