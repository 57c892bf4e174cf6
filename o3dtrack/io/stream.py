"""What every frame source is: an iterable of frames, or of :class:`BadFrame` where one could not
be read (the sources themselves are in ``sources`` and ``rosbag``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class BadFrame:
    """A frame of the stream that could not be read, or a camera's silence: its place, why, and
    the row status it gets (``no_frame``: a live camera gave nothing for a while)."""

    index: int
    timestamp: float
    reason: str
    status: str = "bad_frame"


class Source:
    """Base of the frame sources.

    Attributes
    ----------
    name : str
    live : bool
        True for a camera (online smoothing, no end).
    length : int or None
        Frames in the stream, where known.
    ended : str or None
        Why the stream stopped before its end (truncated or corrupt file), or None.
    recording : Recording or None
        The frame folder, for a folder source (its robot log, camera pose...).
    """

    live = False
    length = None
    recording = None

    def __init__(self, name):
        self.name = name
        self.ended = None

    def __iter__(self):
        raise NotImplementedError

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
