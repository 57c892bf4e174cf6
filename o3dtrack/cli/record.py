"""``o3dtrack record`` and ``o3dtrack virtual-arm``."""

import click

from o3dtrack.cli import status
from o3dtrack.cli.options import (
    arm_option,
    bar,
    camera_rate,
    info,
    output_option,
    pose_option,
)


@click.command("record")
@output_option(folder=True, positional=True,
               help="Folder to record into: a recording folder per camera in it.")
@click.option("--camera", "cameras", multiple=True, required=True,
              help="realsense[:SERIAL]; FILE.db3 (a recording played back through the RealSense "
                   "SDK as a live camera); or sim:left|sim:right (a camera of the simulator's rig "
                   "drawing the virtual arm). Repeat for several; each records into OUTPUT/<name>.")
@click.option("--name", "names", multiple=True,
              help="A folder name for each --camera, in order [default: the camera's serial "
                   "number, the .db3's name, or the simulated camera's].")
@click.option("--robot", required=True,
              help="The uArm's serial port (/dev/ttyACM0), or 'virtual': the simulated uArm on a "
                   "pseudo-terminal, driven through the same serial code.")
@click.option("--trajectory", "kind", type=click.Choice(["grid", "squares", "hold", "free"]),
              default="grid", show_default=True,
              help="The motions of `simulate` (grid: training, squares: test, hold: calibration), "
                   "or free: the motors released, the arm moved by hand, only logged.")
@pose_option("B,L,R in degrees for --trajectory hold; repeat for several poses "
             "[default: the arm's calibration poses].")
@click.option("--hold-seconds", type=click.FloatRange(min=0), default=5.0, show_default=True,
              help="How long --trajectory hold stays in each pose.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True),
              help="Stop after this many seconds (the motion's start; with free, how long to "
                   "record) [default: the whole motion; free: until Ctrl-C].")
@click.option("--fps", type=click.FloatRange(min=1, max=90), default=6.0, show_default=True,
              help="Camera frame rate (a RealSense camera's: a whole number its mode offers).")
@click.option("--rate", type=click.FloatRange(min=5), default=25.0, show_default=True,
              help="Robot state polls per second (robot_state.csv).")
@click.option("--speed", type=click.FloatRange(min=1, max=200), default=60.0, show_default=True,
              help="The tool's speed between targets, mm/s.")
@arm_option
def command(output, cameras, names, robot, kind, poses, hold_seconds, duration, fps, rate, speed,
            arm):
    """Record a run: frames from each camera and the robot's state, on one clock.

    Drives the arm through the motion (each target checked against the arm's limits first),
    polls its state into every recording's robot_state.csv and writes frames as they come:
    Ctrl-C stops the arm, then the recording, and keeps everything written.
    """
    from o3dtrack.rig.record import record_run

    if names and len(names) != len(cameras):
        raise click.BadParameter(f"give one --name per --camera ({len(cameras)} cameras, "
                                 f"{len(names)} names)", param_hint="--name")
    if any(c.startswith("realsense") for c in cameras):
        camera_rate(fps)

    bars = []  # made at the first target, so that a run refused up front prints no bar

    def progress(done, total, state, report):
        if not bars:
            bars.append(bar(f"record {kind}", total, unit="target"))
        b = bars[0]
        if total is not None:
            b.update(done - b.n)
        frames = ", ".join(f"{name} {s.frames} ({s.dropped} dropped)"
                           for name, s in report.cameras.items())
        pose = "" if state is None else " | B {:.1f} L {:.1f} R {:.1f}".format(*state)
        b.set_postfix_str(f"{frames}{pose}")

    try:
        report = record_run(output, cameras, robot, arm, kind, names=names or None,
                            poses_deg=list(poses) or None,
                            hold_s=hold_seconds, duration=duration, fps=fps, rate_hz=rate,
                            speed_mm_s=speed, progress=progress)
    finally:
        for b in bars:
            b.close()
    seconds = max(report.seconds, 1e-9)
    for name, s in report.cameras.items():
        click.echo(f"{output / name}: {s.frames} frames in {report.seconds:.1f} s "
                   f"({s.frames / seconds:.1f} FPS), {s.dropped} dropped")
    if report.round_trip_ms is not None:
        click.echo(f"robot: {report.robot_samples} states logged ({report.robot_samples / seconds:.1f}"
                   f"/s), round trip {report.round_trip_ms[0]:.1f} ms median, "
                   f"{report.round_trip_ms[1]:.1f} ms 95th percentile")
    if report.log_error_deg is not None:
        click.echo("robot log at the frame times against the virtual arm's true state: "
                   "{:.3f} deg median, {:.3f} deg 99th percentile, {:.3f} deg worst".format(
                       *report.log_error_deg))
    if report.ended is not None:
        click.echo(f"o3dtrack: record stopped: {report.ended}; what was recorded is kept",
                   err=True)
        raise SystemExit({"interrupted": status.INTERRUPTED,
                          "terminated": status.TERMINATED}.get(report.ended, status.BAD_INPUT))


@click.command("virtual-arm")
@click.option("--backlash", type=click.FloatRange(min=0), default=0.2, show_default=True,
              help="Gearing backlash, degrees (the links lag the motors by half of it).")
@click.option("--noise", type=click.FloatRange(min=0), default=0.02, show_default=True,
              help="Noise of the reported angles, degrees RMS.")
@arm_option
def virtual_arm(backlash, noise, arm):
    """A simulated uArm on a pseudo-terminal, until Ctrl-C: open the path it prints as the
    robot's serial port (--robot PATH). It speaks P2200, G2202, G0, M2019 and M17."""
    import time

    from o3dtrack.sim.virtual_arm import VirtualArm, pty_port

    virtual = VirtualArm(arm, backlash_deg=backlash, noise_deg=noise)
    with pty_port(virtual) as path:
        info(f"virtual uArm on {path} (Ctrl-C stops it)")
        click.echo(path)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
