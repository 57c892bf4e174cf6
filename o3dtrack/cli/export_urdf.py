"""``o3dtrack export-urdf``."""

import click

from o3dtrack.cli.options import arm_option, output_option


@click.command("export-urdf")
@output_option(positional=True, help="The URDF file to write (NAME.urdf); its meshes go into a "
                                     "meshes/ folder beside it.")
@click.option("--arm-variant", type=click.Choice(["default", "detailed", "random"]),
              default="default", show_default=True,
              help="Which of the simulator's arm surfaces to write (see `simulate --help`).")
@click.option("--variant-seed", type=int, default=0, show_default=True,
              help="Seeds --arm-variant random.")
@arm_option
@click.option("--overwrite", is_flag=True,
              help="Replace the URDF and its meshes if they exist.")
def command(output, arm_variant, variant_seed, arm, overwrite):
    """Write the simulator's arm as a URDF, with STL meshes in a meshes/ folder beside OUTPUT.

    `--arm OUTPUT` then reads it back, for every command: the kinematics and limits from its joints,
    the surface from its meshes. It shows the form a URDF of your own arm takes (three actuated
    joints, a level end effector on mimic joints, a tool link).
    """
    from o3dtrack.arm.model import LINKS
    from o3dtrack.arm.urdf import write_urdf
    from o3dtrack.errors import ConfigError
    from o3dtrack.sim.scene import ArmSurface
    from o3dtrack.sim.variants import arm_parts

    if output.suffix.lower() != ".urdf":
        raise ConfigError(f"{output}: the file name must end in .urdf")
    if not overwrite and (output.exists() or (output.parent / "meshes").exists()):
        raise ConfigError(f"{output} or its meshes/ folder exists; pass --overwrite to replace "
                          "them")
    surface = ArmSurface(arm, arm_parts(arm, arm_variant, variant_seed))
    write_urdf(output, arm, dict(zip(LINKS, surface.parts)), surface.base)
    click.echo(f"wrote {output} and its meshes in {output.parent / 'meshes'}")
