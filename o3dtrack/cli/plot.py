"""``o3dtrack plot``."""

from pathlib import Path

import click

from o3dtrack.cli.options import arm_option, output_option


@click.command("plot")
@click.argument("track_csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--truth", type=click.Path(path_type=Path),
              help="The recording tracked, with robot_state.csv, to plot against.")
@output_option(folder=True, help="Folder for the PNGs.")
@click.option("--title", default="", help="Title prefix of the plots.")
@arm_option
def command(track_csv, truth, output, title, arm):
    """Plot TRACK_CSV (what `track` wrote): angles and tool positions against time, and the 3D
    tool trajectory (Fig. 9-16)."""
    from o3dtrack.report.plots import plot_track

    for path in plot_track(track_csv, output, arm, truth=truth, title=title):
        click.echo(f"wrote {path}")
