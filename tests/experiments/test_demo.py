"""The demo's chain on runs shorter than even --quick: every step runs, writes what it says, and
its figures are those of the simulated rig (the targets need the full runs)."""

import json

import pytest

from o3dtrack.experiments.demo import CAMERAS, MODELS, Demo, DemoPlan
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
