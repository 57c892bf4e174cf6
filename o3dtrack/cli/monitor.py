"""``o3dtrack monitor``."""

import json

import click

from o3dtrack.cli import status
from o3dtrack.cli.options import fault_deg_option, info, nats_option, thresholds_option
from o3dtrack.cli.track import (
    load_tracker,
    run_tracking,
    source_options,
    source_rate,
    summarise,
    view_target,
)

#: The exit status of ``--exit-on-alarm`` (the others: :mod:`o3dtrack.cli.status`).
ALARM_STATUS = status.ALARM


@click.command("monitor")
@source_options
@click.option("--robot", required=True,
              help="The robot's reported state: its robot_state.csv (on the frames' clock) or the "
                   "uArm's serial port, polled as the frames come; or 'virtual': the simulated "
                   "uArm going through --motion on its own, polled through the same serial code, "
                   "watched by SOURCEs sim:left and sim:right (the simulator's cameras, drawing it "
                   "at 6 FPS as its links really are).")
@click.option("--motion", type=click.Choice(["squares", "grid", "hold"]), default="squares",
              show_default=True,
              help="With --robot virtual: the motion of `simulate` the virtual arm goes through; "
                   "the run ends after it.")
@click.option("--fault", "faults", multiple=True, metavar="FAULT",
              help="With --robot virtual: collision@SECONDS (the links stop, the motors go on) or "
                   "slip:JOINT:DEG@SECONDS (JOINT's link falls DEG behind its motor: lost steps), "
                   "seconds after the motion starts. Repeat for several.")
@click.option("--smooth", type=click.Choice(["online", "none"]), default="online",
              show_default=True, help="Kalman filter of the estimates (no look-ahead).")
@thresholds_option
@nats_option
@fault_deg_option
@click.option("--factor", type=click.FloatRange(min=0, min_open=True), default=None,
              help="With --thresholds error or tail: the thresholds as this multiple of the "
                   "measure [default: 5 of the mean error, 1.5 of the tail].")
@click.option("--max-deg", type=click.FloatRange(min=0, min_open=True),
              help="A fixed alarm threshold on the largest joint difference, degrees (instead of "
                   "the sequential test) [default: derived from the model].")
@click.option("--max-mm", type=click.FloatRange(min=0, min_open=True),
              help="A fixed alarm threshold on the tool's distance, mm [default: derived from "
                   "the model].")
@click.option("--confirm", type=click.FloatRange(min=0), default=0.15, show_default=True,
              help="With fixed thresholds: seconds (and at least two frames) above a threshold "
                   "before the alarm.")
@click.option("--blind", type=click.FloatRange(min=0, min_open=True), default=1.0,
              show_default=True, help="Seconds without an estimate before a 'blind' event.")
@click.option("--exit-on-alarm", is_flag=True,
              help=f"Stop at the first 'diverged' alarm and exit with status {ALARM_STATUS} (the "
                   "rows so far are kept).")
def command(sources, calib, model, output, json_lines, max_frames, size, fps, queue, cnn_backend,
            rate, depth_topic, color_topic, view, arm, robot, motion, faults, smooth, thresholds, nats,
            fault_deg, factor, max_deg, max_mm, confirm, blind, exit_on_alarm):
    """Watch the arm in SOURCE (several: fused, as with `track`) against the state the robot
    reports.

    Each row of the output CSV (as `track` writes it) gets the robot's angles and the
    divergence of the estimate from them (the robot's angles put through the estimate's Kalman
    filter, so that the filter's lag where the arm starts or stops is not a divergence). Each
    frame's own estimate is judged against the robot's state: by default by a sequential test
    that weighs the difference against the error the model makes at that pose (learned on
    training frames it was not fitted on) and adds up the evidence of a slipped joint until it
    reaches --nats; with --max-deg/--max-mm, or --thresholds error or tail, by fixed
    thresholds held for --confirm seconds. An alarm sets the rows' status to 'diverged' (the
    estimate stays in its columns) and sends one JSON event line to stderr, and to stdout with
    --json-lines. 'blind' (no estimate for --blind seconds) and 'robot_silent' (no robot state
    near a frame) are events too; a frame without an estimate alone is not an alarm.
    """
    from contextlib import ExitStack

    from o3dtrack.cli.options import check_pairs
    from o3dtrack.tracking.monitor import Monitor, alarm_rule, open_robot

    check_pairs(sources, calib, "source")
    virtual = robot == "virtual"
    try:
        from o3dtrack.rig.live import Fault

        faults = [Fault.parse(f) for f in faults]
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--fault") from None
    if faults and not virtual:
        raise click.BadParameter("faults are put into the virtual arm only (--robot virtual)",
                                 param_hint="--fault")
    view = view_target(view)
    fps = source_rate(sources, fps)
    fitted, tracker = load_tracker(model, calib, arm, cnn_backend, smooth)
    thresholds = alarm_rule(fitted, arm, measure=thresholds, factor=factor, deg=max_deg,
                            mm=max_mm, confirm_s=confirm, blind_s=blind, nats=nats,
                            fault_deg=fault_deg)
    info(f"monitor: {thresholds.describe()}")

    def on_event(event):
        line = json.dumps(event)
        click.echo(line, err=True)
        if json_lines:
            click.echo(line)

    def stop(run):
        return exit_on_alarm and any(e["event"] == "diverged" for e in run.events[-1:])

    with ExitStack() as stack:
        if virtual:
            from o3dtrack.rig.live import virtual_rig

            robot, sources = virtual_rig(stack, sources, arm, motion=motion, faults=faults,
                                         log=info)
        watch = Monitor(arm, open_robot(robot, rate_hz=rate, stack=stack), thresholds)
        run = run_tracking(stack, sources, fitted, tracker, output, smooth=smooth,
                           json_lines=json_lines, max_frames=max_frames, size=size, fps=fps,
                           queue=queue, monitor=watch, on_event=on_event, stop=stop,
                           topics=(depth_topic, color_topic), view=view)
    summarise(run, output, err=json_lines, sources=sources)
    alarms = [e for e in run.events if e["event"] == "diverged"]
    click.echo(f"monitor: {len(alarms)} alarm(s), "
               f"{sum(e['event'] == 'blind' for e in run.events)} blind, "
               f"{sum(e['event'] == 'robot_silent' for e in run.events)} robot silent", err=True)
    if exit_on_alarm and alarms:
        raise SystemExit(ALARM_STATUS)
