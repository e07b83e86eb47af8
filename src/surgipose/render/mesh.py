"""Exact-mesh renderer: the tool's own (decimated) link meshes, rasterised, with analytic derivatives.

Where the round-cone model (:mod:`surgipose.render.primitives`) is an approximation fitted to the
meshes, this backend draws the meshes themselves, each link moved rigidly by its FK transform, so
the silhouette is the model's up to decimation (``max_faces`` per link) and supersampling.

* **Coverage**: the silhouette is filled into an S x S supersampled buffer per pixel (cell centres
  are the sample points; S = 4 by default) -- a box-filtered hard silhouette, no blur and no
  soft-edge bias.  It is filled from the winding number of the drawn triangles' boundary (the
  outline and chunk seams, a few thousand edges), which gives the same cells as filling every
  triangle at about half the cost.  Per-part coverage, depth and headlight-shaded colour come from a
  z-buffer over the same cells, every triangle drawn (no gradient).
* **Derivatives** (of the silhouette): edge sampling of the outline, see
  :mod:`surgipose.render._mesh_kernels`.  They are exact for the box-filtered coverage up to the
  sampling of the outline (one sample per cell of length), and visibility at occlusion boundaries is
  resolved in the buffer.  ``render`` is a torch autograd function (gradients of ``alpha`` to
  ``T_camera_shaft`` and ``q``); ``gauss_newton`` gives the normal equations of the silhouette
  residuals for :func:`surgipose.refine.refine_lm` in one pass.

CPU only (numba); on CUDA tensors the inputs are moved to the CPU and the outputs back.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import np_skew
from ..tool.model import PARTS, ToolModel
from . import _mesh_kernels as mk
from .base import RenderOutput, RenderSettings, eliminate_offset

AMBIENT = 0.35


@dataclass
class MeshSet:
    """All geometry links' meshes in one indexed set (link frames)."""

    links: list[str]          # geometry links
    verts: np.ndarray         # (V, 3) in the frame of link vlink
    vlink: np.ndarray         # (V,) index into links
    faces: np.ndarray         # (F, 3) vertex indices
    face_part: np.ndarray     # (F,) index into PARTS
    face_color: np.ndarray    # (F, 3) albedo
    face_cull: np.ndarray     # (F,) uint8: part of a closed, consistently wound mesh (back faces need no drawing)
    edges: np.ndarray         # (E, 2) unique edges
    opp: np.ndarray           # (E, 2) vertex opposite the edge in its two triangles; -1 open, -2 non-manifold

    chunk_faces: np.ndarray   # (C + 1,) face offsets of the spatial chunks (faces are stored chunk by chunk)
    chunk_edges: np.ndarray   # (C + 1,) edge offsets (an edge belongs to the chunk of one of its triangles)
    chunk_link: np.ndarray    # (C,) link index
    chunk_center: np.ndarray  # (C, 3) bounding sphere of the chunk's vertices, link frame
    chunk_radius: np.ndarray  # (C,)
    face_edge: np.ndarray     # (F, 3) the edge from vertex k to vertex k + 1 of each triangle
    face_edge_sign: np.ndarray  # (F, 3) int8: +1 where that runs edges[e, 0] -> edges[e, 1], -1 the other way
    edge_face: np.ndarray     # (E, 2) the two triangles of a manifold edge (-1: none)
    edge_face_sign: np.ndarray  # (E, 2) int8: +1 where that triangle runs edges[e, 0] -> edges[e, 1]

    @classmethod
    def from_model(cls, model: ToolModel, max_faces: int | None = 6000, chunk: int = 256) -> "MeshSet":
        """Shaft links are used as they are (quadric decimation bends long tubes by millimetres);
        the other links are decimated to at most ``max_faces`` each (``None``: all exact).  Faces are
        grouped into spatial chunks of at most ``chunk`` triangles, culled as a whole when their
        bounding sphere is outside the crop (most of a long shaft is)."""
        acc = {k: [] for k in ("verts", "vlink", "faces", "fpart", "fcol", "fcull", "edges", "opp", "cf", "ce", "cl",
                               "cc", "cr", "fe", "fes", "ef", "efs")}
        nv = nf = ne = 0
        links = list(model.geometry_links)
        for li, ln in enumerate(links):
            m = model.link_mesh(ln, None if model.link_parts[ln] == "shaft" else max_faces).copy()
            cull = _closed_outward(m)        # before merging: touching pieces merge into non-manifold edges
            m.merge_vertices(merge_tex=True, merge_norm=True)
            m.remove_unreferenced_vertices()
            v = np.asarray(m.vertices, float)
            f = np.asarray(m.faces, dtype=np.int64)
            groups = _kd_split(v[f].mean(1), np.arange(len(f)), chunk)
            f = f[np.concatenate(groups)]
            bounds = np.cumsum([0] + [len(g) for g in groups])
            face_chunk = np.repeat(np.arange(len(groups)), np.diff(bounds))
            e, o, ef = _edges_with_opposites(f)
            ec = face_chunk[ef]
            order = np.argsort(ec, kind="stable")
            e, o, ec = e[order], o[order], ec[order]
            fe, fes = _face_edges(f, e)
            ef, efs = _edge_faces(fe, fes, len(e))
            acc["fe"].append(fe + ne)
            acc["fes"].append(fes)
            acc["ef"].append(np.where(ef >= 0, ef + nf, -1))
            acc["efs"].append(efs)
            for c in range(len(groups)):
                pts = v[np.unique(f[bounds[c]:bounds[c + 1]])]
                ctr = 0.5 * (pts.min(0) + pts.max(0))
                acc["cc"].append(ctr)
                acc["cr"].append(float(np.linalg.norm(pts - ctr, axis=1).max()))
                acc["cl"].append(li)
                acc["cf"].append(nf + bounds[c])
                acc["ce"].append(ne + int(np.searchsorted(ec, c)))
            acc["verts"].append(v)
            acc["vlink"].append(np.full(len(v), li))
            acc["faces"].append(f + nv)
            acc["edges"].append(e + nv)
            acc["opp"].append(np.where(o >= 0, o + nv, o))
            acc["fpart"].append(np.full(len(f), PARTS.index(model.link_parts[ln])))
            acc["fcol"].append(np.broadcast_to(model.link_color(ln), (len(f), 3)))
            acc["fcull"].append(np.full(len(f), cull, np.uint8))
            nv, nf, ne = nv + len(v), nf + len(f), ne + len(e)
        cat = lambda k, dt: np.ascontiguousarray(np.concatenate(acc[k]), dtype=dt)
        # int32 vertex / face / edge indices: half the memory traffic of the per-crop passes
        return cls(links, cat("verts", np.float64), cat("vlink", np.int32), cat("faces", np.int32),
                   cat("fpart", np.int64), cat("fcol", np.float64), cat("fcull", np.uint8), cat("edges", np.int32),
                   cat("opp", np.int32),
                   np.array(acc["cf"] + [nf], np.int64), np.array(acc["ce"] + [ne], np.int64),
                   np.array(acc["cl"], np.int64), np.array(acc["cc"], np.float64), np.array(acc["cr"], np.float64),
                   cat("fe", np.int32), cat("fes", np.int8), cat("ef", np.int32), cat("efs", np.int8))

    def visible_chunks(self, Tcl: np.ndarray, K: np.ndarray, H: int, W: int) -> np.ndarray:
        """Chunks whose bounding sphere may reach the H x W crop of intrinsics K (Tcl: (L, 3, 4) camera <- link)."""
        out = np.empty(len(self.chunk_link), np.uint8)
        mk.visible_chunks(np.ascontiguousarray(Tcl), self.chunk_link, self.chunk_center, self.chunk_radius,
                          np.ascontiguousarray(K, dtype=float), H, W, out)
        return out.view(np.bool_)


