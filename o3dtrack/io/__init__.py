"""Frame sources and sinks."""

from o3dtrack.io.recording import (
    Frame, Recording, RecordingWriter, intrinsic_matrix_from_metadata, metadata_from_intrinsic_matrix,
)

__all__ = [
    "Frame", "Recording", "RecordingWriter", "intrinsic_matrix_from_metadata",
    "metadata_from_intrinsic_matrix",
]
