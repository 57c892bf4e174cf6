"""The results pages: written from what a measuring run left in results.json, each headed by the
command, commit, date and machine that measured it, and the README's headline table between its
markers."""

import os
import subprocess
from datetime import datetime, timezone
from pathlib import Path

import pytest

from o3dtrack.report.results import (
    HEADLINE_END,
    HEADLINE_START,
    read_results,
    update_readme,
    write_pages,
    write_results,
)
from o3dtrack.report.tables import Table

from conftest import run_cli

REPO = Path(__file__).resolve().parents[2]


def _demo_tables(err_alpha):
    return [Table("table3", "Table 3: errors", ["camera", "model", "err_alpha"],
                  [["left", "graph", f"{err_alpha:.2f}"]], "the demo's runs"),
            Table("calibration", "Calibration", ["camera", "rotation err deg"], [["left", "0.12"]]),
            Table("table4", "Table 4", ["stage", "graph"], [["total", "6.80"]]),
            Table("headline", "Headline", ["model", "on", "err_alpha (deg)", "err_pos (mm)"],
                  [["graph", "full demo, test run, left camera", f"{err_alpha:.2f}", "1.1"]])]


def test_a_results_file_keeps_its_tables_and_where_they_were_measured(tmp_path):
    write_results(tmp_path, "demo", _demo_tables(0.25), command="o3dtrack demo", plan="full")
    data = read_results(tmp_path)
    assert data["kind"] == "demo" and data["plan"] == "full"
    assert [t.name for t in data["tables"]] == ["table3", "calibration", "table4", "headline"]
    assert data["tables"][0].rows == [["left", "graph", "0.25"]]
    p = data["provenance"]
    assert p["command"] == "o3dtrack demo"
    assert p["cores"] == len(os.sched_getaffinity(0)) and p["cpu"]
    measured = datetime.fromisoformat(p["date"])
    assert abs((datetime.now(timezone.utc) - measured).total_seconds()) < 120
    head = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], cwd=REPO,
                          capture_output=True, text=True)
    if head.returncode == 0:  # a source checkout: the commit the code runs from
        assert p["commit"].split("+")[0] == head.stdout.strip()


def test_pages_are_written_for_the_runs_given_and_headed_by_their_measurement(tmp_path):
    demo, gen, out = tmp_path / "demo", tmp_path / "gen", tmp_path / "results"
    demo.mkdir(), gen.mkdir()
    write_results(demo, "demo", _demo_tables(0.25), command="o3dtrack demo")
    (out).mkdir()
    (out / "held-out.md").write_text("kept\n")
    written = {p.name for p in write_pages([read_results(demo)], out)}
    assert written == {"accuracy.md", "calibration.md", "speed.md", "index.md"}
    assert (out / "held-out.md").read_text() == "kept\n"  # no generalise run given: left as it is
    accuracy = (out / "accuracy.md").read_text()
    assert accuracy.startswith("# Accuracy\n")
    for field in ("`o3dtrack demo`", "commit", "date (UTC)", "cores"):
        assert field in accuracy
    assert "| left | graph | 0.25 |" in accuracy and "the demo's runs" in accuracy
    assert "Table 4" not in accuracy and "| total | 6.80 |" in (out / "speed.md").read_text()

    write_results(gen, "generalise", [
        Table("generalise", "Generalisation", ["arm / rig", "graph (deg / mm)"],
              [["detailed / random-201", "0.61 / 3.2"]]),
        Table("headline", "Headline", ["model", "on", "err_alpha (deg)", "err_pos (mm)"],
              [["graph", "held-out arms and rigs, mean of 1 pairs", "0.61", "3.2"]])],
        command="o3dtrack bench generalise gen")
    write_pages([read_results(demo), read_results(gen)], out)
    assert "| detailed / random-201 | 0.61 / 3.2 |" in (out / "held-out.md").read_text()
    index = (out / "index.md").read_text()
    assert "| graph | full demo, test run, left camera | 0.25 | 1.1 |" in index
    assert "| graph | held-out arms and rigs, mean of 1 pairs | 0.61 | 3.2 |" in index
    assert "[Held-out arms and rigs](held-out.md)" in index