def _closed_outward(m) -> bool:
    """Every component closed and wound with outward normals (so back faces may be culled)."""
    try:
        return bool(m.is_watertight and m.is_winding_consistent and m.volume > 0)
    except Exception:                 # noqa: BLE001 - any doubt: draw both sides
        return False


def _kd_split(pts: np.ndarray, idx: np.ndarray, leaf: int) -> list:
    """Index groups of at most ``leaf`` points by recursive median splits along the widest axis."""
    if len(idx) <= leaf:
        return [idx]
    p = pts[idx]
    ax = int(np.argmax(p.max(0) - p.min(0)))
    order = idx[np.argsort(p[:, ax], kind="stable")]
    h = len(order) // 2
    return _kd_split(pts, order[:h], leaf) + _kd_split(pts, order[h:], leaf)


def _face_edges(faces: np.ndarray, edges: np.ndarray):
    """For each triangle's edge from vertex k to k + 1: its index in ``edges`` ((E, 2) sorted pairs that
    hold every edge of ``faces``) and +1 / -1 where the triangle runs it from edges[e, 0] to edges[e, 1]
    / the other way -> ((F, 3), (F, 3) int8)."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    n = int(max(faces.max(), edges.max())) + 1
    key = np.minimum(a, b) * n + np.maximum(a, b)
    ekey = edges[:, 0] * n + edges[:, 1]
    order = np.argsort(ekey, kind="stable")
    pos = np.minimum(np.searchsorted(ekey[order], key), len(order) - 1)
    if np.any(ekey[order][pos] != key):
        raise ValueError("a triangle edge is missing from the edge list")
    return order[pos].reshape(-1, 3), np.where(a < b, 1, -1).astype(np.int8).reshape(-1, 3)


def _edge_faces(face_edge: np.ndarray, face_edge_sign: np.ndarray, n_edges: int):
    """The first two triangles of each edge and the way each runs it (:func:`_face_edges`) ->
    ((E, 2) triangle indices, -1 where there is none; (E, 2) int8 signs, 0 there)."""
    flat = face_edge.reshape(-1)
    order = np.argsort(flat, kind="stable")
    start = np.searchsorted(flat[order], np.arange(n_edges))
    count = np.bincount(flat, minlength=n_edges)
    ef, efs = np.full((n_edges, 2), -1, np.int64), np.zeros((n_edges, 2), np.int8)
    for k in range(2):
        has = count > k
        at = order[start[has] + k]
        ef[has, k] = at // 3
        efs[has, k] = face_edge_sign.reshape(-1)[at]
    return ef, efs


def _edges_with_opposites(faces: np.ndarray):
    """Unique undirected edges of a triangle list, the opposite vertex in (up to) two triangles and
    the index of one triangle of each edge."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    o = faces[:, [2, 0, 1]].reshape(-1)
    e = np.sort(e, axis=1)
    uniq, inv, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    opp = np.full((len(uniq), 2), -1, dtype=np.int64)
    opp[:, 0] = o[order[start]]
    two = counts >= 2
    opp[two, 1] = o[order[start[two] + 1]]
    opp[counts > 2, 1] = -2
    return uniq, opp, order[start] // 3


