"""Tool masks from a folder of images, in the forms people have.

* Files: PNG (8/16-bit grey, palette, RGB/RGBA), JPEG, BMP, TIFF.
* Names: the **last integer in the file stem** is the frame number (``000123.png``, ``frame_123.png``,
  ``00123.jpg``, ``mask0001.png``, ``video3_frame12.png`` -> 12); ``index_offset`` is subtracted
  (``index_offset=1`` for folders numbered from 1).  Files without a number are ignored and listed in
  :attr:`MaskSource.ignored`.  Two files mapping to one frame are an error.
* Values (``mode='auto'``):
    - JPEG (lossy): foreground = value > 127 (``jpeg_threshold``); instance ids cannot survive JPEG,
      so ``mask_id`` with JPEG files is refused;
    - ``mask_id`` given: foreground = value == mask_id (instance-id maps; a frame without that id
      is a real empty mask: the tool is not visible);
    - otherwise 0/255, 0/1 or a single non-zero value: foreground = non-zero;
      an anti-aliased 0/255 mask (>= 99 % of pixels exactly 0 or 255): foreground = value > 127;
      several ids and no ``mask_id``: error (the message lists the ids).
  ``mode`` can force ``'nonzero'``, ``'threshold'`` or ``'id'``.
  Colour images whose channels are equal are read as grey; other colour masks need ``mask_id`` as an
  ``(r, g, b)`` colour unless they contain a single non-black colour.
* A missing or unreadable frame gives ``None`` and a reason, never a made-up mask.  A size that
  differs from the video's is an error (``on_size_mismatch='error'``) or flagged per frame
  (``'flag'``: ``None`` with the reason).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import SurgiposeError

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
JPEG_EXTS = {".jpg", ".jpeg"}
_INT = re.compile(r"\d+")


class MaskError(SurgiposeError):
    """Bad mask folder or mask file (message names the file and the problem)."""


class MaskLookup(NamedTuple):
    """``mask`` is a (H, W) bool array or None; ``reason`` says why it is None ('' when present)."""

    mask: np.ndarray | None
    reason: str


def frame_number(name: str) -> int | None:
    """Last integer in the file stem, or None (``frame_12_v2.png`` -> 2, ``mask0001.png`` -> 1)."""
    found = _INT.findall(Path(name).stem)
    return int(found[-1]) if found else None


def parse_mask_id(text: str | int | None):
    """``'3'`` -> 3; ``'255,0,0'`` -> (255, 0, 0); None -> None."""
    if text is None or isinstance(text, (int, tuple)):
        return text
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        raise MaskError(f"--mask-id '{text}': expected an integer id or an R,G,B colour") from None
    if len(vals) == 1:
        return vals[0]
    if len(vals) == 3:
        return tuple(vals)
    raise MaskError(f"--mask-id '{text}': expected an integer id or an R,G,B colour")


@dataclass
class _Decoded:
    mask: np.ndarray | None
    reason: str = ""


class MaskSource:
    """Masks of one video, looked up by 0-based frame index."""

    def __init__(self, folder: str | os.PathLike, mask_id=None, *, size: tuple[int, int] | None = None,
                 on_size_mismatch: str = "error", mode: str = "auto", jpeg_threshold: int = 127,
                 index_offset: int = 0):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise MaskError(f"{self.folder}: mask folder not found")
        if on_size_mismatch not in ("error", "flag"):
            raise MaskError(f"on_size_mismatch must be 'error' or 'flag', not '{on_size_mismatch}'")
        if mode not in ("auto", "nonzero", "threshold", "id"):
            raise MaskError(f"mask mode must be auto, nonzero, threshold or id, not '{mode}'")
        self.mask_id = parse_mask_id(mask_id)
        if mode == "id" and self.mask_id is None:
            raise MaskError("mask mode 'id' needs --mask-id")
        self.mode = mode
        self.size = tuple(size) if size is not None else None    # (width, height)
        self.on_size_mismatch = on_size_mismatch
        self.jpeg_threshold = int(jpeg_threshold)
        self.index_offset = int(index_offset)
        self.files: dict[int, Path] = {}
        self.ignored: list[str] = []
        for p in sorted(self.folder.iterdir()):
            if not p.is_file() or p.suffix.lower() not in IMAGE_EXTS:
                continue
            n = frame_number(p.name)
            if n is None:
                self.ignored.append(p.name)
                continue
            idx = n - self.index_offset
            if idx < 0:
                raise MaskError(f"{p}: frame number {n} minus index offset {self.index_offset} is negative")
            if idx in self.files:
                raise MaskError(f"{self.folder}: two files map to frame {idx}: {self.files[idx].name} and {p.name}")
            self.files[idx] = p
        if not self.files:
            raise MaskError(f"{self.folder}: no numbered mask images (.png/.jpg/...) found")
        if self.mask_id is not None and all(p.suffix.lower() in JPEG_EXTS for p in self.files.values()):
            raise MaskError(f"{self.folder}: masks are JPEG (lossy): instance ids cannot be read from them; "
                            "drop --mask-id (JPEG masks are thresholded at 127)")

    # ------------------------------------------------------------------ listing
    @property
    def frames(self) -> list[int]:
        """Frame indices that have a mask file, ascending."""
        return sorted(self.files)

    def __contains__(self, frame_index: int) -> bool:
        return int(frame_index) in self.files

    def __len__(self) -> int:
        return len(self.files)

    def missing(self, n_frames: int) -> list[int]:
        """Frames in 0..n_frames-1 with no mask file."""
        return [i for i in range(int(n_frames)) if i not in self.files]

    def path(self, frame_index: int) -> Path | None:
        return self.files.get(int(frame_index))

    def check_numbering(self, n_frames: int | None) -> str | None:
        """Check the folder's numbering against a video of ``n_frames`` frames (0-based; None or 0:
        unknown, nothing to check).  Raises :class:`MaskError` where no mask falls on the video's frames,
        or where frame 0 has none but a mask lies past the last frame (a folder numbered from 1 or
        later, as ``ffmpeg -i video %05d.png`` writes: every frame would be fitted to the next frame's
        mask).  Returns a warning when some masks lie past the last frame (they are not used), else None."""
        if not n_frames or n_frames <= 0:
            return None
        n = int(n_frames)
        lo, hi = min(self.files), max(self.files)
        past = [i for i in self.files if i >= n]
        numbered = f"masks are numbered {lo + self.index_offset}..{hi + self.index_offset}" + (
            f" (frames {lo}..{hi} after --mask-index-offset {self.index_offset})" if self.index_offset else "")
        if len(past) == len(self.files):
            raise MaskError(f"{self.folder}: {numbered} but the video's frames are 0..{n - 1}: no mask is used")
        if past and 0 not in self.files:
            raise MaskError(f"{self.folder}: {numbered} but the video's frames are 0..{n - 1} (no mask for frame 0, "
                            f"{len(past)} past frame {n - 1}): numbered from {lo + self.index_offset}? pass "
                            f"--mask-index-offset {lo + self.index_offset}")
        if past:
            return (f"{self.folder}: {len(past)} mask file(s) past the video's last frame {n - 1} are not used "
                    f"(first: {self.files[min(past)].name})")
        return None

    # ------------------------------------------------------------------ reading
    def mask(self, frame_index: int) -> MaskLookup:
        """``(bool array (H, W), '')`` or ``(None, reason)``."""
        p = self.files.get(int(frame_index))
        if p is None:
            return MaskLookup(None, f"no mask file for frame {int(frame_index)} in {self.folder}")
        d = self._decode(p)
        return MaskLookup(d.mask, d.reason)

    def __getitem__(self, frame_index: int) -> np.ndarray | None:
        return self.mask(frame_index).mask

    def _decode(self, p: Path) -> _Decoded:
        arr, err = _read_image(p)
        if arr is None:
            return _Decoded(None, f"unreadable mask file {p} ({err})")
        h, w = arr.shape[:2]
        if self.size is not None and (w, h) != self.size:
            msg = f"{p}: mask is {w}x{h} but the video is {self.size[0]}x{self.size[1]}"
            if self.on_size_mismatch == "error":
                raise MaskError(msg)
            return _Decoded(None, msg)
        is_jpeg = p.suffix.lower() in JPEG_EXTS
        return _Decoded(self._to_bool(arr, p, is_jpeg))

    def _to_bool(self, arr: np.ndarray, p: Path, is_jpeg: bool) -> np.ndarray:
        mode = self.mode
        if arr.ndim == 3 and arr.shape[2] == 4:
            rgb, alpha = arr[..., :3], arr[..., 3]
            # constant colour with a varying alpha: the mask is the alpha channel; else ignore alpha
            arr = alpha if (alpha.min() != alpha.max() and rgb.min() == rgb.max()) else rgb
        if arr.ndim == 3 and np.all(arr == arr[..., :1]):
            arr = arr[..., 0]
        if arr.ndim == 3:                                    # genuine colour mask
            if is_jpeg or mode == "threshold":
                return arr.max(axis=2) > self.jpeg_threshold
            if isinstance(self.mask_id, tuple):
                return np.all(arr == np.asarray(self.mask_id, dtype=arr.dtype), axis=2)
            colours = np.unique(arr.reshape(-1, arr.shape[2]), axis=0)
            nonblack = colours[np.any(colours != 0, axis=1)]
            if mode == "nonzero" or len(nonblack) <= 1:
                return np.any(arr != 0, axis=2)
            raise MaskError(f"{p}: colour mask with {len(nonblack)} colours; choose one with --mask-id R,G,B "
                            f"(e.g. {','.join(map(str, nonblack[0]))})")
        if isinstance(self.mask_id, tuple):
            raise MaskError(f"{p}: --mask-id is a colour but the mask is single-channel; give an integer id")
        if mode == "threshold" or (mode == "auto" and is_jpeg):
            return arr > self.jpeg_threshold
        if mode == "nonzero":
            return arr != 0
        if self.mask_id is not None:
            return arr == self.mask_id
        nonzero = arr != 0
        v = arr[nonzero]
        if not len(v) or v.min() == v.max():             # one value (the usual binary mask): no histogram
            return nonzero
        # the values present (a histogram for 8-bit masks: several times faster than np.unique)
        vals = np.flatnonzero(np.bincount(arr.ravel(), minlength=256)) if arr.dtype == np.uint8 else np.unique(arr)
        nz = vals[vals != 0]                                  # at least two values here
        if arr.dtype == np.uint8 and 255 in vals and np.mean((arr == 0) | (arr == 255)) >= 0.99:
            return arr > self.jpeg_threshold                  # anti-aliased 0/255 mask
        ids = ", ".join(map(str, nz[:8])) + (", ..." if len(nz) > 8 else "")
        raise MaskError(f"{p}: mask has several instance ids ({ids}); choose one with --mask-id")


def _read_image(p: Path):
    """numpy array as stored: palette -> indices, 16-bit kept, RGB(A) as RGB(A)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(p) as im:
            im.load()
            if im.mode == "P":
                return np.asarray(im), ""                     # palette indices (instance ids)
            if im.mode == "1":
                return np.asarray(im).astype(np.uint8), ""
            if im.mode in ("I;16", "I;16B", "I;16L", "I", "F", "L", "LA", "RGB", "RGBA"):
                a = np.asarray(im)
                if im.mode == "LA":
                    a = a[..., 0] if a[..., 1].min() == a[..., 1].max() else a[..., 1]
                if a.dtype.kind == "f":
                    a = a.astype(np.int64)
                return a, ""
            return np.asarray(im.convert("RGB")), ""
    except (OSError, UnidentifiedImageError, ValueError) as e:
        return None, type(e).__name__ + (f": {e}" if str(e) else "")


