"""Crops around the tool: a square window of the image resampled to S x S pixels, with the
intrinsics adjusted exactly (:meth:`surgipose.camera.Camera.crop`) and a validity mask for the
part of the window that lies outside the image."""
from __future__ import annotations

import numpy as np
import torch

from .camera import Camera, crop_image, crop_valid
from .objective import Observation


def mask_pixels(mask: np.ndarray):
    """``np.nonzero`` of a 2-D mask, (ys, xs) in the same row-major order, at a third of its cost (one
    flat index array, split by division)."""
    return np.divmod(np.flatnonzero(mask), mask.shape[1])


def mask_window(mask: np.ndarray, margin: float = 1.25, min_size: float = 24.0, pixels=None):
    """Square window (x0, y0, side, side) around the mask's bounding box (``pixels``: its
    ``np.nonzero`` when the caller has it)."""
    ys, xs = mask_pixels(mask) if pixels is None else pixels
    if len(xs) == 0:
        raise ValueError("empty mask")
    cx, cy = 0.5 * (xs.min() + xs.max()), 0.5 * (ys.min() + ys.max())
    side = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1, min_size) * margin
    return cx - side / 2 + 0.5, cy - side / 2 + 0.5, side, side


def distal_window(mask: np.ndarray, shaft_width_px: float | None = None, extent: float = 6.0, pixels=None):
    """Square window around the distal (tool-tip) end of a mask whose shaft enters from the image border.

    The distal end is the mask pixel farthest from where the mask touches the border (or, when it
    does not, the end of the principal axis farther from the image border).  Side = ``extent`` x the
    shaft width (estimated from the mask area / length when not given), clipped to the mask box."""
    H, W = mask.shape
    ys, xs = mask_pixels(mask) if pixels is None else pixels
    if len(xs) == 0:
        raise ValueError("empty mask")
    border = (xs == 0) | (ys == 0) | (xs == W - 1) | (ys == H - 1)
    entry = np.array([xs[border].mean(), ys[border].mean()]) if border.any() else None
    k = max(1, len(xs) // 30000)          # the statistics below from at most ~60k pixels (HD masks are large)
    xk, yk = xs[::k], ys[::k]
    pts = np.stack([xk, yk], 1).astype(float)
    c = np.array([xk.mean(), yk.mean()])      # integer sums: exact (and faster than a column mean)
    X = pts - c
    _, _, Vt = np.linalg.svd(X[:: max(1, len(X) // 4000)], full_matrices=False)
    ax = Vt[0]
    s = X @ ax
    length = s.max() - s.min() + 1
    if shaft_width_px is None:
        shaft_width_px = max(3.0, len(xs) / length)
    if entry is not None:
        dx, dy = pts[:, 0] - entry[0], pts[:, 1] - entry[1]
        dist = np.sqrt(dx * dx + dy * dy)
        far = pts[dist >= np.percentile(dist, 99.5)].mean(0)
    else:
        ends = [pts[s <= np.percentile(s, 0.5)].mean(0), pts[s >= np.percentile(s, 99.5)].mean(0)]
        dist_border = [min(e[0], e[1], W - 1 - e[0], H - 1 - e[1]) for e in ends]
        far = ends[int(np.argmax(dist_border))]
    side = float(np.clip(extent * shaft_width_px, 24, max(W, H)))
    # centre: from the far end, a third of a side back along the mask toward the shaft
    back = c - far
    back = back / (np.linalg.norm(back) + 1e-9)
    cen = far + back * side * 0.3
    return cen[0] - side / 2 + 0.5, cen[1] - side / 2 + 0.5, side, side


def make_observation(camera: Camera, mask: np.ndarray, image: np.ndarray | None, window, size: int,
                     dtype=torch.float32, device="cpu"):
    """-> (Observation, K_crop tensor, crop Camera)."""
    x0, y0, w, h = window
    cam = camera.crop(x0, y0, w, h, size)
    # resample from the window's part of the image only (2 px of margin: the linear taps stay exact)
    H, W = mask.shape[:2]
    xa, ya = min(max(int(np.floor(x0)) - 2, 0), W), min(max(int(np.floor(y0)) - 2, 0), H)
    xb, yb = max(min(int(np.ceil(x0 + w)) + 2, W), xa), max(min(int(np.ceil(y0 + h)) + 2, H), ya)
    if xb - xa < 2 or yb - ya < 2:       # (almost) all outside the image
        xa, ya, xb, yb = 0, 0, W, H
    m = crop_image(mask[ya:yb, xa:xb].astype(np.float32), x0 - xa, y0 - ya, w, h, size, "area")
    valid = crop_valid(mask.shape, x0, y0, w, h, size)
    rgb = None
    if image is not None:
        img = _float_image(image[ya:yb, xa:xb])
        rgb = torch.as_tensor(crop_image(img, x0 - xa, y0 - ya, w, h, size, "area"), dtype=dtype, device=device)
    obs = Observation(torch.as_tensor(m, dtype=dtype, device=device), rgb,
                      torch.as_tensor(valid, device=device))
    return obs, torch.as_tensor(cam.K, dtype=dtype, device=device), cam


def make_views(camera: Camera, mask: np.ndarray, image: np.ndarray | None, distal_size: int = 128,
               full_size: int = 96, parts: np.ndarray | None = None, dtype=torch.float32):
    """Two crops of one frame: the whole mask (shaft axis) and the distal end (wrist, jaws).
    -> (list of K tensors, list of Observations, list of windows)."""
    Ks, obs, wins = [], [], []
    px = mask_pixels(mask)
    for win, size in ((mask_window(mask, margin=1.1, pixels=px), full_size), (distal_window(mask, pixels=px), distal_size)):
        o, K, _ = make_observation(camera, mask, image, win, size, dtype)
        if parts is not None:
            x0, y0, w, h = win
            o.parts = torch.as_tensor(np.stack([crop_image(p.astype(np.float32), x0, y0, w, h, size, "area")
                                                for p in parts]), dtype=dtype)
        Ks.append(K)
        obs.append(o)
        wins.append(win)
    return Ks, obs, wins


def _float_image(image: np.ndarray) -> np.ndarray:
    """float32 in [0, 1] (uint8 images are scaled by 1/255)."""
    if image.dtype == np.uint8:
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    return image.astype(np.float32, copy=False)
