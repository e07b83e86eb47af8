"""Render-and-compare objective: the seed paper's RGB loss plus silhouette, part and prior terms.

All terms are per hypothesis (B,), pixel-averaged over the valid part of the crop, so hypotheses
near the camera (which cover more pixels) are not favoured.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as Fnn

from .render.base import RenderSettings


@dataclass
class LossWeights:
    rgb: float = 1.0            # alpha (1 - SSIM) + (1 - alpha) MSE on the segmented RGB crop
    ssim_alpha: float = 0.8
    silhouette: float = 1.0     # 1 - soft IoU with the observed mask
    mask_mse: float = 1.0       # pixel-averaged squared silhouette difference
    parts: float = 0.0          # per-part soft IoU when part masks are given
    prior: float = 0.0          # squared deviation from the previous frame's state (set by the tracker)


@dataclass
class Observation:
    """One crop: mask (H,W) float, rgb (H,W,3) float in [0,1] or None, valid (H,W) (inside the image)."""

    mask: torch.Tensor
    rgb: torch.Tensor | None = None
    valid: torch.Tensor | None = None
    parts: torch.Tensor | None = None      # (4, H, W) part masks, optional


def _gauss_window(size=7, sigma=1.5, dtype=torch.float32, device="cpu"):
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    g = g / g.sum()
    return g


def ssim_map(x: torch.Tensor, y: torch.Tensor, size: int = 7) -> torch.Tensor:
    """SSIM per pixel for (B, C, H, W) images in [0, 1] (separable Gaussian window)."""
    C = x.shape[1]
    g = _gauss_window(size, 1.5, x.dtype, x.device)
    wx = g.view(1, 1, 1, -1).repeat(C, 1, 1, 1)
    wy = g.view(1, 1, -1, 1).repeat(C, 1, 1, 1)
    pad = size // 2

    def blur(z):
        z = Fnn.conv2d(Fnn.pad(z, (pad, pad, 0, 0), mode="replicate"), wx, groups=C)
        return Fnn.conv2d(Fnn.pad(z, (0, 0, pad, pad), mode="replicate"), wy, groups=C)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


def loss_terms(render, obs: Observation, w: LossWeights) -> dict[str, torch.Tensor]:
    """Per-hypothesis terms (B,).  ``render``: RenderOutput with alpha (B,H,W) [and rgb (B,H,W,3)]."""
    a = render.alpha
    m = obs.mask.to(a.dtype).expand_as(a)
    v = obs.valid.to(a.dtype).expand_as(a) if obs.valid is not None else torch.ones_like(a)
    npx = v.sum((1, 2)).clamp_min(1.0)
    out = {}
    inter = (a * m * v).sum((1, 2))
    union = ((a + m - a * m) * v).sum((1, 2)).clamp_min(1e-6)
    out["silhouette"] = 1.0 - inter / union
    out["mask_mse"] = (((a - m) ** 2) * v).sum((1, 2)) / npx
    if w.rgb > 0 and obs.rgb is not None and render.rgb is not None:
        target = (obs.rgb.to(a.dtype) * obs.mask.to(a.dtype)[..., None]).expand_as(render.rgb)
        x = render.rgb.permute(0, 3, 1, 2)
        y = target.permute(0, 3, 1, 2)
        mse = (((x - y) ** 2).mean(1) * v).sum((1, 2)) / npx
        ss = (ssim_map(x, y).mean(1) * v).sum((1, 2)) / npx
        out["rgb"] = w.ssim_alpha * (1 - ss) + (1 - w.ssim_alpha) * mse
    if w.parts > 0 and obs.parts is not None and render.part_alpha is not None:
        pa, pm = render.part_alpha, obs.parts.to(a.dtype).expand_as(render.part_alpha)
        i = (pa * pm * v[:, None]).sum((2, 3))
        u = ((pa + pm - pa * pm) * v[:, None]).sum((2, 3)).clamp_min(1e-6)
        present = (pm.sum((2, 3)) > 4).to(a.dtype)
        out["parts"] = ((1 - i / u) * present).sum(1) / present.sum(1).clamp_min(1)
    return out


def total_loss(terms: dict[str, torch.Tensor], w: LossWeights) -> torch.Tensor:
    tot = 0.0
    for k, val in terms.items():
        tot = tot + getattr(w, k, 0.0) * val
    return tot


def hard_iou(renderer, T, q, K, obs: Observation) -> float:
    """IoU of the rendered silhouette (alpha > 0.5) with the observed mask (> 0.5) over valid pixels:
    the tracker's resolution-independent quality number."""
    with torch.no_grad():
        out = renderer.render(T.reshape(1, 4, 4), q.reshape(1, 3), K, tuple(obs.mask.shape),
                              RenderSettings(want_rgb=False, want_parts=False, want_depth=False))
        return hard_iou_of(out.alpha[0], obs)


def hard_iou_of(alpha: torch.Tensor, obs: Observation) -> float:
    """IoU of a rendered silhouette (H, W) thresholded at 0.5 with the observed mask over valid pixels."""
    arr = lambda x: x.detach().cpu().numpy()
    return hard_iou_arrays(arr(alpha), arr(obs.mask), None if obs.valid is None else arr(obs.valid))


def hard_iou_arrays(alpha: np.ndarray, mask: np.ndarray, valid: np.ndarray | None = None) -> float:
    """:func:`hard_iou_of` on numpy arrays: alpha and mask thresholded at 0.5, over the pixels where
    ``valid`` (bool, or > 0.5; None: all)."""
    a, m = alpha > 0.5, mask > 0.5
    if valid is not None:
        v = valid > 0.5
        a, m = a & v, m & v
    u = int(np.count_nonzero(a | m))
    return int(np.count_nonzero(a & m)) / u if u > 0 else 0.0