def reaches_border(mask: np.ndarray, margin: int = 2, min_px: int = 3) -> bool:
    """Whether at least ``min_px`` mask pixels lie within ``margin`` pixels of the image border (an
    instrument's shaft enters the view from outside it)."""
    m = np.asarray(mask, bool)
    k = max(int(margin), 1)
    edge = m[:k].sum() + m[-k:].sum() + m[k:-k, :k].sum() + m[k:-k, -k:].sum()
    return int(edge) >= min_px


def shaft_end_in_view(masks, frames, n_samples: int = 15, min_mask_px: int = 50,
                      inside_frames: list | None = None) -> tuple[bool, int, int]:
    """Whether the tool's masks show its shaft ending inside the image: most of up to ``n_samples``
    masks spread over ``frames`` (each with at least ``min_mask_px`` pixels) reach no image border.
    ``masks``: frame index -> (H, W) bool or None; ``inside_frames``: a list that receives the frames looked
    at whose mask reaches no border, in order.  -> (decision, masks inside the image, masks looked at)."""
    frames = list(frames)
    if not frames:
        return False, 0, 0
    pick = sorted(set(np.linspace(0, len(frames) - 1, min(n_samples, len(frames))).round().astype(int)))
    seen = inside = 0
    for k in pick:
        m = masks(frames[k])
        if m is None or int(np.count_nonzero(m)) < min_mask_px:
            continue
        seen += 1
        if not reaches_border(m):
            inside += 1
            if inside_frames is not None:
                inside_frames.append(frames[k])
    return seen > 0 and 2 * inside > seen, inside, seen


