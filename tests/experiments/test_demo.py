"""The demo's chain on runs shorter than even --quick: every step runs, writes what it says, and
its figures are those of the simulated rig (the targets need the full runs)."""

import json

import numpy as np
import pytest

from o3dtrack.experiments.demo import (
    CALIBRATION_ORIGIN_TARGET_MM,
    CALIBRATION_ROTATION_TARGET_DEG,
    CAMERAS,
    MODELS,
    PLANS,
    QUICK_CALIBRATION_ORIGIN_MM,
    QUICK_CALIBRATION_ROTATION_DEG,
    QUICK_NOTE,
    QUICK_TRACKING_EXPECTATIONS,
    TRACKING_TARGETS,
    Demo,
    DemoPlan,
    verdicts,
)
from o3dtrack.io.output import read_track
from o3dtrack.io.recording import Recording
from o3dtrack.report.results import read_results, write_pages


@pytest.mark.slow
def test_the_demo_runs_through_and_reports(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("matplotlib")
    plan = DemoPlan(grid_speed=40.0, squares_speed=4.0, hold_fps=1.5, cnn_epochs=2,
                    cnn_minutes=0.5, cnn_every=1, minutes="1")
    lines = []
    report = Demo(tmp_path, quick=True, plan=plan, log=lines.append).run()
    assert (tmp_path / "report.txt").read_text().strip() == report.strip()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics) == {f"{m}/{c}/{s}" for m in MODELS for c in CAMERAS
                            for s in ("train", "test")}
    for cam in CAMERAS:
        test = Recording(tmp_path / "data" / "test" / cam)
        for model in MODELS:
            frame, stamps, _, _, ok = read_track(tmp_path / "tracks" / f"{model}-{cam}-test.csv")
            assert list(frame) == list(range(len(test))) and (stamps == test.timestamps).all()
            m = metrics[f"{model}/{cam}/test"]
            assert m["frames"] == len(test) and m["misses"] == int((~ok).sum())
        # 40x-fast runs and two epochs: a working chain, not the targets; a broken one (wrong
        # frame, wrong camera, untrained correction) is off by tens of degrees
        assert metrics[f"graph/{cam}/test"]["err_alpha_deg"] < 6.0  # a working chain: about 4
        assert metrics[f"cnn/{cam}/test"]["err_alpha_deg"] < 15.0  # two epochs: about 8
    calibration = report.split("Calibration (3 poses")[1].split("\n\n")[0].splitlines()[3:]
    for row in calibration:  # the hold run at 1.5 FPS: fewer frames a pose than a real run
        camera, _, rotation, origin, _ = row.split()
        assert float(rotation) < 1.5 and float(origin) < 6.0, row
    assert "Table 4" in report and "graph left err_alpha" in report
    # what the quick run can show comes before its checks, each of them saying its kind
    checks = report.split("Targets and quick expectations\n")[1].split("\n\n")[0].splitlines()
    assert checks[0] == QUICK_NOTE and len(checks) == 1 + 8 * len(CAMERAS)
    targets = next(t for t in read_results(tmp_path)["tables"] if t.name == "targets")
    assert targets.header[-1] == "verdict"
    for name, _, limit, verdict in targets.rows:
        kind = "target" if name.startswith(("arm mask", "graph")) else "quick expectation"
        assert limit.startswith(kind) and f"{name}: " in report, (name, limit)
        assert verdict in (("met", "NOT met") if kind == "target"
                           else ("as expected", "NOT as expected")), (name, verdict)
    assert len(list((tmp_path / "snapshots").glob("*.png"))) >= 8
    assert len(list((tmp_path / "plots").glob("*.png"))) == 12
    assert any(line.startswith("== train the CNN") for line in lines)
    # the results pages carry the run's own figures: the headline is metrics.json's test errors
    written = write_pages([read_results(tmp_path)], tmp_path / "pages")
    assert {p.name for p in written} >= {"index.md", "accuracy.md", "speed.md"}
    index = (tmp_path / "pages" / "index.md").read_text()
    for cam in CAMERAS:
        for model in MODELS:
            m = metrics[f"{model}/{cam}/test"]
            row = (f"| {model} | quick demo, test run, {cam} camera | {m['err_alpha_deg']:.2f} | "
                   f"{m['err_pos_mm']:.1f} |")
            assert row in index, (row, index)
    accuracy = (tmp_path / "pages" / "accuracy.md").read_text()
    assert "| measured by |" in accuracy and "## Table 3" in accuracy


