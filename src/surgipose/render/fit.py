"""Fit round-cone primitives to any tool's link meshes, automatically.

1. Initial decomposition per visual mesh component: slabs along the principal axis, merged
   greedily into round cones wherever the centre line is straight and the radius varies linearly.
2. Silhouette refinement: Adam on all (a, b, ra, rb) so that the primitive silhouettes match the
   exact mesh silhouettes (:func:`mesh_mask`, projected triangles filled with OpenCV) over random
   views and joint configurations.

Results are cached on disk keyed by a hash of the meshes (``$SURGIPOSE_CACHE`` or
``~/.cache/surgipose``); the built-in tool's fit takes a few seconds.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from ..fileio import write_json
from ..geometry import look_at, np_invert
from ..tool.model import PARTS, ToolModel
from .primitives import PrimitiveRenderer, PrimitiveSet, _numba_available, render_torch

FIT_VERSION = 4


def cache_dir() -> Path:
    d = Path(os.environ.get("SURGIPOSE_CACHE", Path.home() / ".cache" / "surgipose"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _model_hash(model: ToolModel, max_prims: int) -> str:
    h = hashlib.sha1(f"{FIT_VERSION}:{max_prims}:{model.name}".encode())
    T0 = model.fk_numpy(np.zeros(3))
    for ln in model.geometry_links:
        m = model.link_mesh(ln)
        h.update(ln.encode())
        h.update(np.round(np.asarray(m.vertices), 7).tobytes())
        h.update(np.round(T0[ln], 9).tobytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- exact silhouettes

def mesh_mask(model: ToolModel, T_camera_shaft: np.ndarray, q: np.ndarray, K: np.ndarray, H: int, W: int,
              max_faces: int | None = 4000, parts: bool = False, supersample: int = 4) -> np.ndarray:
    """Hard silhouette (H, W) bool of the tool mesh (or (len(PARTS), H, W) visible part masks in a
    painter's order by link depth when ``parts``); pixel centres at integers.  Triangles are filled at
    ``supersample`` x resolution and a pixel is set when over half of it is covered, which removes
    OpenCV's inclusive-boundary bias (about half a pixel) down to 1 / (2 supersample) px."""
    import cv2

    if supersample > 1:
        s = supersample
        Ks = np.array(K, dtype=float).copy()
        Ks[:2] *= s
        Ks[0, 2] += (s - 1) / 2.0
        Ks[1, 2] += (s - 1) / 2.0
        big = mesh_mask(model, T_camera_shaft, q, Ks, H * s, W * s, max_faces, parts, supersample=1)
        big = big.reshape(big.shape[:-2] + (H, s, W, s)).mean((-3, -1))
        return big > 0.5

    fk = model.fk_numpy(q)
    out = np.zeros((len(PARTS) if parts else 1, H, W), np.uint8)
    layers = []
    for ln in model.geometry_links:
        m = model.link_mesh(ln, max_faces=max_faces)
        T = T_camera_shaft @ fk[ln]
        v = m.vertices @ T[:3, :3].T + T[:3, 3]
        z = np.clip(v[:, 2], 1e-4, None)
        uv = np.stack([K[0, 0] * v[:, 0] / z + K[0, 1] * v[:, 1] / z + K[0, 2], K[1, 1] * v[:, 1] / z + K[1, 2]], 1)
        faces = m.faces[(v[m.faces, 2] > 2e-3).all(1)]          # near-plane: drop faces within 2 mm of the lens
        if len(faces) == 0:
            continue
        tri = np.clip(uv[faces], -4 * max(H, W), 5 * max(H, W))
        layers.append((float(np.median(z)), PARTS.index(model.link_parts[ln]), tri, z[faces].mean(1)))
    # painter's order (far links first); each triangle filled on its own (fillPoly's even-odd rule
    # would punch holes where triangles overlap), fixed point with 1/16 px precision
    for _, pi, tri, _tz in sorted(layers, key=lambda x: -x[0]):
        pts = np.round(tri * 16).astype(np.int32)
        layer = np.zeros((H, W), np.uint8) if parts else out[0]
        for t3 in pts:
            cv2.fillConvexPoly(layer, t3, 1, lineType=cv2.LINE_8, shift=4)
        if parts:
            out[:, layer > 0] = 0
            out[pi][layer > 0] = 1
    return out.astype(bool) if parts else out[0].astype(bool)


# ----------------------------------------------------------------------------- initial decomposition

def _decompose_points(pts: np.ndarray, max_slabs: int = 24):
    """Round cones (a, b, ra, rb) approximating a point cloud sampled on one surface component."""
    c = pts.mean(0)
    X = pts - c
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    ax = Vt[0]
    s = X @ ax
    lo, hi = np.percentile(s, 0.5), np.percentile(s, 99.5)
    perp = X - np.outer(s, ax)
    width = 2 * np.percentile(np.linalg.norm(perp, axis=1), 90) + 1e-9
    n = int(np.clip(round((hi - lo) / max(width, 1e-9)), 1, max_slabs))
    edges = np.linspace(lo, hi, n + 1)
    centers, radii, mids = [], [], []
    for k in range(n):
        sel = (s >= edges[k]) & (s <= edges[k + 1])
        if sel.sum() < 4:
            continue
        P = perp[sel]
        cc = 0.5 * (P.max(0) + P.min(0))
        centers.append(c + 0.5 * (edges[k] + edges[k + 1]) * ax + cc)
        radii.append(float(np.percentile(np.linalg.norm(P - cc, axis=1), 85)))
        mids.append(0.5 * (edges[k] + edges[k + 1]))
    centers, radii = np.array(centers), np.array(radii)
    # greedy merge of straight runs with linearly varying radius
    cones, i = [], 0
    while i < len(centers):
        j = i
        while j + 1 < len(centers):
            cand = centers[i:j + 2]
            a, b = cand[0], cand[-1]
            u = b - a
            L = np.linalg.norm(u) + 1e-12
            tt = ((cand - a) @ u) / L**2
            off = np.linalg.norm(cand - (a + np.outer(tt, u)), axis=1)
            rr = radii[i:j + 2]
            rl = rr[0] + tt * (rr[-1] - rr[0])
            if off.max() < 0.15 * rr.mean() and np.abs(rr - rl).max() < 0.12 * rr.mean() + 1e-5:
                j += 1
            else:
                break
        a, b = centers[i], centers[j]
        half = 0.5 * (edges[1] - edges[0])
        d = b - a if j > i else ax
        d = d / (np.linalg.norm(d) + 1e-12)
        # extend to the slab ends, then pull the caps in by the radius
        a_end, b_end = a - half * d, b + half * d
        ra, rb = radii[i], radii[j]
        L = np.linalg.norm(b_end - a_end)
        if L > ra + rb:
            a2, b2 = a_end + ra * d, b_end - rb * d
        else:
            mid = 0.5 * (a_end + b_end)
            a2, b2 = mid - 1e-5 * d, mid + 1e-5 * d
        cones.append((a2, b2, ra, rb))
        i = j + 1
    return cones


def initial_primitives(model: ToolModel, samples_per_m2: float = 4e7, max_per_link: int = 6) -> PrimitiveSet:
    links, A, Bv, RA, RB, part, color = [], [], [], [], [], [], []
    for ln in model.geometry_links:
        for vis in model.links[ln].visuals:
            if not len(vis.mesh.faces):
                continue
            comps = vis.mesh.split(only_watertight=False) if len(vis.mesh.faces) < 200000 else [vis.mesh]
            total = sum(cm.area for cm in comps) or 1.0
            comps = sorted([cm for cm in comps if cm.area > 0.03 * total], key=lambda m: -m.area)[:max_per_link]
            for cm in comps:
                n = int(np.clip(cm.area * samples_per_m2, 300, 6000))
                pts, _ = trimesh.sample.sample_surface(cm, n, seed=0)
                for a, b, ra, rb in _decompose_points(np.asarray(pts))[:max_per_link]:
                    links.append(ln)
                    A.append(a)
                    Bv.append(b)
                    RA.append(ra)
                    RB.append(rb)
                    part.append(PARTS.index(model.link_parts[ln]))
                    color.append(vis.rgba[:3])
    return PrimitiveSet(links, np.array(A), np.array(Bv), np.array(RA), np.array(RB), np.array(part), np.array(color))


# ----------------------------------------------------------------------------- silhouette refinement

def random_views(model: ToolModel, n: int, size: int, seed: int = 0):
    """Random (T_camera_shaft, q, K) looking at the wrist from 40-120 mm, joints within limits."""
    rng = np.random.default_rng(seed)
    lim = model.spec.limits
    out = []
    for _ in range(n):
        d = np.array([rng.uniform(*lim.pitch), rng.uniform(*lim.yaw), rng.uniform(0.0, lim.jaw[1])]) * 0.9
        from ..joints import q_dvrk_to_model

        q = q_dvrk_to_model(d)
        dirn = rng.normal(size=3)
        dirn /= np.linalg.norm(dirn)
        dist = rng.uniform(0.04, 0.12)
        target = np.array([0, 0, 0.008])
        T_shaft_cam = look_at(target + dist * dirn, target, up=rng.normal(size=3))
        T_cs = np.linalg.inv(T_shaft_cam)
        f = size * dist / 0.035       # the 35 mm around the wrist fill the crop
        K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
        out.append((T_cs, q, K))
    return out


def refine_primitives(model: ToolModel, prims: PrimitiveSet, n_views: int = 48, size: int = 128, iters: int = 400,
                      lr: float = 5e-4, lr_radius: float = 3e-2, sigma_px: float = 0.5, decay: float = 0.995,
                      seed: int = 0, verbose: bool = False) -> tuple[PrimitiveSet, dict]:
    """Adam on the cone end points (``lr``, metres) and log radii (``lr_radius``) so that the soft
    silhouettes (``sigma_px``) match the exact mesh silhouettes in squared error over ``n_views``
    random close views at ``size``^2.  Squared error, not a soft IoU: at a straight edge a blurred
    silhouette against a hard one is minimal at the true edge, while a soft IoU rewards shrinking
    (the last fit's cones were 0.3-0.5 mm thin on the dvrk_model wrist, which a fit pays back by
    moving the tool ~10 mm toward the camera).  The radii move in log space at their own, larger
    rate (a shared rate of 3e-4 left them within 4 % of the initial slab estimate)."""
    views = random_views(model, n_views, size, seed)
    targets = torch.tensor(np.stack([mesh_mask(model, T, q, K, size, size) for T, q, K in views]), dtype=torch.float64)
    Ts = torch.tensor(np.stack([v[0] for v in views]))
    qs = torch.tensor(np.stack([v[1] for v in views]))
    Ks = torch.tensor(np.stack([v[2] for v in views]))
    a = torch.tensor(prims.a, requires_grad=True)
    b = torch.tensor(prims.b, requires_grad=True)
    lra = torch.tensor(np.log(np.maximum(prims.ra, 1e-5)), requires_grad=True)
    lrb = torch.tensor(np.log(np.maximum(prims.rb, 1e-5)), requires_grad=True)
    opt = torch.optim.Adam([{"params": [a, b], "lr": lr}, {"params": [lra, lrb], "lr": lr_radius}])
    rend = PrimitiveRenderer(model, prims, backend="torch")
    links = rend._links
    li = torch.as_tensor(rend._link_index)
    fk = model.fk(qs, links=links)
    T_cl = torch.stack([Ts @ fk[l] for l in links], 1)[:, li]        # (V, P, 4, 4)
    f = 0.5 * (Ks[:, 0, 0] + Ks[:, 1, 1])
    color = torch.tensor(prims.color)
    part = torch.as_tensor(prims.part)

    if _numba_available():
        from ._numba_kernels import render_numba as raster
    else:
        raster = render_torch

    area = targets.sum((1, 2)).clamp_min(1.0)

    def silhouette_loss():
        ac = (T_cl[..., :3, :3] @ a[None, :, :, None])[..., 0] + T_cl[..., :3, 3]
        bc = (T_cl[..., :3, :3] @ b[None, :, :, None])[..., 0] + T_cl[..., :3, 3]
        ra, rb = lra.exp().expand(len(Ks), -1), lrb.exp().expand(len(Ks), -1)
        al, *_ = raster(ac, bc, ra, rb, Ks, f, color, part, size, size, sigma_px, 5e-4)
        return (((al - targets) ** 2).sum((1, 2)) / area).mean()

    hist = []
    for it in range(iters):
        opt.zero_grad()
        loss = silhouette_loss()
        loss.backward()
        opt.step()
        for g in opt.param_groups:
            g["lr"] *= decay
        hist.append(float(loss.detach()))
        if verbose and it % 50 == 0:
            print(f"fit iter {it}: squared silhouette error / area {hist[-1]:.4f}")
    out = PrimitiveSet(prims.links, a.detach().numpy(), b.detach().numpy(), lra.exp().detach().numpy(),
                       lrb.exp().detach().numpy(), prims.part, prims.color)
    return out, {"initial_sq_error": hist[0], "final_sq_error": hist[-1], "iters": iters}


def get_primitives(model: ToolModel, use_cache: bool = True, refine: bool = True, verbose: bool = False) -> PrimitiveSet:
    """Round cones for ``model``: its own exact description when it has one, else fitted (cached)."""
    if getattr(model, "primitives", None) is not None:
        return model.primitives
    key = _model_hash(model, 6)
    name = f"prims_{model.name}_{key}_v2.json"
    shipped = Path(__file__).resolve().parents[1] / "data" / name      # fits shipped with the package
    path = shipped if shipped.is_file() else cache_dir() / name
    if use_cache and path.is_file():
        try:
            return PrimitiveSet.from_dict(json.loads(path.read_text())["prims"])
        except (ValueError, KeyError):
            pass
    prims = initial_primitives(model)
    info = {}
    if refine:
        t0 = time.perf_counter()
        print(f"surgipose: fitting the round-cone search model of '{model.name}' to its meshes (once; cached in "
              f"{path.parent})", file=sys.stderr, flush=True)
        prims, info = refine_primitives(model, prims, verbose=verbose)
        info["seconds"] = round(time.perf_counter() - t0, 1)
    prims = snap_shaft(model, prims)
    if use_cache:
        write_json(path, {"prims": prims.to_dict(), "fit": info})
    return prims


def snap_shaft(model: ToolModel, prims: PrimitiveSet, behind: float = 2e-3) -> PrimitiveSet:
    """Shaft-part cones that lie wholly behind the wrist (z < -behind in the shaft frame) are put on
    the shaft axis with the shaft's radius: the shaft frame's z axis *is* the shaft axis, and a fit by
    silhouettes leaves them slightly tilted (a few tenths of a millimetre over the shaft's length,
    which is a degree of shaft direction in the estimate)."""
    T0 = model.fk_numpy(np.zeros(3))
    p = PrimitiveSet(list(prims.links), prims.a.copy(), prims.b.copy(), prims.ra.copy(), prims.rb.copy(),
                     prims.part.copy(), prims.color.copy())
    r = model.shaft_radius
    for i, ln in enumerate(p.links):
        if PARTS[p.part[i]] != "shaft":
            continue
        T = T0[ln]
        a = T[:3, :3] @ p.a[i] + T[:3, 3]
        b = T[:3, :3] @ p.b[i] + T[:3, 3]
        if max(a[2], b[2]) < -behind:
            a[:2] = 0.0
            b[:2] = 0.0
            Ti = np_invert(T)
            p.a[i] = Ti[:3, :3] @ a + Ti[:3, 3]
            p.b[i] = Ti[:3, :3] @ b + Ti[:3, 3]
            p.ra[i] = p.rb[i] = r
    return p