def fill_small_holes(mask: np.ndarray, max_fraction: float = 0.01) -> np.ndarray:
    """``mask`` (bool) with its enclosed holes of at most ``max_fraction`` of its area filled (at least
    16 px): segmenters punch small holes at specular highlights, and a tool's silhouette has none
    (background regions that touch the image border are never filled)."""
    import cv2

    m = np.asarray(mask, dtype=bool)
    u8 = m.view(np.uint8) if m.flags.c_contiguous else m.astype(np.uint8)
    x0, y0, bw, bh = cv2.boundingRect(u8)
    if bw == 0 or m.all():
        return m
    # an enclosed hole lies inside the mask's bounding box: the background there, framed by one more
    # background pixel, minus what a 4-connected flood from that frame reaches
    holes = np.ones((bh + 2, bw + 2), np.uint8)
    np.logical_not(m[y0:y0 + bh, x0:x0 + bw], out=holes[1:-1, 1:-1].view(bool))
    cv2.floodFill(holes, None, (0, 0), 0, flags=4)
    holes = holes[1:-1, 1:-1]
    if not holes.any():
        return m
    _, lab, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] <= max(16.0, max_fraction * float(np.count_nonzero(u8[y0:y0 + bh, x0:x0 + bw])))
    small[0] = False                     # label 0: the mask and the outside
    if not small.any():
        return m
    out = m.copy()
    out[y0:y0 + bh, x0:x0 + bw] |= small[lab]
    return out
