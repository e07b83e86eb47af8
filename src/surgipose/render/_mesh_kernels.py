"""Numba CPU kernels of the exact-mesh silhouette renderer (:mod:`surgipose.render.mesh`).

* Rasterisation: the silhouette is a supersampled (S x S per pixel) buffer whose cell centres are
  the sample points; pixel coverage = covered cells / S^2.  It is filled from the boundary chain of
  the drawn triangles (:func:`face_signs`, :func:`chain_edges`, :func:`winding_fill`: a cell is
  covered where the chain winds around it); depth, part and headlight shading come from a z-buffer
  over the same cells, every triangle filled span by span (:func:`raster`), when they are wanted.
* Derivatives by edge sampling: the coverage of a pixel changes only where the outline of the
  silhouette crosses it, by (outward normal velocity of the outline) x (outline length).  Outline
  candidates are the mesh's contour edges -- both adjacent triangles on the same side of the
  projected edge, or an open / non-manifold edge -- sampled every cell along their length.  A sample
  counts where exactly one side of it (one cell away) is covered in the buffer, which removes edges
  hidden inside the silhouette (occlusion between links, self-occlusion) without a visibility pass.
  Each kept sample adds ds * n_out . (d proj / d X) (dX / dx) to its pixel's coverage Jacobian, with
  dX/dx from the twist of the sample's link for each of the 9 increments x = [omega, dt, dq].

Pixel centres are at integer coordinates (as in :func:`surgipose.render.primitives.pixel_rays`).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

ZNEAR = 1e-4        # m: geometry nearer than this to the camera plane is not drawn
NBLOCK = 4          # fixed work blocks of the parallel kernels (results do not depend on the thread count)


@nb.njit(cache=True, inline="always")
def _edge_coef(xa, ya, xb, yb, sgn):
    # half-plane sgn * ((xb - xa)(y - ya) - (yb - ya)(x - xa)) >= 0 written as A x + B y + C >= 0
    A = -sgn * (yb - ya)
    B = sgn * (xb - xa)
    C = -(A * xa + B * ya)
    return A, B, C


@nb.njit(cache=True, inline="always")
def _bound(A, B, C):
    """Half-plane A x + B y + C >= 0 as a bound on x in each row: (kind, slope, intercept) with
    kind 1: x >= slope y + intercept, -1: x <= ..., 0: no bound on x (then the row test is B y + C >= 0)."""
    if A > 1e-12:
        return 1, -B / A, -C / A
    if A < -1e-12:
        return -1, -B / A, -C / A
    return 0, B, C


@nb.njit(cache=True)
def visible_chunks(Tcl, chunk_link, center, radius, K, H, W, out):
    """``out`` (C,) uint8: the chunks whose bounding sphere (``center`` (C, 3) in the frame of link
    ``chunk_link``, ``radius``) may reach the H x W crop of intrinsics K (Tcl: (L, 3, 4) camera <- link):
    any that crosses the plane z = 1e-4, and any in front of it whose generous image disc (1.5 x the
    projected radius + 2 px) overlaps the crop."""
    fx, fy = K[0, 0], K[1, 1]
    f = max(fx, fy)
    for c in range(len(chunk_link)):
        l = chunk_link[c]
        cam = lambda r: Tcl[l, r, 0] * center[c, 0] + Tcl[l, r, 1] * center[c, 1] + Tcl[l, r, 2] * center[c, 2] + Tcl[l, r, 3]
        z, rad0 = cam(2), radius[c]
        near = z - rad0
        if near <= 1e-4:
            out[c] = 1 if z + rad0 > 1e-4 else 0
            continue
        zs = max(z, 1e-9)
        u = fx * cam(0) / zs + K[0, 2]
        v = fy * cam(1) / zs + K[1, 2]
        rad = f * rad0 / near * 1.5 + 2.0
        out[c] = 1 if (u + rad > -1) and (u - rad < W) and (v + rad > -1) and (v - rad < H) else 0


@nb.njit(cache=True)
def _chunk_range(offsets, vis):
    """Indices of the items of the visible chunks."""
    n = 0
    for c in range(len(vis)):
        if vis[c]:
            n += offsets[c + 1] - offsets[c]
    out = np.empty(n, np.int32)
    k = 0
    for c in range(len(vis)):
        if vis[c]:
            for i in range(offsets[c], offsets[c + 1]):
                out[k] = i
                k += 1
    return out


@nb.njit(cache=True)
def raster(uvz, faces, face_cull, chunk_faces, vis, H, W, S, buf, zbuf, fbuf):
    """Fill ``buf`` (H*S, W*S) uint8 with the union of the triangles of the visible chunks, the
    nearest depth ``zbuf`` and the index of the nearest triangle ``fbuf`` per cell (the pass for
    parts, depth and colour; the silhouette alone is filled by :func:`winding_fill`, the same cells).
    Triangles with ``face_cull`` set (closed, consistently wound meshes) are drawn only when they face
    the camera: the front faces of a closed surface cover its whole silhouette."""
    HS, WS = H * S, W * S
    idx = _chunk_range(chunk_faces, vis)
    for ii in range(len(idx)):
        f = idx[ii]
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        if uvz[i0, 2] <= ZNEAR or uvz[i1, 2] <= ZNEAR or uvz[i2, 2] <= ZNEAR:
            continue
        x0, y0 = (uvz[i0, 0] + 0.5) * S - 0.5, (uvz[i0, 1] + 0.5) * S - 0.5
        x1, y1 = (uvz[i1, 0] + 0.5) * S - 0.5, (uvz[i1, 1] + 0.5) * S - 0.5
        x2, y2 = (uvz[i2, 0] + 0.5) * S - 0.5, (uvz[i2, 1] + 0.5) * S - 0.5
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12 or (face_cull[f] and area > 0):
            continue
        sgn = 1.0 if area > 0 else -1.0
        A0, B0, C0 = _edge_coef(x1, y1, x2, y2, sgn)      # >= 0 inside; value / |area| = barycentric of v0
        A1, B1, C1 = _edge_coef(x2, y2, x0, y0, sgn)
        A2, B2, C2 = _edge_coef(x0, y0, x1, y1, sgn)
        ymin = max(0, math.ceil(min(y0, y1, y2)))
        ymax = min(HS - 1, math.floor(max(y0, y1, y2)))
        xmin = max(0, math.ceil(min(x0, x1, x2)))
        xmax = min(WS - 1, math.floor(max(x0, x1, x2)))
        if ymin > ymax or xmin > xmax:
            continue
        # per-row x bounds from the three edges without divisions in the row loop
        k0, s0, c0 = _bound(A0, B0, C0)
        k1, s1, c1 = _bound(A1, B1, C1)
        k2, s2, c2 = _bound(A2, B2, C2)
        iz0, iz1, iz2 = 1.0 / uvz[i0, 2], 1.0 / uvz[i1, 2], 1.0 / uvz[i2, 2]
        inv = 1.0 / abs(area)
        for y in range(ymin, ymax + 1):
            lo, hi = xmin, xmax
            empty = False
            for kk, sl, ic in ((k0, s0, c0), (k1, s1, c1), (k2, s2, c2)):
                if kk == 1:
                    lo = max(lo, math.ceil(sl * y + ic - 1e-9))
                elif kk == -1:
                    hi = min(hi, math.floor(sl * y + ic + 1e-9))
                elif sl * y + ic < -1e-12:
                    empty = True
            if empty or lo > hi:
                continue
            for x in range(lo, hi + 1):
                b0 = (A0 * x + B0 * y + C0) * inv
                b1 = (A1 * x + B1 * y + C1) * inv
                zc = 1.0 / max(b0 * iz0 + b1 * iz1 + (1.0 - b0 - b1) * iz2, 1e-12)
                if buf[y, x] == 0 or zc < zbuf[y, x]:
                    buf[y, x] = 1
                    zbuf[y, x] = zc
                    fbuf[y, x] = f


@nb.njit(cache=True, parallel=True)
def face_signs(xyz, faces, face_cull, chunk_faces, vis, w, fs):
    """``fs`` (F,) int8: the sign of each triangle's projected area in its own vertex order (+1, -1) where
    it is clear of rounding (|area| > 1e-11 (1 + sum of |coordinates|)^2 cell^2), else 0 (the outline
    sampling then decides its edges' fold geometrically, as without the signs);
    ``w`` (F,) int8: that sign for each triangle :func:`raster` draws (those of the visible chunks in
    front of z = ZNEAR, not degenerate, and facing the camera where culled), 0 for every other.
    ``xyz``: the vertices in cell coordinates (:func:`transform`).  Branch-free selects per triangle."""
    for c in nb.prange(len(vis)):
        vc = vis[c]
        for f in range(chunk_faces[c], chunk_faces[c + 1]):
            i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
            x0, y0, z0 = xyz[i0, 0], xyz[i0, 1], xyz[i0, 2]
            x1, y1, z1 = xyz[i1, 0], xyz[i1, 1], xyz[i1, 2]
            x2, y2, z2 = xyz[i2, 0], xyz[i2, 1], xyz[i2, 2]
            area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            big = 1.0 + abs(x0) + abs(y0) + abs(x1) + abs(y1) + abs(x2) + abs(y2)
            pos = area > 0
            s = np.int8(1) if pos else np.int8(-1)
            fs[f] = s if abs(area) > 1e-11 * big * big else np.int8(0)          # NaN: 0
            drawn = (vc and z0 > ZNEAR and z1 > ZNEAR and z2 > ZNEAR and abs(area) >= 1e-12
                     and math.isfinite(area) and not (face_cull[f] and pos))
            w[f] = s if drawn else np.int8(0)


@nb.njit(cache=True)
def chain_edges(w, face_edge, face_edge_sign, coef, out_e, out_c):
    """The boundary of the drawn triangles as a 1-chain: each triangle of sign ``w`` = +-1 adds its
    three edges, traversed in its own vertex order, times ``w`` (so that each encloses +1); an edge
    shared by two drawn triangles of one surface cancels.  ``face_edge`` (F, 3): the edge (index into
    the edge list) from vertex k to k + 1 of each triangle, ``face_edge_sign`` +1 where that runs
    from edges[e, 0] to edges[e, 1].  Writes, in edge order, each edge whose coefficient is not 0
    ``out_e`` and the coefficient as run from edges[e, 0] to edges[e, 1] ``out_c``; returns their
    number.  ``coef`` (E,) int32 scratch, zero on entry and left zero.  The chain depends on the
    state only (not on the crop: :func:`chain_segments` places it in one)."""
    for f in range(len(w)):
        s = w[f]
        if s != 0:
            for k in range(3):
                coef[face_edge[f, k]] += s * face_edge_sign[f, k]
    n = 0
    for e in range(len(coef)):
        if coef[e] != 0:
            out_e[n] = e
            out_c[n] = coef[e]
            coef[e] = 0
            n += 1
    return n


@nb.njit(cache=True)
def chain_segments(chain_e, edges, xyz, out_seg):
    """The end points of the chain's edges ``chain_e`` (:func:`chain_edges`) in a crop's cell
    coordinates ``xyz`` (:func:`transform`): ``out_seg`` (., 4) = (x0, y0, x1, y1) from edges[e, 0] to
    edges[e, 1]."""
    for k in range(len(chain_e)):
        i, j = edges[chain_e[k], 0], edges[chain_e[k], 1]
        out_seg[k, 0], out_seg[k, 1], out_seg[k, 2], out_seg[k, 3] = xyz[i, 0], xyz[i, 1], xyz[j, 0], xyz[j, 1]


@nb.njit(cache=True, parallel=True)
def winding_fill(chain_seg, chain_c, n, H, W, S, acc, span, buf, cov):
    """Fill ``buf`` (H*S, W*S) uint8 with the cells whose centre the chain (:func:`chain_edges`)
    winds around at least once, i.e. that at least one drawn triangle covers: the same cells as
    :func:`raster` draws (up to centres exactly on an outline edge), from the outline alone.  Each
    chain edge adds its coefficient to the cells right of where it crosses each cell row (rows
    half-open in y, so a vertex on a row counts once; crossings left of the crop count from column 0),
    then every row is summed from the left.  ``acc`` (H*S, W*S) int16 scratch, zero on entry and left
    zero; ``span`` (H*S, 2) int64 scratch.  Also the pixel coverage ``cov`` (H, W), as :func:`coverage`.
    ``chain_seg``, ``chain_c``: the chain's n edges (:func:`chain_segments`, :func:`chain_edges`).  Parallel over NBLOCK bands
    of whole pixel rows (each writes only its own rows)."""
    HS, WS = H * S, W * S
    rows = ((H + NBLOCK - 1) // NBLOCK) * S
    for b in nb.prange(NBLOCK):
        r_lo, r_hi = b * rows, min(HS, (b + 1) * rows)
        if r_lo >= r_hi:
            continue
        for y in range(r_lo, r_hi):
            span[y, 0], span[y, 1] = WS, -1
        for k in range(n):
            ya, yb = chain_seg[k, 1], chain_seg[k, 3]
            if ya == yb:
                continue
            y0, y1 = (ya, yb) if ya < yb else (yb, ya)
            lo = max(r_lo, math.ceil(y0))
            hi = min(r_hi - 1, math.ceil(y1) - 1)
            if lo > hi:
                continue
            xa, xb = chain_seg[k, 0], chain_seg[k, 2]
            if xa >= WS - 1 and xb >= WS - 1:
                continue
            val = -chain_c[k] if yb > ya else chain_c[k]
            slope = (xb - xa) / (yb - ya)
            for y in range(lo, hi + 1):
                col = math.floor(xa + (y - ya) * slope) + 1
                if col < WS:
                    col = max(col, 0)
                    acc[y, col] += val
                    span[y, 0] = min(span[y, 0], col)
                    span[y, 1] = max(span[y, 1], col)
        # each row summed from the left where its crossings are: the covered runs set at once, and
        # counted into the pixels' coverage (integer counts, then / S^2 as :func:`coverage`)
        inv = 1.0 / (S * S)
        cnt = np.zeros(W, np.int64)
        for py in range(r_lo // S, r_hi // S):
            for y in range(py * S, py * S + S):
                c0, c1 = span[y, 0], span[y, 1]
                if c1 < 0:
                    buf[y, :] = 0
                    continue
                buf[y, :c0] = 0
                s = 0
                x0 = c0                          # start of the current run of equal winding
                for x in range(c0, c1 + 1):
                    a = acc[y, x]
                    if a == 0:
                        continue
                    acc[y, x] = 0
                    if x > x0:
                        _fill_run(buf, cnt, y, x0, x, s > 0, S)
                    s += a
                    x0 = x
                _fill_run(buf, cnt, y, x0, WS, s > 0, S)
            for x in range(W):
                cov[py, x] = cnt[x] * inv
                cnt[x] = 0


@nb.njit(cache=True, inline="always")
def _fill_run(buf, cnt, y, a, b, on, S):
    """Cells [a, b) of row y set to ``on``; covered cells counted into their pixels ``cnt``."""
    if not on:
        buf[y, a:b] = 0
        return
    buf[y, a:b] = 1
    pa, pb = a // S, (b - 1) // S
    if pa == pb:
        cnt[pa] += b - a
        return
    cnt[pa] += (pa + 1) * S - a
    for p in range(pa + 1, pb):
        cnt[p] += S
    cnt[pb] += b - pb * S


@nb.njit(cache=True, parallel=True)
def coverage(buf, H, W, S, out):
    """Pixel coverage ``out`` (H, W) = covered cells of ``buf`` / S^2."""
    step = (H + NBLOCK - 1) // NBLOCK
    for b in nb.prange(NBLOCK):
        _coverage_rows(buf, b * step, min(H, (b + 1) * step), W, S, out)


@nb.njit(cache=True)
def _coverage_rows(buf, y0, y1, W, S, out):
    inv = 1.0 / (S * S)
    for y in range(y0, y1):
        for x in range(W):
            c = 0
            for j in range(S):
                for i in range(S):
                    c += buf[y * S + j, x * S + i]
            out[y, x] = c * inv


@nb.njit(cache=True, inline="always")
def _covered(buf, u, v, S):
    X = math.floor((u + 0.5) * S)
    Y = math.floor((v + 0.5) * S)
    if X < 0 or Y < 0 or Y >= buf.shape[0] or X >= buf.shape[1]:
        return False
    return buf[Y, X] != 0


@nb.njit(cache=True, parallel=True)
def transform(verts, vlink, Tcl, K, S, X, uvz, xyz):
    """Camera-frame vertices X = R_l v + t_l (Tcl (L, 3, 4) per link), their projections uvz (u, v, z)
    and the same in supersampled cell coordinates xyz ((u + 0.5) S - 0.5, (v + 0.5) S - 0.5, z; cell
    centres at integers) for :func:`face_signs` and :func:`winding_fill`."""
    for k in nb.prange(verts.shape[0]):
        l = vlink[k]
        for r in range(3):
            X[k, r] = Tcl[l, r, 0] * verts[k, 0] + Tcl[l, r, 1] * verts[k, 1] + Tcl[l, r, 2] * verts[k, 2] + Tcl[l, r, 3]
        _project(X, K, k, S, uvz, xyz)


@nb.njit(cache=True, parallel=True)
def project(X, K, S, uvz, xyz):
    """The projections uvz and cell coordinates xyz of camera-frame vertices X with intrinsics K (as
    :func:`transform`)."""
    for k in nb.prange(X.shape[0]):
        _project(X, K, k, S, uvz, xyz)


@nb.njit(cache=True, inline="always")
def _project(X, K, k, S, uvz, xyz):
    z = X[k, 2]
    iz = 1.0 / z if abs(z) > 1e-12 else 1e12
    u = (K[0, 0] * X[k, 0] + K[0, 1] * X[k, 1]) * iz + K[0, 2]
    v = K[1, 1] * X[k, 1] * iz + K[1, 2]
    uvz[k, 0], uvz[k, 1], uvz[k, 2] = u, v, z
    xyz[k, 0], xyz[k, 1], xyz[k, 2] = (u + 0.5) * S - 0.5, (v + 0.5) * S - 0.5, z


@nb.njit(cache=True, parallel=True)
def edge_samples(uvz, X, vlink, edges, opp, fs, edge_face, edge_fold, chunk_edges, vis, buf, H, W, S, fx, fy, tw,
                 pix, Js, geo, want_js=True):
    """Outline samples (module docstring) of the edges of the visible chunks ``vis``: for each, its
    pixel index y*W+x and Js (9,), the derivative of that pixel's
    coverage w.r.t. the increment x, from the per-link twists ``tw`` (L, 9, 6): dX/dx_c = omega_c x X
    + v_c (``want_js`` False: Js is left unwritten), and geo (5,): its point u, v, outward normal and length ds.
    A manifold edge is a candidate where its two triangles (``edge_face``) fold to one side of it: from
    their projected-area signs ``fs`` (:func:`face_signs`) and ``edge_fold`` (:func:`edge_folds`: the
    product of the directions in which they run it; 0: not manifold), before any of its vertices is read.
    Writes up to len(pix) samples and returns their number (len(pix) when they did not fit).  The
    edges are processed in NBLOCK parallel blocks of the edge list, each into its own share of the
    output, then packed in block order: edge order (so the result does not depend on the thread count)."""
    cap = pix.shape[0] // NBLOCK
    n_edges = chunk_edges[len(chunk_edges) - 1]
    step = (n_edges + NBLOCK - 1) // NBLOCK
    counts = np.zeros(NBLOCK, np.int64)
    for b in nb.prange(NBLOCK):
        counts[b] = _edge_range(uvz, X, vlink, edges, opp, fs, edge_face, edge_fold, chunk_edges, vis, b * step,
                                min(n_edges, (b + 1) * step), buf, H, W, S, fx, fy, tw, pix, Js, geo, b * cap, cap,
                                9 if want_js else 0)
    n = 0
    for b in range(NBLOCK):
        if counts[b] >= cap:
            return pix.shape[0]
        if b > 0:
            for k in range(counts[b]):
                pix[n + k] = pix[b * cap + k]
                if want_js:
                    Js[n + k] = Js[b * cap + k]
                geo[n + k] = geo[b * cap + k]
        n += counts[b]
    return n


def edge_folds(opp, edge_face_sign):
    """(E,) int8 for :func:`edge_samples`: edge_face_sign[e, 0] * edge_face_sign[e, 1] of each manifold
    edge (opp[e, 1] >= 0), 0 for open and non-manifold edges."""
    prod = edge_face_sign[:, 0].astype(np.int8) * edge_face_sign[:, 1].astype(np.int8)
    return np.ascontiguousarray(np.where(opp[:, 1] >= 0, prod, 0), dtype=np.int8)


@nb.njit(cache=True)
def _edge_range(uvz, X, vlink, edges, opp, fs, edge_face, edge_fold, chunk_edges, vis, lo_e, hi_e, buf, H, W, S,
                fx, fy, tw, pix, Js, geo, base, cap, nj):
    """Outline samples of the edges lo_e..hi_e-1 of the visible chunks, written from index ``base``
    (the first ``nj`` columns of Js); returns their number (``cap`` when they did not fit)."""
    n = 0
    eps = 1.0 / S
    for ch in range(len(vis)):
        e_lo, e_hi = max(chunk_edges[ch], lo_e), min(chunk_edges[ch + 1], hi_e)
        if not vis[ch] or e_lo >= e_hi:
            continue
        for e in range(e_lo, e_hi):
            # manifold edge: an outline candidate only if both triangles fold to one side of it, i.e. the
            # opposite vertices are not on opposite sides: sign(A_1) sign(A_2) s_1 s_2 >= 0, where A_k is the
            # area of triangle k in its own order and s_k = +-1 says which way it runs the edge (edge_fold:
            # s_1 s_2); where a sign is not clear of rounding (0), the opposite vertices are projected below
            geometric = False
            p = edge_fold[e]
            if p != 0:
                g = fs[edge_face[e, 0]] * fs[edge_face[e, 1]]
                if g == 0:
                    geometric = True
                elif g * p < 0:
                    continue
            i, j = edges[e, 0], edges[e, 1]
            za, zb = uvz[i, 2], uvz[j, 2]
            if za <= ZNEAR or zb <= ZNEAR:
                continue
            ua, vA, ub, vB = uvz[i, 0], uvz[i, 1], uvz[j, 0], uvz[j, 1]
            if (ua < -1 and ub < -1) or (vA < -1 and vB < -1) or (ua > W and ub > W) or (vA > H and vB > H):
                continue
            dx, dy = ub - ua, vB - vA
            if geometric:
                k1, k2 = opp[e, 0], opp[e, 1]
                s1 = dx * (uvz[k1, 1] - vA) - dy * (uvz[k1, 0] - ua)
                s2 = dx * (uvz[k2, 1] - vA) - dy * (uvz[k2, 0] - ua)
                if s1 * s2 < 0:
                    continue
            L = math.sqrt(dx * dx + dy * dy)
            if L < 1e-9:
                continue
            # the part of the segment inside the crop (+1 px), then one sample per cell of length
            t0, t1 = 0.0, 1.0
            for p0, d, lo, hi in ((ua, dx, -1.0, W + 0.0), (vA, dy, -1.0, H + 0.0)):
                if abs(d) < 1e-12:
                    continue
                a, b = (lo - p0) / d, (hi - p0) / d
                if a > b:
                    a, b = b, a
                t0, t1 = max(t0, a), min(t1, b)
            if t1 <= t0:
                continue
            nx, ny = -dy / L, dx / L
            m = int(math.ceil(L * (t1 - t0) * S))
            ds = L * (t1 - t0) / m
            l = vlink[i]
            for k in range(m):
                t = t0 + (t1 - t0) * (k + 0.5) / m
                u = ua + t * dx
                v = vA + t * dy
                px = int(math.floor(u + 0.5))
                py = int(math.floor(v + 0.5))
                if px < 0 or py < 0 or px >= W or py >= H:
                    continue
                cp = _covered(buf, u + eps * nx, v + eps * ny, S)
                cm = _covered(buf, u - eps * nx, v - eps * ny, S)
                if cp == cm:
                    continue
                if n >= cap:
                    return n
                ox, oy = (-nx, -ny) if cp else (nx, ny)       # outward normal: toward the uncovered side
                s = t * za / ((1.0 - t) * zb + t * za)        # perspective-correct 3-D parameter
                P0 = (1.0 - s) * X[i, 0] + s * X[j, 0]
                P1 = (1.0 - s) * X[i, 1] + s * X[j, 1]
                P2 = (1.0 - s) * X[i, 2] + s * X[j, 2]
                iz = 1.0 / P2
                w0 = ds * ox * fx * iz
                w1 = ds * oy * fy * iz
                w2 = -ds * (ox * fx * P0 + oy * fy * P1) * iz * iz
                o = base + n
                pix[o] = py * W + px
                geo[o, 0], geo[o, 1], geo[o, 2], geo[o, 3], geo[o, 4] = u, v, ox, oy, ds
                for c in range(nj):
                    o0, o1, o2 = tw[l, c, 0], tw[l, c, 1], tw[l, c, 2]
                    d0 = o1 * P2 - o2 * P1 + tw[l, c, 3]
                    d1 = o2 * P0 - o0 * P2 + tw[l, c, 4]
                    d2 = o0 * P1 - o1 * P0 + tw[l, c, 5]
                    Js[o, c] = w0 * d0 + w1 * d1 + w2 * d2
                n += 1
    return n


@nb.njit(cache=True, inline="always")
def _bilinear(D, u, v):
    """D and its gradient at (u, v) (pixel centres at integers), clamped to the image."""
    H, W = D.shape
    u = min(max(u, 0.0), W - 1.000001)
    v = min(max(v, 0.0), H - 1.000001)
    x0, y0 = int(u), int(v)
    fx, fy = u - x0, v - y0
    d00, d01, d10, d11 = D[y0, x0], D[y0, x0 + 1], D[y0 + 1, x0], D[y0 + 1, x0 + 1]
    val = (1 - fy) * ((1 - fx) * d00 + fx * d01) + fy * ((1 - fx) * d10 + fx * d11)
    gu = (1 - fy) * (d01 - d00) + fy * (d11 - d10)
    gv = (1 - fx) * (d10 - d00) + fx * (d11 - d01)
    return val, gu, gv


@nb.njit(cache=True)
def contour_term(n, pix, Js, geo, D, valid, w, want_j, JtJ, Jtr):
    """Outline-to-mask distance: r_k = w sqrt(ds_k) D(p_k) at each outline sample, D the signed
    distance to the observed mask's boundary (px, > 0 outside), with the point-to-line Jacobian
    w sqrt(ds) (grad D . n_out) (n_out . dp/dx).  Wide basin (it sees how far, not only where).
    Returns the cost sum r^2."""
    W = D.shape[1]
    cost = 0.0
    for k in range(n):
        p = pix[k]
        vk = valid[p // W, p % W]
        if vk <= 0.0:
            continue
        ds = geo[k, 4]
        d, gu, gv = _bilinear(D, geo[k, 0], geo[k, 1])
        ww = w * w * vk * ds
        cost += ww * d * d
        if want_j:
            g = (gu * geo[k, 2] + gv * geo[k, 3]) / ds
            for c in range(9):
                jc = g * Js[k, c]
                Jtr[c] += ww * d * jc
                for e in range(9):
                    JtJ[c, e] += ww * jc * g * Js[k, e]
    return cost


@nb.njit(cache=True)
def gauss_newton(n, pix, Js, geo, cov, mask, valid, w, want_j, Jpix, seen, JtJ, Jtr, ext):
    """Per-pixel coverage Jacobians from the samples, then the normal equations of
    r = w * valid * (cov - mask).  Returns the cost sum r^2.  ``Jpix`` (H*W, 10) and ``seen`` (H*W,)
    are scratch: zero on entry, and left zero (only the sampled pixels are touched and reset).
    ``ext`` (11,) (empty: skipped; filled also without ``want_j``) gets the statistics of one more column,
    a uniform outward shift of the whole outline by d px (dcov/dd = each sample's length ``geo[:, 4]``):
    [J^T J_d (9), J_d^T J_d, J_d^T r]."""
    H, W = cov.shape
    cost = 0.0
    for y in range(H):
        for x in range(W):
            r = w * valid[y, x] * (cov[y, x] - mask[y, x])
            cost += r * r
    nc = 10 if len(ext) else 9
    if not want_j and nc == 9:
        return cost
    for k in range(n):
        p = pix[k]
        if want_j:
            for c in range(9):
                Jpix[p, c] += Js[k, c]
        Jpix[p, 9] += geo[k, 4]
    for k in range(n):
        p = pix[k]
        if seen[p]:
            continue
        seen[p] = 1
        y, x = p // W, p % W
        ww = (w * valid[y, x]) ** 2
        r = cov[y, x] - mask[y, x]
        if want_j:
            for c in range(9):
                Jtr[c] += ww * r * Jpix[p, c]
                for d in range(9):
                    JtJ[c, d] += ww * Jpix[p, c] * Jpix[p, d]
        if nc == 10:
            jd = Jpix[p, 9]
            for c in range(9):
                ext[c] += ww * Jpix[p, c] * jd
            ext[9] += ww * jd * jd
            ext[10] += ww * r * jd
    for k in range(n):
        p = pix[k]
        seen[p] = 0
        for c in range(10):
            Jpix[p, c] = 0.0
    return cost


@nb.njit(cache=True)
def sample_grads(n, pix, Js, g_alpha, gx):
    """Backward: gx (9,) += sum over samples of g_alpha[pixel] * Js."""
    for k in range(n):
        g = g_alpha[pix[k]]
        if g != 0.0:
            for c in range(9):
                gx[c] += g * Js[k, c]


@nb.njit(cache=True)
def resolve(buf, zbuf, fbuf, face_part, face_rgb, H, W, S, parts, rgb, depth):
    """Per-pixel coverage of each part, shaded colour and mean depth of the covered cells."""
    inv = 1.0 / (S * S)
    for y in range(H):
        for x in range(W):
            zs = 0.0
            c = 0
            for j in range(S):
                for i in range(S):
                    Y, X = y * S + j, x * S + i
                    if buf[Y, X]:
                        f = fbuf[Y, X]
                        parts[face_part[f], y, x] += inv
                        for ch in range(3):
                            rgb[y, x, ch] += inv * face_rgb[f, ch]
                        zs += zbuf[Y, X]
                        c += 1
            if c > 0:
                depth[y, x] = zs / c