class MeshRenderer:
    """Renderer backend over the tool's link meshes (see module docstring)."""

    has_gauss_newton = True
    gauss_newton_colour = False       # the normal equations cover the silhouette only

    def __init__(self, model: ToolModel, meshes: MeshSet | None = None, supersample: int = 4,
                 max_faces: int | None = 6000):
        self.model = model
        self.meshes = meshes or MeshSet.from_model(model, max_faces)
        if supersample < 1:
            raise ValueError("supersample must be >= 1")
        self.S = int(supersample)
        self.backend = "mesh"
        self._memo = None
        self._gn_scratch = {}     # (H, W) -> Gauss-Newton scratch buffers, kept zero between calls
        self._fill_scratch = {}   # (H, W) -> winding-fill accumulator and row spans, accumulator kept zero
        ms = self.meshes          # the silhouette fill's chain scratch: coefficients (kept zero), edges, their coefficients,
        self._chain = (np.zeros(len(ms.edges), np.int32), np.empty(len(ms.edges), np.int32),   # and end points
                       np.empty(len(ms.edges), np.int32), np.empty((len(ms.edges), 4)))
        self._all_chunks = np.ones(len(ms.chunk_link), np.uint8)
        self._topo = None         # (state key, its triangle signs and outline chain): shared by its crops
        self._edge_fold = mk.edge_folds(ms.opp, ms.edge_face_sign)   # the outline sampling's fold test
        self._drawn = {}          # the last two silhouettes gauss_newton drew: (state, K, H, W) -> pose and raster
        if meshes is None:
            self._cull_open_links()

    def _cull_open_links(self, n_views: int = 16, size: int = 96, tol: float = 5e-4):
        """Back-face culling for the links that are not closed surfaces but whose silhouette it barely
        changes (CAD meshes with outward normals and small openings, e.g. the dvrk_model wrist, jaws
        and shaft): coverage within ``tol`` of the silhouette area in each of ``n_views`` random close
        views.  It halves their rasterisation."""
        from .fit import random_views

        ms = self.meshes
        face_link = ms.chunk_link[np.repeat(np.arange(len(ms.chunk_link)), np.diff(ms.chunk_faces))]
        st = RenderSettings(want_parts=False, want_rgb=False, want_depth=False)
        views = None
        for li in range(len(ms.links)):
            sel = face_link == li
            if not sel.any() or ms.face_cull[sel].all():
                continue
            views = views or [(torch.tensor(T)[None], torch.tensor(q)[None], torch.tensor(K))
                              for T, q, K in random_views(self.model, n_views, size, seed=1)]
            base = [self.render(T, q, K, (size, size), st).alpha for T, q, K in views]
            ms.face_cull[sel] = 1
            self._topo = None     # the signs of a state depend on the culling
            if any(float((self.render(T, q, K, (size, size), st).alpha - a).abs().sum()) > tol * max(float(a.sum()), 1.0)
                   for (T, q, K), a in zip(views, base)):
                ms.face_cull[sel] = 0
                self._topo = None

    # -------------------------------------------------------------- posing
    def _pose(self, T: np.ndarray, q: np.ndarray, K: np.ndarray, H: int, W: int):
        """One state: camera-frame vertices X (V, 3), projections uvz (V, 3) with crop intrinsics K and
        the same in supersampled cell coordinates xyz (:func:`mk.transform`), the per-link twists
        tw (L, 9, 6): dX/dx_c = omega_c x X + v_c for the increment x = [omega, dt, dq] of
        :func:`surgipose.refine.refine_lm` (R = Exp(omega) R0, t = t0 + dt), and which chunks may be
        seen in the H x W crop -> (X, uvz, xyz, tw, vis)."""
        ms = self.meshes
        key = (T.tobytes(), q.tobytes())
        uvz, xyz = np.empty((len(ms.verts), 3)), np.empty((len(ms.verts), 3))
        K = np.ascontiguousarray(K, dtype=float)
        if self._memo is not None and self._memo[0] == key:     # the other crop of the same state
            Tcl, tw, X = self._memo[1]
            mk.project(X, K, self.S, uvz, xyz)
        else:
            T_sl, screws = self.model.fk_links_jac(q[None], ms.links)
            tw = ToolModel.increment_twists(T[:3, :3], T[:3, 3], screws, len(ms.links))
            Tcl = np.ascontiguousarray((T @ T_sl[0])[:, :3, :])
            X = np.empty((len(ms.verts), 3))
            mk.transform(ms.verts, ms.vlink, Tcl, K, self.S, X, uvz, xyz)
            self._memo = (key, (Tcl, tw, X))      # X is only read (never written) by its users
        return X, uvz, xyz, tw, ms.visible_chunks(Tcl, K, H, W)

    def footprint(self, T_camera_shaft, q, K, H: int, W: int):
        """Pixel box (x0, y0, x1, y1), x1 / y1 exclusive, that holds the tool's silhouette in an H x W
        image of intrinsics K (the projections of all vertices in front of the camera, one pixel of
        margin), or None where none of it is in the image."""
        T = np.asarray(T_camera_shaft, float).reshape(4, 4)
        K = np.asarray(K, float).reshape(3, 3)
        _, uvz, _, _, _ = self._pose(T, np.asarray(q, float).reshape(3), K, H, W)
        uv = uvz[uvz[:, 2] > mk.ZNEAR, :2]
        if not len(uv):
            return None
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None

    def _signs(self, xyz, state=None):
        """All triangles' projected-area signs ``fs`` (:func:`mk.face_signs`) and the outline chain of
        the drawn ones (:func:`mk.chain_edges`: edge indices and coefficients) of the state whose cell
        coordinates are ``xyz``, for every chunk, not only a crop's: a chunk outside the crop adds closed loops outside it, which wind around
        none of its cells, so each crop's fill is the same.  None of it depends on the crop (its
        intrinsics scale and shift the image), so the crops of one state share it: ``state`` is the
        state's key (None: not kept) -> (fs, chain_e, chain_c)."""
        if state is not None and self._topo is not None and self._topo[0] == state:
            return self._topo[1]
        ms = self.meshes
        w, fs = np.empty(len(ms.faces), np.int8), np.empty(len(ms.faces), np.int8)
        mk.face_signs(xyz, ms.faces, ms.face_cull, ms.chunk_faces, self._all_chunks, w, fs)
        coef, ce, cc, _ = self._chain
        n = mk.chain_edges(w, ms.face_edge, ms.face_edge_sign, coef, ce, cc)
        topo = (fs, ce[:n].copy(), cc[:n].copy())
        if state is not None:
            self._topo = (state, topo)
        return topo

    def _raster(self, uvz, xyz, vis, H, W, full, state=None):
        """-> (cells covered, with ``full`` their depth and nearest triangle (else None), pixel
        coverage, the triangles' projected-area signs for :meth:`_samples`).  The silhouette alone is
        filled from the outline of the drawn triangles (:meth:`_signs`, :func:`mk.winding_fill`): the
        same cells as drawing every triangle, at about half the cost; ``state``: the key of the state,
        whose signs and outline the crops of that state share."""
        S, ms = self.S, self.meshes
        fs, chain_e, chain_c = self._signs(xyz, state)
        if full:
            buf = np.zeros((H * S, W * S), np.uint8)
            zbuf, fbuf = np.zeros((H * S, W * S)), np.zeros((H * S, W * S), np.int64)
            mk.raster(uvz, ms.faces, ms.face_cull, ms.chunk_faces, vis, H, W, S, buf, zbuf, fbuf)
            cov = np.empty((H, W))
            mk.coverage(buf, H, W, S, cov)
            return buf, zbuf, fbuf, cov, fs
        seg = self._chain[3]
        mk.chain_segments(chain_e, ms.edges, xyz, seg)
        scratch = self._fill_scratch.get((H, W))
        if scratch is None:
            scratch = self._fill_scratch[(H, W)] = (np.zeros((H * S, W * S), np.int16),
                                                    np.empty((H * S, 2), np.int64))
        buf = np.empty((H * S, W * S), np.uint8)
        cov = np.empty((H, W))
        mk.winding_fill(seg, chain_c, len(chain_e), H, W, S, *scratch, buf, cov)
        return buf, None, None, cov, fs

    def _samples(self, uvz, X, tw, vis, buf, H, W, K, fs, want_js=True):
        """Outline samples (:func:`mk.edge_samples`) of the state drawn into ``buf`` (``fs``: its
        triangles' area signs, from :meth:`_raster`; ``want_js`` False: their derivatives not written)."""
        cap = 64 * (H + W) * self.S
        ms = self.meshes
        while True:
            pix = np.empty(cap, np.int64)
            Js = np.empty((cap, 9))
            geo = np.empty((cap, 5))
            n = mk.edge_samples(uvz, X, ms.vlink, ms.edges, ms.opp, fs, ms.edge_face, self._edge_fold, ms.chunk_edges,
                                vis, buf, H, W, self.S, float(K[0, 0]), float(K[1, 1]), tw, pix, Js, geo, want_js)
            if n < cap:
                return n, pix, Js, geo
            cap *= 4

    def _face_rgb(self, X):
        """Albedo x headlight shading (ambient + |cos| between face normal and view ray) per face."""
        f = self.meshes.faces
        a, b, c = X[f[:, 0]], X[f[:, 1]], X[f[:, 2]]
        n = np.cross(b - a, c - a)
        ctr = (a + b + c) / 3
        cosv = np.abs((n * ctr).sum(1)) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(ctr, axis=1), 1e-30)
        return np.ascontiguousarray(self.meshes.face_color * (AMBIENT + (1 - AMBIENT) * cosv)[:, None])

    # -------------------------------------------------------------- interface
    def render(self, T_camera_shaft, q, K, size, settings: RenderSettings | None = None) -> RenderOutput:
        s = settings or RenderSettings()
        T = torch.as_tensor(T_camera_shaft)
        if T.ndim == 2:
            T = T[None]
        B = T.shape[0]
        q = torch.as_tensor(q, dtype=T.dtype, device=T.device).expand(B, 3)
        K = torch.as_tensor(K, dtype=T.dtype, device=T.device)
        K = K.expand(B, 3, 3) if K.ndim == 2 else K
        H, W = int(size[0]), int(size[1])
        alpha, parts, rgb, depth = _MeshRenderFn.apply(T, q, K, self, H, W, s.want_parts, s.want_rgb, s.want_depth)
        return RenderOutput(alpha, parts if s.want_parts else None, rgb if s.want_rgb else None,
                            depth if s.want_depth else None)

    supports_contour = True
    supports_offset = True

    def gauss_newton(self, T0, q0, K, mask, tgt_rgb, valid, w_sil: float, w_rgb: float, want_j: bool = True,
                     sigma_px: float = 0.0, depth_tau: float = 0.0, w_contour: float = 0.0,
                     terms: dict | None = None, offset_prior: float | None = None):
        """Normal equations of the silhouette residuals w_sil * valid * (alpha - mask) for ONE state
        w.r.t. x = [omega, dt, dq] (as :meth:`PrimitiveRenderer.gauss_newton`; ``sigma_px`` and
        ``depth_tau`` are unused), plus with ``w_contour`` > 0 the outline-to-mask distance term
        (:func:`~surgipose.render._mesh_kernels.contour_term`, weight w_contour * w_sil per sample and
        sqrt(px) of outline; its cost is also added to ``terms["contour"]``).
        ``offset_prior`` (None: off) >= 0: a mask that is uniformly dilated or eroded (a segmenter's
        boundary bias) is not fitted by moving the tool -- the outline's uniform outward shift d (px) is
        a nuisance, solved with the state and eliminated (Schur complement), with a prior of
        offset_prior x its own information; the cost returned is the one at the best d (to first
        order), and what d took off is added to ``terms["offset"]`` (negative).
        Returns (JtJ (9, 9), Jtr (9,), cost, alpha (H, W))."""
        if w_rgb > 0:
            raise ValueError("the mesh renderer's Gauss-Newton pass fits silhouettes only (w_rgb must be 0)")
        T0 = np.asarray(T0, float).reshape(4, 4)
        K = np.asarray(K, float).reshape(3, 3)
        mask = np.ascontiguousarray(mask, dtype=float)
        H, W = mask.shape
        q0 = np.asarray(q0, float).reshape(3)
        key = (T0.tobytes(), q0.tobytes(), K.tobytes(), H, W)
        drawn = self._drawn.get(key)    # the same state drawn again (a start scored, then refined from)
        if drawn is None:
            X, uvz, xyz, tw, vis = self._pose(T0, q0, K, H, W)
            buf, _, _, cov, fs = self._raster(uvz, xyz, vis, H, W, False, key[:2])
            if len(self._drawn) >= 2:
                self._drawn.pop(next(iter(self._drawn)))
            self._drawn[key] = (X, uvz, tw, vis, buf, cov, fs)
        else:
            X, uvz, tw, vis, buf, cov, fs = drawn
            cov = cov.copy()
        JtJ, Jtr = np.zeros((9, 9)), np.zeros(9)
        valid = np.ascontiguousarray(valid, dtype=float)
        offset = offset_prior is not None
        if want_j or w_contour > 0 or offset:       # the offset's cost alone needs the samples' lengths only
            n, pix, Js, geo = self._samples(uvz, X, tw, vis, buf, H, W, K, fs, want_j or w_contour > 0)
        else:
            n, pix, Js, geo = 0, np.zeros(1, np.int64), np.zeros((1, 9)), np.zeros((1, 5))
        scratch = self._gn_scratch.get((H, W))     # zero between calls (the kernel resets what it touches)
        if scratch is None:
            scratch = self._gn_scratch[(H, W)] = (np.zeros((H * W, 10)), np.zeros(H * W, np.uint8))
        ext = np.zeros(11 if offset else 0)
        cost = mk.gauss_newton(n, pix, Js, geo, cov, mask, valid, float(w_sil), bool(want_j), *scratch, JtJ, Jtr, ext)
        if offset:
            off = eliminate_offset(JtJ, Jtr, ext, offset_prior, want_j)
            cost += off
            if terms is not None:
                terms["offset"] = terms.get("offset", 0.0) + off
        if w_contour > 0:
            cc = mk.contour_term(n, pix, Js, geo, signed_distance(mask), valid, float(w_contour * w_sil),
                                 bool(want_j), JtJ, Jtr)
            cost += cc
            if terms is not None:
                terms["contour"] = terms.get("contour", 0.0) + cc
        return JtJ, Jtr, float(cost), cov


