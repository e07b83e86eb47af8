"""Read video frames with PyAV: RGB uint8 (H, W, 3), 0-based frame index, presentation time (s)."""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from .errors import SurgiposeError


class VideoError(SurgiposeError):
    pass


class VideoWarning(UserWarning):
    """A video that could be read only in part (truncated or damaged)."""


@dataclass
class VideoInfo:
    path: Path
    width: int
    height: int
    fps: float
    n_frames: int            # from the container; -1 when the container does not say


def _open(path):
    import av

    path = Path(path)
    if not path.is_file():
        raise VideoError(f"{path}: video not found")
    try:
        c = av.open(str(path))
    except Exception as e:   # av.error.* (InvalidDataError, ...) have no common public base
        raise VideoError(f"{path}: unreadable video ({type(e).__name__})") from None
    if not c.streams.video:
        c.close()
        raise VideoError(f"{path}: no video stream")
    return c


def probe(path: str | os.PathLike) -> VideoInfo:
    c = _open(path)
    try:
        s = c.streams.video[0]
        fps = float(s.average_rate or s.guessed_rate or 0) or 30.0
        return VideoInfo(Path(path), int(s.codec_context.width), int(s.codec_context.height), fps,
                         int(s.frames) if s.frames else -1)
    finally:
        c.close()


class LazyImage:
    """A frame's image made only when called (``image = lazy()``; made once, then kept): a tracker
    that needs the colour of a few frames only does not convert every frame.  ``make``: a function
    of no arguments returning the image."""

    __slots__ = ("_make", "_img")

    def __init__(self, make):
        self._make, self._img = make, None

    def __call__(self) -> np.ndarray:
        if self._img is None:
            self._img = self._make()
            self._make = None
        return self._img


def image_of(x):
    """The image of a frame item: ``x()`` for a :class:`LazyImage`, else ``x`` itself (an array or None)."""
    return x() if isinstance(x, LazyImage) else x


def stereo_half(info: VideoInfo, side: str) -> tuple[int, int, int, int]:
    """``(x0, y0, w, h)`` of the ``side`` ('left' or 'right') half of a side-by-side stereo video."""
    if side not in ("left", "right"):
        raise VideoError(f"stereo side must be 'left' or 'right', not '{side}'")
    if info.width % 2:
        raise VideoError(f"{info.path}: {info.width}x{info.height} has an odd width: not a side-by-side stereo video")
    w = info.width // 2
    return (0 if side == "left" else w, 0, w, info.height)


def iter_frames(path: str | os.PathLike, start: int = 0, stop: int | None = None,
                rgb: bool | str = True, region: tuple[int, int, int, int] | None = None
                ) -> Iterator[tuple[int, np.ndarray | LazyImage | None, float]]:
    """Yield ``(index, rgb, time_s)`` for frames ``start <= index < stop``, decoding in order
    (``rgb=False``: every frame is still decoded, which finds damage and the frame count, but the
    image is None; ``rgb="lazy"``: a :class:`LazyImage` that converts the decoded frame on call).
    ``region``: ``(x0, y0, w, h)``, only that part of each frame (e.g. :func:`stereo_half`)."""
    if region is not None:
        x0, y0, w, h = (int(v) for v in region)
        crop = lambda a: np.ascontiguousarray(a[y0:y0 + h, x0:x0 + w])
    else:
        crop = lambda a: a
    c = _open(path)
    try:
        s = c.streams.video[0]
        # no frame threading: it holds frames back, and a damaged file would then lose them
        tb = float(s.time_base) if s.time_base else 0.0
        fps = float(s.average_rate or 0) or 30.0
        dec = _decode_tolerant(c, s, path)
        i = -1
        while True:
            try:
                fr = next(dec)
            except StopIteration:
                break
            i += 1
            if stop is not None and i >= stop:
                break
            if i < start:
                continue
            t = fr.pts * tb if fr.pts is not None and tb else i / fps
            if rgb == "lazy":
                img = LazyImage(lambda fr=fr: crop(fr.to_ndarray(format="rgb24")))
            else:
                img = crop(fr.to_ndarray(format="rgb24")) if rgb else None
            yield i, img, float(t)
    finally:
        c.close()


def count_frames(path: str | os.PathLike) -> int:
    """Number of frames: the container's count, or (when it has none) by decoding the whole video."""
    info = probe(path)
    if info.n_frames > 0:
        return info.n_frames
    return sum(1 for _ in iter_frames(path))


def _decode_tolerant(c, s, path):
    """Decode packet by packet: a damaged packet (or a file cut short) is skipped with a warning and
    the frames around it are kept; the decoder is flushed at the end."""
    bad = 0
    try:
        for pkt in c.demux(s):
            try:
                yield from s.codec_context.decode(pkt if pkt.size else None)
            except av.error.FFmpegError:
                bad += 1
    except av.error.FFmpegError:
        bad += 1
    try:
        yield from s.codec_context.decode(None)
    except av.error.EOFError:
        pass                 # already flushed by the demuxer's empty packet
    except av.error.FFmpegError:
        bad += 1
    if bad:
        warnings.warn(f"{path}: {bad} damaged or missing packet(s) skipped: the video is truncated or damaged",
                      VideoWarning, stacklevel=3)
