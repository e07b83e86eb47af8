"""Differentiable tool renderers (separate from the estimator).

One interface (:class:`surgipose.render.base.Renderer`), batched over hypotheses:
pose T_camera_shaft (B,4,4) + joints q (B,3) + intrinsics K (B,3,3) + image size -> RenderOutput
with silhouette alpha, per-part alpha (shaft / wrist / jaw_1 / jaw_2), shaded RGB and depth.
"""
from .base import RenderOutput, Renderer, RenderSettings

__all__ = ["RenderOutput", "Renderer", "RenderSettings"]


def kernels_compiled() -> int:
    """How many numba kernel specialisations this process compiled instead of loading them from
    numba's cache (non-zero on a fresh install's first run, whose timings then include ~40 s of
    compilation)."""
    import sys

    import numba

    n = 0
    for name in ("surgipose.render._numba_kernels", "surgipose.render._mesh_kernels"):
        mod = sys.modules.get(name)
        for obj in vars(mod).values() if mod is not None else ():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                n += sum(obj.stats.cache_misses.values())
    return n