def silhouette_agreement(a, b, model: ToolModel, n: int = 8, size: int = 96, seed: int = 0) -> float:
    """Mean hard-silhouette IoU of two renderers of ``model`` over ``n`` random close views: how well
    a search model (round cones) stands in for the exact one (1.0 for the built-in tool)."""
    from .fit import random_views

    st = RenderSettings(sigma_px=0.35, want_parts=False, want_rgb=False, want_depth=False)
    ious = []
    for T, q, K in random_views(model, n, size, seed):
        x = [r.render(torch.tensor(T)[None], torch.tensor(q)[None], torch.tensor(K), (size, size), st).alpha[0] > 0.5
             for r in (a, b)]
        u = float((x[0] | x[1]).sum())
        ious.append(float((x[0] & x[1]).sum()) / u if u > 0 else 1.0)
    return float(np.mean(ious))


def cached_agreement(search, fine: "MeshRenderer", model: ToolModel, n: int = 8, size: int = 96, seed: int = 0) -> float:
    """:func:`silhouette_agreement` of a search renderer (round cones, ``search.prims``) and ``fine``,
    remembered in this process and in the cache folder (:func:`surgipose.render.fit.cache_dir`), keyed
    by the model, both renderers' geometry and the views: it is the same for every video of a tool,
    and drawing its views costs a few tenths of a second at the start of each run."""
    import hashlib
    import json

    from ..fileio import write_json
    from .fit import _model_hash, cache_dir

    prims = getattr(search, "prims", None)
    if prims is None:
        return silhouette_agreement(search, fine, model, n, size, seed)
    h = hashlib.sha1(f"agreement-v1:{_model_hash(model, 0)}:{n}:{size}:{seed}:{fine.S}:{prims.links}".encode())
    for x in (prims.a, prims.b, prims.ra, prims.rb, prims.part, fine.meshes.verts, fine.meshes.faces,
              fine.meshes.face_cull):
        h.update(np.ascontiguousarray(x).tobytes())
    key = h.hexdigest()[:20]
    if key in _AGREEMENT:
        return _AGREEMENT[key]
    path = None
    try:
        path = cache_dir() / f"agreement_{key}.json"
        value = float(json.loads(path.read_text())["agreement"])
    except (OSError, ValueError, KeyError, TypeError):
        value = silhouette_agreement(search, fine, model, n, size, seed)
        if path is not None:
            try:
                write_json(path, {"agreement": value, "tool": model.name})
            except OSError:                  # a read-only cache: computed again next time
                pass
    _AGREEMENT[key] = value
    return value


