"""The results pages: what ``o3dtrack demo`` and ``o3dtrack bench generalise`` measured, written
as Markdown by ``o3dtrack bench report``, each page headed by where it was measured.

A measuring command leaves ``results.json`` in its output folder: its kind, its
:func:`~o3dtrack.report.provenance.provenance` and its tables (:class:`~o3dtrack.report.tables.Table`).
:func:`write_pages` turns one or more of these into the pages of ``docs/results/``:

- ``accuracy.md``: Table 3 on the demo's runs, the arm pointing at a camera, Kalman smoothing,
  and the demo's targets;
- ``calibration.md``: each camera's calibration against the true pose, and the arm mask;
- ``held-out.md``: the chain on arms and rigs nothing was tuned on (``bench generalise``);
- ``monitor.md``: the safety monitor's false alarms and detection delays (``bench alarms``);
- ``speed.md``: Table 4, ms per stage on one thread;
- ``index.md``: the headline table, which :func:`update_readme` also puts in the README.
"""

from __future__ import annotations

import json
from pathlib import Path

from o3dtrack.errors import RecordingError
from o3dtrack.report.provenance import provenance
from o3dtrack.report.tables import Table, markdown_table

RESULTS = "results.json"
#: Markers around the README's headline table, which :func:`update_readme` rewrites.
HEADLINE_START, HEADLINE_END = "<!-- results:headline:start -->", "<!-- results:headline:end -->"
#: Each page: its title, what it says, the kind of results it comes from and its tables.
PAGES = {
    "accuracy": ("Accuracy", "The paper's Table 3 on the demo's simulated runs: each joint's mean "
                 "absolute error and the tool's, after Kalman smoothing, with the frames where the "
                 "arm points straight at a camera apart.", "demo",
                 ("table3", "pointing", "kalman", "targets")),
    "calibration": ("Calibration", "Each camera's calibration into the robot frame against the "
                    "simulator's true camera pose, and the arm mask against its true masks.",
                    "demo", ("calibration", "background")),
    "held-out": ("Held-out arms and rigs", "The whole chain (simulate, calibrate and refine, "
                 "train, track, score) on arm variants and camera rigs that no method was tuned "
                 "on, beside our own default arm and rig.", "generalise", ("generalise",)),
    "monitor": ("Safety monitor", "The monitor's false alarms per hour over an hour of clean "
                "simulated motion, and its delay to each kind of fault, with one camera and with "
                "two fused, at each sensitivity of its sequential test.", "alarms",
                ("alarms", "curve")),
    "speed": ("Speed", "The paper's Table 4: mean milliseconds per frame of each stage on one "
              "thread, and what a reader thread gives on top.", "demo", ("table4",)),
}


def write_results(folder, kind, tables, *, command=None, **fields):
    """Write ``folder/results.json``: the ``tables`` a ``kind`` of run ('demo', 'generalise'
    or 'alarms') measured, with where it was measured; ``fields`` are kept beside them.
    Returns the path."""
    path = Path(folder) / RESULTS
    data = {"kind": kind, "provenance": provenance(command), **fields,
            "tables": [t.to_dict() for t in tables]}
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def read_results(folder):
    """The ``results.json`` of a folder (or the file itself), as written by :func:`write_results`."""
    path = Path(folder)
    path = path / RESULTS if path.is_dir() else path
    try:
        data = json.loads(path.read_text())
        data["tables"] = [Table.from_dict(t) for t in data["tables"]]
        missing = [k for k in ("kind", "provenance") if k not in data]
        if missing:
            raise KeyError(", ".join(missing))
    except FileNotFoundError:
        raise RecordingError(f"{path}: not found; run `o3dtrack demo`, `o3dtrack bench "
                             "generalise` or `o3dtrack bench alarms` into that folder first") \
            from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RecordingError(f"{path}: not a results file ({type(exc).__name__}: {exc})") from None
    return data


def header(source):
    """A page's header: where its figures were measured."""
    p = source["provenance"]
    rows = [["measured by", f"`{p['command']}`"],
            ["commit", f"`{p['commit']}`" if p.get("commit") else "not a git checkout"],
            ["o3dtrack", p.get("version", "?")], ["date (UTC)", p["date"]],
            ["machine", f"{p['cores']} cores, {p['cpu']}; Python {p['python']}, "
                        f"{p['platform']}"]]
    return markdown_table(["", ""], rows)


def _section(table):
    parts = [f"## {table.title}", "", table.markdown()]
    if table.note:
        parts += ["", table.note]
    return "\n".join(parts)


def page(name, sources):
    """The Markdown of results page ``name`` from the results files' data of its kind: each
    run's tables under its own header (one run for the demo's pages; the held-out pairs and
    the reference pair of ``bench generalise`` side by side)."""
    title, intro, _, wanted = PAGES[name]
    parts = [f"# {title}", "", "<!-- written by `o3dtrack bench report`: edit the command, not "
             "this page -->", "", intro]
    for source in sources:
        tables = {t.name: t for t in source["tables"]}
        parts += ["", header(source), ""]
        parts += ["\n\n".join(_section(tables[n]) for n in wanted if n in tables)]
    return "\n".join(parts).rstrip() + "\n"


def headline(sources):
    """The headline table (Markdown): the test run's errors of each model and camera in the
    demo, and each model's mean over the held-out pairs, from the results given."""
    rows = []
    for source in sources:
        for table in source["tables"]:
            if table.name == "headline":
                rows += table.rows
    if not rows:
        return None
    return markdown_table(["model", "on", "err_alpha (deg)", "err_pos (mm)"], rows)


def write_pages(sources, out):
    """Write the results pages of ``sources`` (results files' data) into the folder ``out``;
    a page whose kind of run is not among them is left as it is. Returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    by_kind = {}
    for source in sources:
        by_kind.setdefault(source["kind"], []).append(source)
    for name, (_, _, kind, _) in PAGES.items():
        if kind in by_kind:
            path = out / f"{name}.md"
            path.write_text(page(name, by_kind[kind]))
            written.append(path)
    table = headline(sources)
    if table is not None:
        lines = ["# Results", "", "<!-- written by `o3dtrack bench report`: edit the command, not "
                 "this page -->", "", "The headline, from the pages below; each page says which "
                 "command measured it, on which commit and machine.", "", table, ""]
        lines += [f"- [{PAGES[n][0]}]({n}.md): {PAGES[n][1]}" for n in PAGES
                  if (out / f"{n}.md").exists()]
        path = out / "index.md"
        path.write_text("\n".join(lines) + "\n")
        written.append(path)
    return written


def update_readme(readme, sources):
    """Put the headline table of ``sources`` between the README's headline markers. Returns
    False where the README has no markers (nothing is changed)."""
    readme = Path(readme)
    text = readme.read_text()
    table = headline(sources)
    if table is None or HEADLINE_START not in text or HEADLINE_END not in text:
        return False
    before, rest = text.split(HEADLINE_START, 1)
    _, after = rest.split(HEADLINE_END, 1)
    readme.write_text(f"{before}{HEADLINE_START}\n{table}\n{HEADLINE_END}{after}")
    return True
