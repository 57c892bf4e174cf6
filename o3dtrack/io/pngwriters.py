"""A recording folder copied with its PNGs encoded by another writer.

PNG leaves each encoder its own row filters and deflate settings, and how fast a file decodes
depends on them, while the pixels do not: a folder rewritten here holds the same frames as the
original, as another tool would have written them. It is a test input for readers (does a
folder from Open3D's ``save_frames`` read as fast, and to the same values, as our own?), and a
way to hand a recording to a tool that expects one writer's files.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.errors import OutputError, RecordingError
from o3dtrack.io.recording import Recording

#: The writers :func:`rewrite_pngs` knows, and what each writes.
PNG_WRITERS = {
    "opencv": "cv2.imwrite with OpenCV's default settings",
    "open3d": "Open3D's image writer, as its save_frames writes a frame folder: libpng choosing "
              "each row's filter",
    "paeth": "cv2.imwrite with every row Paeth-filtered, the filter slowest to undo",
}


def rewrite_pngs(source, target, writer="opencv"):
    """Copy the recording folder ``source`` to ``target``, every PNG in it (depth, masks, colour)
    decoded and encoded again by ``writer``, every other file copied as it is.

    Parameters
    ----------
    source : str or Path
        A recording folder.
    target : str or Path
        A folder that does not exist or is empty.
    writer : {"opencv", "open3d", "paeth"}
        See :data:`PNG_WRITERS`. ``"open3d"`` needs Open3D.

    Returns
    -------
    int
        The number of PNGs written.

    Raises
    ------
    RecordingError
        If ``source`` is not a readable recording, a PNG in it does not decode, or ``target``
        is a folder with files in it.
    OutputError
        If a file cannot be written.
    """
    if writer not in PNG_WRITERS:
        raise ValueError(f"Expected a writer of {', '.join(PNG_WRITERS)}, got {writer!r}")
    source, target = Path(source), Path(target)
    Recording(source)  # its own checks: a folder, an intrinsic.json, frames that pair up
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise RecordingError(f"{target}: output folder exists and is not empty")
    write = _writer(writer)
    count = 0
    for path in sorted(source.rglob("*")):
        out = target / path.relative_to(source)
        if path.is_dir():
            continue
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            if path.suffix.lower() != ".png":
                shutil.copy2(path, out)
                continue
        except OSError as exc:
            raise OutputError(f"{out}: {exc.strerror or exc}") from None
        image = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise RecordingError(f"{path}: unreadable image")
        if not write(out, image):
            raise OutputError(f"{out}: cannot write image")
        count += 1
    return count


def _writer(name):
    """``write(path, image) -> bool`` for a writer of :data:`PNG_WRITERS`; ``image`` as OpenCV
    decodes it (colour in BGR order)."""
    if name == "open3d":
        import open3d as o3d  # only here: the rest of the io layer does without Open3D

        def write(path, image):
            if image.ndim == 3:  # Open3D takes colour in RGB order
                image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3
                                     else cv2.COLOR_BGRA2RGBA)
            return o3d.t.io.write_image(str(path), o3d.t.geometry.Image(np.ascontiguousarray(image)))

        return write
    params = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_PAETH] if name == "paeth" else []
    return lambda path, image: cv2.imwrite(str(path), image, params)
