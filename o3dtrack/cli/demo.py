"""``o3dtrack demo``."""

from pathlib import Path

import click

from o3dtrack.cli.options import bar, info, output_option


class _Bars:
    """One progress bar at a time on stderr, for the demo's steps."""

    def __init__(self):
        self._bar = None

    def new(self, desc, total):
        self.close()
        self._bar = progress_bar = bar(desc, total, unit="epoch" if "epoch" in desc else "frame",
                                       leave=False)

        def update(done, *_):
            progress_bar.update(min(done, total) - progress_bar.n)
        return update

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None


@click.command("demo")
@output_option(folder=True, default=Path("demo_out"), help="Folder for everything it makes.")
@click.option("--quick", is_flag=True, help="Short runs and a short training: a first look in minutes.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seeds the simulated runs' noise and the CNN's training.")
def command(output, quick, seed):
    """The paper's experiment on simulated data, start to end, nothing to download.

    Simulates the training (grid), test (squares) and calibration runs for two cameras, fits the
    background subtractors, calibrates each camera, trains the graph models and the CNN, tracks
    the runs with both and smooths them, prints Table 3 and Table 4, and writes CSVs, plots,
    snapshots, report.txt and results.json (for `o3dtrack bench report`) into OUTPUT. Simulated
    runs already in OUTPUT are reused.
    """
    import torch  # noqa: F401  (the CNN needs it: fail now, not after the first steps)

    from o3dtrack.experiments.demo import PLANS, Demo

    plan = PLANS["quick" if quick else "full"]
    click.echo(f"o3dtrack demo{' --quick' if quick else ''}: about {plan.minutes} minutes on a "
               f"2-core machine; writing into {output}/")
    bars = _Bars()
    try:
        command = f"o3dtrack demo{' --quick' if quick else ''}{f' --seed {seed}' if seed else ''}"
        report = Demo(output, quick=quick, seed=seed, log=info, progress=bars.new,
                      command=command).run()
    finally:
        bars.close()
    click.echo("\n" + report)
    click.echo(f"\nwrote {output}/report.txt, results.json, tracks/, plots/, snapshots/, models/, "
               "calib/")
