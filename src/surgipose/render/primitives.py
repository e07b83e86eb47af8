"""Analytic round-cone ("tapered capsule") renderer: the fast differentiable backend.

Each geometry link of a :class:`~surgipose.tool.ToolModel` is approximated by a few round cones
(segment a-b in the link frame with radii ra, rb), fitted automatically to the link's mesh
(:mod:`surgipose.render.fit`).  Every primitive moves rigidly with its link's FK transform, so
articulation is exact.  Per pixel ray d (unit, camera frame) and primitive:

* closest segment parameter s (closed form, clamped to [0, 1]), closest point c = a + s(b - a),
  ray depth t = d.c, ray distance dist = |c - t d|, radius r = ra + s (rb - ra);
* signed image-plane distance e = (r - dist) f / t (pixels) -> coverage alpha_i = sigmoid(e / sigma);
* front-surface depth z_i = t - sqrt(r^2 - dist^2) (smoothed), shading 1 - (dist/r)^2 (headlight);
* silhouette alpha = 1 - prod(1 - alpha_i); visibility weights W_i = softmax over
  (log alpha_i - z_i / tau) resolve occlusion between parts; per-part alpha = alpha * sum_{i in part} W_i;
  rgb = alpha * sum W_i shade_i albedo_i; depth = sum W_i z_i d_z.

Two implementations of exactly this model: ``"torch"`` (autograd; CPU or CUDA, any batch) and
``"numba"`` (CPU kernels with a hand-written backward, per-row footprint culling and a one-pass
Gauss-Newton kernel; the real-time path on a laptop CPU).  Their values and gradients agree (tests/test_render_primitives.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..tool.model import PARTS, ToolModel
from .base import RenderOutput, RenderSettings

AMBIENT = 0.35
N_PARTS = len(PARTS)


@dataclass
class PrimitiveSet:
    """Round cones attached to links: all arrays indexed by primitive."""

    links: list[str]          # link name per primitive
    a: np.ndarray             # (P, 3) segment start, link frame
    b: np.ndarray             # (P, 3) segment end, link frame
    ra: np.ndarray            # (P,)
    rb: np.ndarray            # (P,)
    part: np.ndarray          # (P,) index into PARTS
    color: np.ndarray         # (P, 3) albedo

    def __len__(self):
        return len(self.links)

    def to_dict(self) -> dict:
        return {"links": list(self.links), "a": self.a.tolist(), "b": self.b.tolist(), "ra": self.ra.tolist(),
                "rb": self.rb.tolist(), "part": self.part.tolist(), "color": self.color.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "PrimitiveSet":
        return cls(list(d["links"]), np.asarray(d["a"], float), np.asarray(d["b"], float), np.asarray(d["ra"], float),
                   np.asarray(d["rb"], float), np.asarray(d["part"], int), np.asarray(d["color"], float))


def pixel_rays(K: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Unit ray directions (B, H, W, 3) through pixel centres (integer coordinates) of intrinsics K (B,3,3)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype, device=K.device),
                          torch.arange(W, dtype=K.dtype, device=K.device), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)                       # (H, W, 3)
    d = torch.einsum("bij,hwj->bhwi", torch.linalg.inv(K), pix)
    return d / d.norm(dim=-1, keepdim=True)


class PrimitiveRenderer:
    """Renderer backend over a :class:`PrimitiveSet` (see module docstring)."""

    def __init__(self, model: ToolModel, prims: PrimitiveSet, backend: str = "auto"):
        self.model = model
        self.prims = prims
        if backend == "auto":
            backend = "numba" if _numba_available() else "torch"
        if backend not in ("torch", "numba"):
            raise ValueError(f"unknown primitive backend '{backend}' (torch | numba)")
        self.backend = backend
        self._links = sorted(set(prims.links))
        self._link_index = np.array([self._links.index(l) for l in prims.links])
        self._cache = {}

    def _consts(self, dtype, device):
        key = (dtype, str(device))
        if key not in self._cache:
            f = lambda x: torch.as_tensor(x, dtype=dtype, device=device)
            self._cache[key] = dict(a=f(self.prims.a), b=f(self.prims.b), ra=f(self.prims.ra), rb=f(self.prims.rb),
                                    color=f(self.prims.color), part=torch.as_tensor(self.prims.part, device=device),
                                    li=torch.as_tensor(self._link_index, device=device))
        return self._cache[key]

    def primitives_camera(self, T_camera_shaft: torch.Tensor, q: torch.Tensor):
        """Segment endpoints in the camera frame: a, b (B, P, 3), radii (P,)."""
        c = self._consts(T_camera_shaft.dtype, T_camera_shaft.device)
        fk = self.model.fk(q, links=self._links)
        T_cl = torch.stack([T_camera_shaft @ fk[l] for l in self._links], 1)   # (B, L, 4, 4)
        Tp = T_cl[:, c["li"]]                                                    # (B, P, 4, 4)
        a = (Tp[..., :3, :3] @ c["a"][..., None])[..., 0] + Tp[..., :3, 3]
        b = (Tp[..., :3, :3] @ c["b"][..., None])[..., 0] + Tp[..., :3, 3]
        return a, b, c["ra"], c["rb"]

    def render(self, T_camera_shaft, q, K, size, settings: RenderSettings | None = None) -> RenderOutput:
        s = settings or RenderSettings()
        T_camera_shaft = torch.as_tensor(T_camera_shaft)
        dtype, device = T_camera_shaft.dtype, T_camera_shaft.device
        if T_camera_shaft.ndim == 2:
            T_camera_shaft = T_camera_shaft[None]
        B = T_camera_shaft.shape[0]
        q = torch.as_tensor(q, dtype=dtype, device=device).expand(B, 3)
        K = torch.as_tensor(K, dtype=dtype, device=device)
        K = K.expand(B, 3, 3) if K.ndim == 2 else K
        H, W = size
        if self.backend == "numba" and device.type == "cpu":
            # one fused step (numpy FK + kernels + hand-written chain rule); outputs not wanted are not computed
            from ._numba_kernels import PosedRenderFn

            alpha, parts, rgb, depth = PosedRenderFn.apply(T_camera_shaft.contiguous(), q.contiguous(), K,
                                                           self._posed_consts(), int(H), int(W), s.sigma_px,
                                                           s.depth_tau, s.want_parts, s.want_rgb, s.want_depth,
                                                           float(s.tail))
        else:
            a, b, ra, rb = self.primitives_camera(T_camera_shaft, q)
            c = self._consts(dtype, device)
            f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
            alpha, parts, rgb, depth = render_torch(a, b, ra, rb, K, f, c["color"], c["part"], H, W, s.sigma_px, s.depth_tau)
        return RenderOutput(alpha, parts if s.want_parts else None, rgb if s.want_rgb else None,
                            depth if s.want_depth else None)

    @property
    def has_gauss_newton(self) -> bool:
        return self.backend == "numba"

    @property
    def has_silhouette_scores(self) -> bool:
        return self.backend == "numba"

    def silhouette_scores(self, T_camera_shaft, q, K, mask, valid, w_sil: float, w_mse: float,
                          settings: RenderSettings | None = None) -> torch.Tensor:
        """Forward-only silhouette loss of B states against one mask (H, W), as ``loss_terms`` /
        ``total_loss`` give it for their render with ``settings`` (its sigma and tail) and weights
        w_sil (1 - soft IoU) and w_mse (squared difference) -- but in one kernel pass that never stores
        the B images (numba backend; CPU tensors) -> (B,) float64."""
        from ._numba_kernels import silhouette_scores

        s = settings or RenderSettings()
        T = torch.as_tensor(T_camera_shaft, dtype=torch.float64).reshape(-1, 4, 4)
        B = T.shape[0]
        q = torch.as_tensor(q, dtype=torch.float64).expand(B, 3)
        K = torch.as_tensor(K, dtype=torch.float64)
        K = K.expand(B, 3, 3) if K.ndim == 2 else K
        m = torch.as_tensor(mask).double().numpy()
        v = np.ones_like(m) if valid is None else torch.as_tensor(valid).double().numpy()
        return torch.from_numpy(silhouette_scores(T.contiguous(), q.contiguous(), K.contiguous(), self._posed_consts(),
                                                  m, v, s.sigma_px, float(s.tail), float(w_sil), float(w_mse)))

    def gauss_newton(self, T0, q0, K, mask, tgt_rgb, valid, w_sil: float, w_rgb: float, want_j: bool = True,
                     sigma_px: float = 0.7, depth_tau: float = 0.5e-3, terms: dict | None = None,
                     offset_prior: float | None = None):
        """Normal equations of the pixel residuals w_sil * valid * (alpha - mask) and w_rgb * valid *
        (rgb - tgt_rgb) for ONE state, w.r.t. the increment x = [omega (3), dt (3), dq (3)] with
        R = exp(omega) R0, t = t0 + dt, q = q0 + dq (the Levenberg-Marquardt parameterisation), in one
        kernel pass (numba backend).  ``offset_prior`` (silhouette alone; None: off): the outline's
        uniform offset is a nuisance (:func:`~surgipose.render.base.eliminate_offset`), the cost is the
        one at its best value, and what it took off is added to ``terms["offset"]``.
        Returns (JtJ (9, 9), Jtr (9,), cost, alpha (H, W)) as numpy."""
        JtJ, Jtr, cost, alpha, off = self._pass(np.asarray(T0, float).reshape(1, 4, 4), np.asarray(q0, float).reshape(1, 3),
                                                K, mask, tgt_rgb, valid, w_sil, w_rgb, want_j, sigma_px, depth_tau,
                                                offset_prior)
        if off is not None and terms is not None:
            terms["offset"] = terms.get("offset", 0.0) + float(off[0])
        return JtJ[0], Jtr[0], float(cost[0]), alpha[0]

    def gauss_newton_batch(self, T0, q0, K, mask, tgt_rgb, valid, w_sil: float, w_rgb: float, want_j: bool = True,
                           sigma_px: float = 0.7, depth_tau: float = 0.5e-3):
        """:meth:`gauss_newton` for B states ``T0`` (B, 4, 4), ``q0`` (B, 3) against one observation in
        one parallel kernel pass -> (JtJ (B, 9, 9), Jtr (B, 9), cost (B,), alpha (B, H, W))."""
        return self._pass(T0, q0, K, mask, tgt_rgb, valid, w_sil, w_rgb, want_j, sigma_px, depth_tau, None)[:4]

    supports_offset = True

    def _pass(self, T0, q0, K, mask, tgt_rgb, valid, w_sil, w_rgb, want_j, sigma_px, depth_tau, offset_prior):
        """The kernel pass (:func:`~surgipose.render._numba_kernels.gauss_newton_pass`): its four outputs and
        what the offset took off each state's cost (None without ``offset_prior``)."""
        from ._numba_kernels import gauss_newton_pass

        model, links, li, a_l, b_l, RA, RB, col, _ = self._posed_consts()
        return gauss_newton_pass(model, links, li, a_l, b_l, RA, RB, col, np.asarray(T0, float).reshape(-1, 4, 4),
                                 np.asarray(q0, float).reshape(-1, 3), np.asarray(K, float).reshape(3, 3),
                                 np.asarray(mask, float), None if tgt_rgb is None else np.asarray(tgt_rgb, float),
                                 np.asarray(valid, float), float(w_sil), float(w_rgb), bool(want_j),
                                 float(sigma_px), float(depth_tau), offset_prior)

    def _posed_consts(self):
        if "posed" not in self._cache:
            p = self.prims
            f = lambda x: np.ascontiguousarray(x, dtype=np.float64)
            self._cache["posed"] = (self.model, self._links, self._link_index, f(p.a), f(p.b), f(p.ra), f(p.rb),
                                    f(p.color), np.asarray(p.part, dtype=np.int64))
        return self._cache["posed"]


