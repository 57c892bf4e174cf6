"""``o3dtrack evaluate``."""

from pathlib import Path

import click

from o3dtrack.cli.options import arm_option


@click.command("evaluate")
@click.argument("track_csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--truth", required=True, type=click.Path(path_type=Path),
              help="The recording tracked, with robot_state.csv.")
@arm_option
@click.option("--json", "as_json", is_flag=True,
              help="Print the metrics as one JSON object: frames, misses, mae_alpha0_deg .. "
                   "mae_alpha2_deg, mae_x_mm .. mae_z_mm, err_alpha_deg, err_pos_mm (null where "
                   "no frame was scored), log_gaps, log_outside.")
def command(track_csv, truth, arm, as_json):
    """Compare the tracker CSV TRACK_CSV with the robot log: the paper's Table 3 metrics."""
    from o3dtrack.io.describe import json_text
    from o3dtrack.report.metrics import evaluate_track

    m = evaluate_track(track_csv, truth, arm)
    log = truth / "robot_state.csv"
    if m["log_gaps"]:
        click.echo(f"{log}: {m['log_gaps']} frames fall in gaps of the log; not scored (counted "
                   "as misses)", err=True)
    if m["log_outside"]:
        click.echo(f"{log}: {m['log_outside']} frames' states lie outside the arm's joint limits; "
                   "not scored (counted as misses)", err=True)
    if as_json:
        click.echo(json_text({"track": str(track_csv), "truth": str(truth), **m}))
        return
    click.echo(f"{'frames':<16}{m['frames']:>10}   misses (status not ok) {m['misses']}")
    for j in range(3):
        click.echo(f"{f'MAE alpha{j}':<16}{m[f'mae_alpha{j}_deg']:>10.2f} deg")
    for axis in "xyz":
        click.echo(f"{f'MAE {axis}':<16}{m[f'mae_{axis}_mm']:>10.2f} mm")
    click.echo(f"{'err_alpha':<16}{m['err_alpha_deg']:>10.2f} deg")
    click.echo(f"{'err_pos':<16}{m['err_pos_mm']:>10.2f} mm")