_AGREEMENT: dict = {}


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Distance (px) from each pixel centre to the boundary of ``mask`` > 0.5: > 0 outside, < 0 inside
    (the boundary is taken half a pixel from the centres of the pixels on either side of it)."""
    import cv2

    inside = (mask > 0.5).astype(np.uint8)
    if not inside.any() or inside.all():
        return np.zeros(mask.shape)
    d_out = cv2.distanceTransform(1 - inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_in = cv2.distanceTransform(inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.ascontiguousarray(np.where(inside > 0, 0.5 - d_in, d_out - 0.5), dtype=np.float64)


class _MeshRenderFn(torch.autograd.Function):
    """Batched mesh render; backward from the outline samples to T_camera_shaft (4x4) and q."""

    @staticmethod
    def forward(ctx, T, q, K, r: MeshRenderer, H, W, want_parts, want_rgb, want_depth):
        Tn = T.detach().double().cpu().numpy()
        qn = q.detach().double().cpu().numpy()
        Kn = K.detach().double().cpu().numpy()
        B = len(Tn)
        full = want_parts or want_rgb or want_depth
        need_grad = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        alpha = np.zeros((B, H, W))
        parts = np.zeros((B, len(PARTS), H, W) if want_parts else (B, 0))
        rgb = np.zeros((B, H, W, 3) if want_rgb else (B, 0))
        depth = np.zeros((B, H, W) if want_depth else (B, 0))
        saved = []
        for b in range(B):
            X, uvz, xyz, tw, vis = r._pose(Tn[b], qn[b], Kn[b], H, W)
            buf, zbuf, fbuf, alpha[b], fs = r._raster(uvz, xyz, vis, H, W, full, (Tn[b].tobytes(), qn[b].tobytes()))
            if full:
                pa, rg, de = np.zeros((len(PARTS), H, W)), np.zeros((H, W, 3)), np.zeros((H, W))
                mk.resolve(buf, zbuf, fbuf, r.meshes.face_part, r._face_rgb(X), H, W, r.S, pa, rg, de)
                if want_parts:
                    parts[b] = pa
                if want_rgb:
                    rgb[b] = rg
                if want_depth:
                    depth[b] = de
            if need_grad:
                saved.append(r._samples(uvz, X, tw, vis, buf, H, W, Kn[b], fs))
        ctx.saved = saved
        ctx.geo = (Tn[:, :3, :3], T.dtype, T.device)
        out = lambda x: torch.from_numpy(x).to(dtype=T.dtype, device=T.device)
        return out(alpha), out(parts), out(rgb), out(depth)

    @staticmethod
    def backward(ctx, gAl, gPa, gRgb, gDe):
        # gradient of the increment x = [omega, dt, dq] -> T: d/dR = [g_omega / 2]_x R (the tangent
        # component; exact for any rotation parameterisation), d/dt = g_t
        R, dtype, device = ctx.geo
        B = len(R)
        gT, gq = np.zeros((B, 4, 4)), np.zeros((B, 3))
        if gAl is not None and ctx.saved:
            ga = gAl.detach().double().cpu().numpy().reshape(B, -1)
            for b, (n, pix, Js, _) in enumerate(ctx.saved):
                gx = np.zeros(9)
                mk.sample_grads(n, pix, Js, np.ascontiguousarray(ga[b]), gx)
                gT[b, :3, :3] = np_skew(0.5 * gx[:3]) @ R[b]
                gT[b, :3, 3] = gx[3:6]
                gq[b] = gx[6:9]
        t = lambda x: torch.from_numpy(x).to(dtype=dtype, device=device)
        return t(gT), t(gq), None, None, None, None, None, None, None