def render_torch(a, b, ra, rb, K, f, color, part, H, W, sigma, tau):
    """Reference implementation (autograd).  a, b: (B,P,3); ra, rb: (P,) or (B,P); K: (B,3,3); f: (B,)."""
    B, P, _ = a.shape
    d = pixel_rays(K, H, W).reshape(B, -1, 1, 3)                   # (B, N, 1, 3)
    A, U = a[:, None], (b - a)[:, None]                              # (B, 1, P, 3)
    da, du = (d * A).sum(-1), (d * U).sum(-1)                        # (B, N, P)
    aa, au, uu = (A * A).sum(-1), (A * U).sum(-1), (U * U).sum(-1)   # (B, 1, P)
    den = uu - du * du
    s = ((da * du - au) / den.clamp_min(1e-18)).clamp(0.0, 1.0)
    t = da + s * du
    dist2 = (aa + 2 * s * au + s * s * uu - t * t).clamp_min(1e-18)
    dist = dist2.sqrt()
    ra_, rb_ = (ra if ra.ndim == 2 else ra[None])[:, None], (rb if rb.ndim == 2 else rb[None])[:, None]
    r = ra_ + s * (rb_ - ra_)
    tpos = t.clamp_min(1e-6)
    e = (r - dist) * f[:, None, None] / tpos
    al = torch.sigmoid(e / sigma) * (t > 1e-6)
    eta = (0.2 * r) ** 2
    h2 = (r * r - dist2).clamp_min(0.0)
    z = t - (h2 + eta).sqrt()
    shade = AMBIENT + (1 - AMBIENT) * (1 - (dist2 / (r * r)).clamp(max=1.0))
    alpha = 1 - torch.prod(1 - al, dim=-1)
    # occlusion: the most-covering primitive sets the reference depth (not differentiated); nearer
    # primitives gain at most e^3, so a faint nearer tail cannot take over the colour
    zref = z.gather(-1, al.argmax(-1, keepdim=True)).detach()
    w = al * torch.exp(-(z - zref).clamp_min(-3 * tau) / tau)
    Wn = w / (w.sum(-1, keepdim=True) + 1e-3)   # 1e-3: background weight, keeps empty pixels well-conditioned
    onehot = torch.nn.functional.one_hot(part.long(), N_PARTS).to(a.dtype)   # (P, 4)
    parts = alpha[..., None] * (Wn @ onehot)                          # (B, N, 4)
    rgb = alpha[..., None] * ((Wn * shade) @ color)                   # (B, N, 3)
    dz = d[..., 0, 2]
    depth = (Wn * z).sum(-1) * dz
    return (alpha.reshape(B, H, W), parts.permute(0, 2, 1).reshape(B, N_PARTS, H, W), rgb.reshape(B, H, W, 3),
            depth.reshape(B, H, W))


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401

        return True
    except ImportError:
        return False
