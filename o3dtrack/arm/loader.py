"""Where an arm description comes from: the bundled uArm Swift Pro, a TOML file of the same
structure, or a URDF whose links carry meshes."""

from __future__ import annotations

from pathlib import Path

from o3dtrack.arm.model import ArmModel
from o3dtrack.arm.urdf import load_urdf
from o3dtrack.errors import ConfigError

#: The bundled description's file name, in the ``calib`` folder.
BUNDLED = "uarm_swift_pro.toml"


def default_arm_path():
    """Path of the bundled uArm Swift Pro description, ``calib/uarm_swift_pro.toml``.

    An installed package carries the folder as ``o3dtrack/calib``; a source checkout has it at
    the top of the repository.
    """
    package = Path(__file__).resolve().parent.parent
    for folder in (package / "calib", package.parent / "calib"):
        if (folder / BUNDLED).is_file():
            return folder / BUNDLED
    raise ConfigError(f"the bundled arm description calib/{BUNDLED} is missing")


def load_arm(path=None):
    """The arm described by ``path``: a TOML file, or a URDF with meshes (a ``.urdf`` path; see
    :mod:`o3dtrack.arm.urdf`); the bundled uArm Swift Pro when ``path`` is None.

    Returns
    -------
    o3dtrack.arm.model.ArmModel
    """
    path = Path(path) if path is not None else default_arm_path()
    if path.suffix.lower() == ".urdf":
        if not path.is_file():
            raise ConfigError(f"{path}: arm description not found")
        return load_urdf(path)
    return ArmModel.from_toml(path)
