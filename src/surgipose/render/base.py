"""Renderer interface shared by all backends."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from ..tool.model import PARTS


@dataclass
class RenderSettings:
    sigma_px: float = 0.7            # soft-edge width of silhouettes (pixels)
    depth_tau: float = 0.5e-3        # metres; depth softness for occlusion between parts
    want_rgb: bool = True
    want_parts: bool = True
    want_depth: bool = True
    tail: float = 0.0                # soft-edge coverage below this is dropped (0: all of it, to the kernels' own
                                     # cut); > 0: silhouette only and no gradient (the numba round-cone kernels; the
                                     # coarse search scores with 1e-3: far smaller footprints), ignored elsewhere


@dataclass
class RenderOutput:
    alpha: torch.Tensor              # (B, H, W) silhouette coverage in [0, 1]
    part_alpha: torch.Tensor | None  # (B, len(PARTS), H, W), visible coverage of each part
    rgb: torch.Tensor | None         # (B, H, W, 3) shaded colour over a black background
    depth: torch.Tensor | None       # (B, H, W) metres along the camera z axis (0 where empty)

    parts = PARTS


class Renderer(Protocol):
    """render(T_camera_shaft (B,4,4), q (B,3), K (B,3,3) or (3,3), (H, W)) -> RenderOutput.

    Gradients flow to T_camera_shaft, q (and K).  Articulation is exact: every link's geometry
    moves rigidly with its FK transform T_shaft_link(q)."""

    def render(self, T_camera_shaft: torch.Tensor, q: torch.Tensor, K: torch.Tensor,
               size: tuple[int, int], settings: RenderSettings | None = None) -> RenderOutput: ...