def _measured(graph_deg, cnn_deg, rotation_deg):
    """Made-up test-run errors, arm masks and calibrations in the shape the demo measures them:
    the tool errors follow the joints' on the tool's 0.357 m lever."""
    def errors(deg):
        return {"err_alpha_deg": deg, "err_pos_mm": 357 * np.radians(deg)}

    tracking = {(model, cam): errors(deg) for model, deg in (("graph", graph_deg), ("cnn", cnn_deg))
                for cam in CAMERAS}
    masks = {cam: (0.91, 1.2) for cam in CAMERAS}
    calibrations = {cam: (rotation_deg, 2.0) for cam in CAMERAS}
    return tracking, masks, calibrations


def _by_name(rows):
    return {name: (limit, verdict) for name, _, limit, verdict in rows}


def test_a_working_quick_run_reads_as_expected():
    # what a working chain measures on the quick runs: a graph model within half a degree, a
    # CNN of a few epochs within a few, the three holds' calibration without refinement
    rows = _by_name(verdicts(*_measured(0.5, 3.5, 0.7), quick=True))
    assert len(rows) == 4 * len(CAMERAS) + 2 * len(CAMERAS) + 2 * len(CAMERAS)
    for name, (limit, verdict) in rows.items():
        if name.startswith(("arm mask", "graph")):  # what a quick run can meet: the targets
            assert limit.startswith("target") and verdict == "met", name
        else:
            assert limit.startswith("quick expectation") and verdict == "as expected", name


def test_a_broken_quick_run_does_not():
    # a model that did not learn (off by the run's spread) and a calibration 3 deg off
    rows = _by_name(verdicts(*_measured(20.0, 20.0, 3.0), quick=True))
    for cam in CAMERAS:
        assert rows[f"graph {cam} err_alpha"][1] == rows[f"graph {cam} err_pos"][1] == "NOT met"
        assert rows[f"cnn {cam} err_alpha"][1] == rows[f"cnn {cam} err_pos"][1] \
            == "NOT as expected"
        assert rows[f"calibration {cam} rotation"][1] == "NOT as expected"
        assert rows[f"calibration {cam} origin"][1] == "as expected"  # only its rotation is off
    # a CNN that learned a little reads as expected while a graph model a degree off does not
    rows = _by_name(verdicts(*_measured(2.0, 4.0, 0.3), quick=True))
    assert rows["graph left err_alpha"] == ("target <= 1 deg", "NOT met")
    assert rows["cnn left err_alpha"] == ("quick expectation <= 10 deg", "as expected")


def test_the_full_plan_holds_the_full_targets():
    assert PLANS["full"].refine and not PLANS["quick"].refine  # hence its own calibration bound
    for model, loose in QUICK_TRACKING_EXPECTATIONS.items():  # the quick bounds only loosen
        for key, limit in TRACKING_TARGETS[model].items():
            assert loose[key] > limit
    assert QUICK_CALIBRATION_ROTATION_DEG > CALIBRATION_ROTATION_TARGET_DEG
    assert QUICK_CALIBRATION_ORIGIN_MM > CALIBRATION_ORIGIN_TARGET_MM
    # what reads as expected for a quick run misses the full targets
    rows = _by_name(verdicts(*_measured(0.5, 3.5, 0.7), quick=False))
    assert all(limit.startswith("target") for limit, _ in rows.values())
    assert rows["graph left err_alpha"] == ("target <= 1 deg", "met")
    assert rows["cnn right err_alpha"] == ("target <= 1.5 deg", "NOT met")
    assert rows["calibration left rotation"] == ("target <= 0.5 deg", "NOT met")
    assert rows["arm mask left IoU"] == ("target >= 0.9", "met")
    # and the full demo's own figures meet them
    rows = _by_name(verdicts(*_measured(0.2, 0.36, 0.03), quick=False))
    assert {verdict for _, verdict in rows.values()} == {"met"}
