"""Frame sources and sinks."""

from o3dtrack.io.recording import Frame, K_from_intrinsic, Recording, RecordingWriter, intrinsic_from_K

__all__ = [
    "Frame", "Recording", "RecordingWriter", "K_from_intrinsic",
    "intrinsic_from_K",
]
