"""The ``o3dtrack`` command: one module per command, each parsing its options, calling the
library and writing what it returns. The group and the error mapping are in :mod:`.main`, the
options several commands share in :mod:`.options`."""

from o3dtrack.cli.main import cli, main

__all__ = ["cli", "main"]
