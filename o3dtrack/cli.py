"""The ``o3dtrack`` command: parse options, call the library, write. Nothing else lives here."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from o3dtrack import __version__
from o3dtrack.errors import O3dTrackError


def main():
    """Entry point: every O3dTrackError becomes one line on stderr and exit status 1.

    Ctrl-C stops with status 130; what a command had written stays on disk (writers flush per frame).
    """
    try:
        cli(standalone_mode=False)
    except O3dTrackError as exc:
        click.echo(f"o3dtrack: error: {exc}", err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        click.echo("o3dtrack: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except ImportError as exc:
        click.echo(f"o3dtrack: error: {_missing_dependency(exc)}", err=True)
        sys.exit(1)


_SYSTEM_LIBRARIES = {"libusb-1.0": "libusb-1.0-0", "libEGL": "libegl1 libegl-mesa0",
                     "libGL": "libgl1 libgl1-mesa-dri"}


def _missing_dependency(exc):
    """One line that says what to install for an ImportError."""
    if exc.name == "open3d":
        return ("Open3D is not installed: pip install 'o3dtrack[cpu]' (open3d-cpu, Linux x86-64) "
                "or 'o3dtrack[open3d]'")
    for library, package in _SYSTEM_LIBRARIES.items():
        if library in str(exc):
            return f"{exc} (on Debian/Ubuntu: sudo apt-get install {package})"
    return f"{exc} (a dependency is missing; see the README's set-up command)"


def _floats(text, count, name):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise click.BadParameter(f"expected {count} comma-separated numbers, got {text!r}",
                                 param_hint=name) from None
    if len(values) != count:
        raise click.BadParameter(f"expected {count} comma-separated numbers, got {len(values)}",
                                 param_hint=name)
    return values


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="o3dtrack")
def cli():
    """Track a 3-DOF robot arm's joint angles from RGB-D cameras (Open3D)."""


@cli.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--trajectory", "kind", type=click.Choice(["grid", "squares", "hold"]),
              default="squares", show_default=True,
              help="grid: sweep the working area (training run); squares: the tool draws squares "
                   "(test run); hold: stay still at --pose (calibration).")
@click.option("--pose", default="90,60,30", show_default=True,
              help="B,L,R in degrees for --trajectory hold.")
@click.option("--frames", type=click.IntRange(min=1),
              help="Number of frames [default: the whole trajectory: grid 4240, squares 980, "
                   "hold 30]. Fewer frames give the start of the same motion.")
@click.option("--speed", type=click.FloatRange(min=0, min_open=True), default=1.0,
              show_default=True, help="Play the motion this many times faster.")
@click.option("--fps", type=click.FloatRange(min=1, max=90), default=6.0, show_default=True,
              help="Camera frame rate.")
@click.option("--noise", type=click.Choice(["d435", "none"]), default="d435", show_default=True,
              help="Depth noise model; 'none' keeps only the 1 mm quantisation.")
@click.option("--cameras", default="left,right", show_default=True,
              help="Which of the two rig cameras to render.")
@click.option("--clutter", type=click.IntRange(min=0), default=6, show_default=True,
              help="Number of random objects in the background.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Same seed, same files.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Arm description TOML [default: the bundled uArm Swift Pro].")
def simulate(out, kind, pose, frames, speed, fps, noise, cameras, clutter, seed, arm_path):
    """Simulate the arm seen by two D435-like cameras; write OUT/left and OUT/right.

    Each is an Open3D frame folder (SPEC.md) with robot_state.csv logged at 5 Hz, the true
    camera_pose.json and ground-truth masks/.
    """
    from tqdm import tqdm

    from o3dtrack.robot import ArmModel
    from o3dtrack.sim.camera import NoiseModel
    from o3dtrack.sim.simulate import azimuth_deg, default_rig, make_trajectory
    from o3dtrack.sim.simulate import simulate as run

    arm = ArmModel.load(arm_path)
    rig = {c.name: c for c in default_rig()}
    names = [n.strip() for n in cameras.split(",") if n.strip()]
    unknown = [n for n in names if n not in rig]
    if unknown or not names:
        raise click.BadParameter(f"choose from {', '.join(rig)}", param_hint="--cameras")
    natural = make_trajectory(kind, arm, pose_deg=_floats(pose, 3, "--pose"), fps=fps,
                              toward_deg=azimuth_deg(rig["left"]))
    motion = make_trajectory(kind, arm, pose_deg=_floats(pose, 3, "--pose"), fps=fps,
                             toward_deg=azimuth_deg(rig["left"]), duration=natural.duration / speed)
    total = frames or int(round(motion.duration * fps)) + 1
    with tqdm(total=total, desc=f"simulate {kind}", unit="frame", file=sys.stderr) as bar:
        report = run(out, motion, frames=total, fps=fps, cameras=[rig[n] for n in names],
                     noise=NoiseModel.from_name(noise), seed=seed, clutter=clutter,
                     progress=lambda done: bar.update(done - bar.n))
    render_ms = ", ".join(f"{name} {1000 * s / report.frames:.1f} ms"
                          for name, s in report.render_seconds.items())
    click.echo(f"wrote {report.frames} frames x {len(report.cameras)} cameras to {out} in "
               f"{report.seconds:.1f} s ({report.frames_per_second:.1f} frames/s per camera, "
               f"render {render_ms} per frame)")


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
def info(recording):
    """Summarise a recording folder: frames, camera, timestamps, robot log."""
    from o3dtrack.io.recording import Recording

    rec = Recording(recording)
    K = rec.intrinsic_matrix
    click.echo(f"{rec.path}: {len(rec)} frames, {rec.width}x{rec.height}, "
               f"fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f}, "
               f"depth_scale={rec.depth_scale:g}")
    if len(rec):
        t = rec.timestamps
        click.echo(f"  frames {t[0]:.3f}..{t[-1]:.3f} s ({len(t) / max(t[-1] - t[0], 1e-9):.2f} FPS)"
                   if len(t) > 1 else f"  one frame at {t[0]:.3f} s")
    if rec.robot_state is not None:
        log_t = rec.robot_state[0]
        _, inside = rec.state_at()
        click.echo(f"  robot log: {len(log_t)} rows, {log_t[0]:.3f}..{log_t[-1]:.3f} s; "
                   f"{int((~inside).sum())} frames outside its span")
    click.echo(f"  camera pose: {'yes' if rec.cam2robot is not None else 'no'}; "
               f"masks: {'yes' if rec.mask_files is not None else 'no'}")
