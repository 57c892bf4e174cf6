"""``o3dtrack info``."""

from pathlib import Path

import click


@click.command("info")
@click.argument("recording", type=click.Path(path_type=Path))
def command(recording):
    """Summarise a recording folder: frames, camera, timestamps, robot log."""
    from o3dtrack.io.recording import Recording

    for line in Recording(recording).summary():
        click.echo(line)
