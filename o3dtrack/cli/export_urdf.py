"""``o3dtrack export-urdf``."""

from pathlib import Path

import click

from o3dtrack.cli.options import arm_option


@click.command("export-urdf")
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--arm-variant", type=click.Choice(["default", "detailed", "random"]),
              default="default", show_default=True,
              help="Which of the simulator's arm surfaces to write (see `simulate --help`).")
@click.option("--variant-seed", type=int, default=0, show_default=True,
              help="Seeds --arm-variant random.")
@arm_option
@click.option("--overwrite", is_flag=True, help="Replace OUT and its meshes if they exist.")
def command(out, arm_variant, variant_seed, arm, overwrite):
    """Write the simulator's arm as a URDF, with STL meshes in a meshes/ folder beside OUT.

    `--arm OUT` then reads it back, for every command: the kinematics and limits from its joints,
    the surface from its meshes. It shows the form a URDF of your own arm takes (three actuated
    joints, a level end effector on mimic joints, a tool link).
    """
    from o3dtrack.arm.model import LINKS
    from o3dtrack.arm.urdf import write_urdf
    from o3dtrack.errors import ConfigError
    from o3dtrack.sim.scene import ArmSurface
    from o3dtrack.sim.variants import arm_parts

    if out.suffix.lower() != ".urdf":
        raise ConfigError(f"{out}: the file name must end in .urdf")
    if not overwrite and (out.exists() or (out.parent / "meshes").exists()):
        raise ConfigError(f"{out} or its meshes/ folder exists; pass --overwrite to replace them")
    surface = ArmSurface(arm, arm_parts(arm, arm_variant, variant_seed))
    write_urdf(out, arm, dict(zip(LINKS, surface.parts)), surface.base)
    click.echo(f"wrote {out} and its meshes in {out.parent / 'meshes'}")