def test_the_readme_gets_the_headline_between_its_markers_and_nothing_else_changes(tmp_path):
    demo = tmp_path / "demo"
    demo.mkdir()
    write_results(demo, "demo", _demo_tables(0.25))
    readme = tmp_path / "README.md"
    before, after = "# tool\n\nintro\n", "\nmore text\n"
    readme.write_text(f"{before}{HEADLINE_START}\nold table\n{HEADLINE_END}{after}")
    assert update_readme(readme, [read_results(demo)])
    text = readme.read_text()
    assert text.startswith(before + HEADLINE_START + "\n| model | on |") and text.endswith(after)
    assert "old table" not in text and "| graph | full demo, test run, left camera | 0.25 |" in text
    write_results(demo, "demo", _demo_tables(0.31))
    assert update_readme(readme, [read_results(demo)])
    assert "0.31" in readme.read_text() and "0.25" not in readme.read_text()
    plain = tmp_path / "PLAIN.md"
    plain.write_text("no markers\n")
    assert not update_readme(plain, [read_results(demo)])
    assert plain.read_text() == "no markers\n"


def test_bench_report_of_a_folder_without_results_is_one_line(tmp_path):
    code, _, err = run_cli("bench", "report", tmp_path, "-o", tmp_path / "pages", check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "results.json: not found" in err and "o3dtrack demo" in err


@pytest.mark.parametrize("content", ["{", '{"kind": "demo"}', '{"tables": []}'])
def test_a_damaged_results_file_is_one_line(tmp_path, content):
    (tmp_path / "results.json").write_text(content)
    code, _, err = run_cli("bench", "report", tmp_path, "-o", tmp_path / "pages", check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "not a results file" in err


def test_the_held_out_page_shows_each_generalise_run_under_its_own_header(tmp_path):
    sources = []
    for which, cell in (("held-out", "0.61 / 3.2"), ("reference", "0.22 / 1.3")):
        folder = tmp_path / which
        folder.mkdir()
        write_results(folder, "generalise", [
            Table("generalise", f"Generalisation: {which}", ["arm / rig", "graph (deg / mm)"],
                  [[which, cell]])], command=f"o3dtrack bench generalise {which}")
        sources.append(read_results(folder))
    write_pages(sources, tmp_path / "results")
    page = (tmp_path / "results" / "held-out.md").read_text()
    first, second = page.index("`o3dtrack bench generalise held-out`"), \
        page.index("`o3dtrack bench generalise reference`")
    assert first < page.index("| held-out | 0.61 / 3.2 |") < second < page.index(
        "| reference | 0.22 / 1.3 |")


def test_the_monitor_page_comes_from_bench_alarms_and_the_index_links_it(tmp_path):
    alarms, demo, out = tmp_path / "alarms", tmp_path / "demo", tmp_path / "results"
    alarms.mkdir(), demo.mkdir()
    write_results(alarms, "alarms", [
        Table("alarms", "False alarms and detection delays", ["setup", "false alarms / h"],
              [["one camera", "0.00 (0)"]], "1.02 hours of clean simulated motion"),
        Table("curve", "False alarms against delay", ["setup", "nats"], [["one camera", "12"]])],
        command="o3dtrack bench alarms runs/alarms", chosen_nats=12.0)
    write_results(demo, "demo", _demo_tables(0.25), command="o3dtrack demo")
    written = {p.name for p in write_pages([read_results(alarms), read_results(demo)], out)}
    assert "monitor.md" in written
    page = (out / "monitor.md").read_text()
    assert "`o3dtrack bench alarms runs/alarms`" in page and "| one camera | 0.00 (0) |" in page
    assert page.index("## False alarms and detection delays") < page.index("## False alarms against")
    assert "(monitor.md)" in (out / "index.md").read_text()
