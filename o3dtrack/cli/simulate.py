"""``o3dtrack simulate``."""

import click

from o3dtrack.cli.options import arm_option, bar, output_option, pose_option, updater


@click.command("simulate")
@output_option(folder=True, positional=True,
               help="Folder to write the recordings into, one folder per camera.")
@click.option("--trajectory", "kind", type=click.Choice(["grid", "squares", "wander", "hold"]),
              default="squares", show_default=True,
              help="grid: sweep the working area (training run); squares: the tool draws squares "
                   "(test run); wander: move between random poses of the working area with "
                   "rests (drawn from --motion-seed); hold: stay still at each --pose in turn "
                   "(calibration).")
@click.option("--motion-seed", type=int, default=0, show_default=True,
              help="Draws the poses of --trajectory wander.")
@pose_option("B,L,R in degrees for --trajectory hold; repeat for several poses "
             "[default: the arm's calibration poses 45,60,30 90,60,30 135,60,30].")
@click.option("--frames", type=click.IntRange(min=1),
              help="Number of frames [default: the whole trajectory: grid 4240, squares 980, "
                   "wander 1200, hold 30 per pose]. Fewer frames give the start of the same "
                   "motion.")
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
              help="Seeds the noise and clock jitter: same seeds, same files.")
@click.option("--scene-seed", type=int, default=0, show_default=True,
              help="Seeds the clutter layout; keep it the same for runs of one rig.")
@click.option("--arm-variant", type=click.Choice(["default", "detailed", "random"]),
              default="default", show_default=True,
              help="The arm's shape: the arm file's boxes and tubes; a uArm as built (forearm bar "
                   "above the pin line, parallelogram rods, motors, cup below a motor block); or "
                   "a random one (offsets, widths, gripper, cable, motor blocks) from "
                   "--variant-seed. The trackers never read it.")
@click.option("--variant-seed", type=int, default=0, show_default=True,
              help="Seeds --arm-variant random.")
@click.option("--rig", type=click.Choice(["default", "random"]), default="default",
              show_default=True,
              help="The paper's two cameras 0.95 m away and 60 deg apart, or two at random "
                   "(0.7-1.4 m, any azimuth, 0.2-0.8 m high, tilt and roll) from --rig-seed.")
@click.option("--rig-seed", type=int, default=0, show_default=True,
              help="Seeds --rig random; keep it the same for runs of one rig.")
@click.option("--size", type=click.Choice(["640x480", "848x480", "1280x720"]), default="640x480",
              show_default=True, help="The depth image's size, as one of the D435's depth modes.")
@arm_option
@click.option("--overwrite", is_flag=True,
              help="Replace recordings already in the output folder (folders with an "
                   "intrinsic.json only).")
def command(output, kind, motion_seed, poses, frames, speed, fps, noise, cameras, clutter, seed,
            scene_seed,
            arm_variant, variant_seed, rig, rig_seed, size, arm, overwrite):
    """Simulate the arm seen by two D435-like cameras; write OUTPUT/left and OUTPUT/right.

    Each is a recording folder (an Open3D frame folder) with robot_state.csv logged at 5 Hz,
    the true camera_pose.json and ground-truth masks/; docs/formats.md describes the files.
    """
    from o3dtrack.sim.simulate import simulate_run

    names = [n.strip() for n in cameras.split(",") if n.strip()]
    bars = []  # made at the first frame, so that a run refused up front prints no bar

    def progress(done, total):
        if not bars:
            bars.append(bar(f"simulate {kind}", total))
        updater(bars[0])(done)

    try:
        report = simulate_run(output, kind, arm, pose_deg=list(poses) or None, frames=frames,
                              speed=speed, fps=fps, motion_seed=motion_seed, noise=noise,
                              cameras=names, clutter=clutter,
                              seed=seed, scene_seed=scene_seed, arm_variant=arm_variant,
                              variant_seed=variant_seed, rig=rig, rig_seed=rig_seed,
                              size=tuple(int(v) for v in size.split("x")), overwrite=overwrite,
                              progress=progress)
    finally:
        for b in bars:
            b.close()
    render_ms = ", ".join(f"{name} {1000 * s / report.frames:.1f} ms"
                          for name, s in report.render_seconds.items())
    click.echo(f"wrote {report.frames} frames x {len(report.cameras)} cameras to {output} in "
               f"{report.seconds:.1f} s ({report.frames_per_second:.1f} frames/s per camera, "
               f"render {render_ms} per frame)")
