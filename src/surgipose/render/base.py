"""Renderer interface shared by all backends."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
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


def eliminate_offset(JtJ, Jtr, ext, prior: float, want_j: bool) -> float:
    """The outline's uniform outward offset d (px) as a nuisance of a Gauss-Newton pass: given the
    statistics ``ext`` = [J^T J_d (9), J_d^T J_d, J_d^T r] of its column, solve it with the state
    and eliminate it (Schur complement) under a prior of ``prior`` x its own information: JtJ and Jtr
    (with ``want_j``) become those of the state alone, in place.  Returns what the best d takes off
    the cost (<= 0, to first order)."""
    c, e = float(ext[9]), float(ext[10])
    if not c > 0:
        return 0.0
    b, D = ext[:9], c * (1.0 + prior)
    if want_j:
        JtJ -= np.outer(b, b) / D
        Jtr -= b * (e / D)
    return -e * e / D


class Renderer(Protocol):
    """render(T_camera_shaft (B,4,4), q (B,3), K (B,3,3) or (3,3), (H, W)) -> RenderOutput.

    Gradients flow to T_camera_shaft, q (and K).  Articulation is exact: every link's geometry
    moves rigidly with its FK transform T_shaft_link(q)."""

    def render(self, T_camera_shaft: torch.Tensor, q: torch.Tensor, K: torch.Tensor,
               size: tuple[int, int], settings: RenderSettings | None = None) -> RenderOutput: ...
