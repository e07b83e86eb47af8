"""Numba CPU kernels for the round-cone renderer: forward and hand-written backward.

Same model as :func:`surgipose.render.primitives.render_torch` (module docstring there).  Each row
visits only the pixels inside the primitives' image footprints (a 2-D stadium around each projected
segment, +10 sigma), and a primitive whose edge is more than CUT sigma away is dropped at that pixel.
Kernels: forward (all outputs, or silhouette only), hand-written backward, and a Gauss-Newton pass
that accumulates J^T J, J^T r and the cost of the pixel residuals.  Parallel over (batch, row).
Compiled on first use and cached on disk (numba ``cache=True``).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
import torch

from ..tool.model import ToolModel
from .base import eliminate_offset

AMBIENT = 0.35
N_PARTS = 4
CUT = 16.0      # a primitive whose edge is more than CUT sigma away (coverage < 1.1e-7) is skipped
DAL_MIN = 1e-10  # the silhouette Gauss-Newton pass skips a primitive whose d alpha / d e at a pixel is below this


@nb.njit(cache=True, inline="always")
def _cone_consts(A, Bv, RA, RB, bi):
    """The per-primitive terms of state bi that do not depend on the pixel -> C (P, 11) =
    (a, u = b - a, a.a, a.u, u.u, r_a, r_b), made once per state (or row) for :func:`_prim`."""
    C = np.empty((A.shape[1], 11))
    for i in range(A.shape[1]):
        ax, ay, az = A[bi, i, 0], A[bi, i, 1], A[bi, i, 2]
        ux, uy, uz = Bv[bi, i, 0] - ax, Bv[bi, i, 1] - ay, Bv[bi, i, 2] - az
        C[i, 0], C[i, 1], C[i, 2], C[i, 3], C[i, 4], C[i, 5] = ax, ay, az, ux, uy, uz
        C[i, 6] = ax * ax + ay * ay + az * az
        C[i, 7] = ax * ux + ay * uy + az * uz
        C[i, 8] = ux * ux + uy * uy + uz * uz
        C[i, 9], C[i, 10] = RA[bi, i], RB[bi, i]
    return C


@nb.njit(cache=True, fastmath=False, inline="always")
def _prim(dx, dy, dz, C, i):
    """Primitive i (its :func:`_cone_consts` row) seen along the unit ray d: the closest approach of
    the ray to its axis -> (d.a, d.u, den, s, interior, t, dist2, dist, r)."""
    da = dx * C[i, 0] + dy * C[i, 1] + dz * C[i, 2]
    du = dx * C[i, 3] + dy * C[i, 4] + dz * C[i, 5]
    aa, au, uu = C[i, 6], C[i, 7], C[i, 8]
    den = uu - du * du
    if den < 1e-18:
        den = 1e-18
    sr = (da * du - au) / den
    interior = 1.0
    s = sr
    if sr <= 0.0:
        s = 0.0
        interior = 0.0
    elif sr >= 1.0:
        s = 1.0
        interior = 0.0
    t = da + s * du
    dist2 = aa + 2.0 * s * au + s * s * uu - t * t
    if dist2 < 1e-18:
        dist2 = 1e-18
    dist = math.sqrt(dist2)
    r = C[i, 9] + s * (C[i, 10] - C[i, 9])
    return da, du, den, s, interior, t, dist2, dist, r


@nb.njit(cache=True, inline="always")
def _cover(C, i, dx, dy, dz, f, sigma, st):
    """Coverage of primitive i at this pixel with its intermediates st[i, :10] = (s, interior, t,
    dist2, dist, r, da, du, den, e), or -1 where it is dropped (behind the camera, or its edge more
    than CUT sigma away)."""
    da, du, den, s, interior, t, dist2, dist, r = _prim(dx, dy, dz, C, i)
    if t <= 1e-6:
        return -1.0
    e = (r - dist) * f / t
    if e < -CUT * sigma:
        return -1.0
    st[i, 0] = s
    st[i, 1] = interior
    st[i, 2] = t
    st[i, 3] = dist2
    st[i, 4] = dist
    st[i, 5] = r
    st[i, 6] = da
    st[i, 7] = du
    st[i, 8] = den
    st[i, 9] = e
    return 1.0 / (1.0 + math.exp(-e / sigma))


@nb.njit(cache=True, inline="always")
def _active(lo, hi, x, act):
    """Indices of the primitives whose footprint on this row contains pixel x -> act[:n]; returns n."""
    na = 0
    for i in range(lo.shape[0]):
        if lo[i] <= x <= hi[i]:
            act[na] = i
            na += 1
    return na


@nb.njit(cache=True, inline="always")
def _row_scratch(P):
    """Per-row work arrays: coverage, depth, shade, occlusion weights and clamp flags, active list,
    per-primitive intermediates st (s, interior, t, dist2, dist, r, da, du, den, e, h2>0, q<1), spans."""
    return (np.zeros(P), np.zeros(P), np.zeros(P), np.zeros(P), np.zeros(P), np.zeros(P, dtype=np.int64),
            np.zeros((P, 12)), np.zeros(P, dtype=np.int64), np.zeros(P, dtype=np.int64))


@nb.njit(cache=True, inline="always")
def _span_scratch(P, W):
    """One state's scratch for its rows (the per-state kernels): span lo, span hi (P,), rays (W, 3)."""
    return np.zeros(P, dtype=np.int64), np.zeros(P, dtype=np.int64), np.empty((W, 3))


@nb.njit(cache=True, inline="always")
def _span_lin(c1, c0, a, b, lo, hi):
    """Intersect [lo, hi] with {x : a <= c1 x + c0 <= b}."""
    if abs(c1) < 1e-12:
        if c0 < a or c0 > b:
            return 1.0, 0.0
        return lo, hi
    x0, x1 = (a - c0) / c1, (b - c0) / c1
    if x0 > x1:
        x0, x1 = x1, x0
    return max(lo, x0), min(hi, x1)


@nb.njit(cache=True, inline="always")
def _row_spans(fp, bi, y, W, lo, hi):
    """Per primitive, the pixel range [lo, hi] of row y inside its image footprint (the 2-D stadium
    around the projected segment, see _footprints); returns the row's overall (xmin, xmax)."""
    xmin, xmax = W, -1
    for i in range(fp.shape[1]):
        u0, v0, u1, v1, R, full = fp[bi, i, 0], fp[bi, i, 1], fp[bi, i, 2], fp[bi, i, 3], fp[bi, i, 4], fp[bi, i, 5]
        if full > 0.0:
            a, b = 0.0, W - 1.0
        else:
            a, b = 1e30, -1e30
            for (cx, cy) in ((u0, v0), (u1, v1)):
                dyy = y - cy
                if abs(dyy) <= R:
                    h = math.sqrt(R * R - dyy * dyy)
                    a, b = min(a, cx - h), max(b, cx + h)
            L = math.sqrt((u1 - u0) ** 2 + (v1 - v0) ** 2)
            if L > 1e-9:
                ex, ey = (u1 - u0) / L, (v1 - v0) / L
                # |n.(p - P0)| <= R and 0 <= e.(p - P0) <= L, with n = (-ey, ex), p = (x, y)
                ra, rb = _span_lin(-ey, ex * (y - v0) + ey * u0, -R, R, -1e30, 1e30)
                ra, rb = _span_lin(ex, ey * (y - v0) - ex * u0, 0.0, L, ra, rb)
                if ra <= rb:
                    a, b = min(a, ra), max(b, rb)
        if a > b:
            lo[i], hi[i] = 1, 0
            continue
        la, hb = int(math.floor(max(a, -1.0))), int(math.ceil(min(b, W * 1.0)))
        lo[i], hi[i] = la, hb
        xmin, xmax = min(xmin, max(la, 0)), max(xmax, min(hb, W - 1))
    return xmin, xmax


@nb.njit(cache=True, inline="always")
def _ray(Kinv, bi, x, y):
    """Unit ray direction through pixel centre (x, y)."""
    px = Kinv[bi, 0, 0] * x + Kinv[bi, 0, 1] * y + Kinv[bi, 0, 2]
    py = Kinv[bi, 1, 0] * x + Kinv[bi, 1, 1] * y + Kinv[bi, 1, 2]
    pz = Kinv[bi, 2, 0] * x + Kinv[bi, 2, 1] * y + Kinv[bi, 2, 2]
    nrm = math.sqrt(px * px + py * py + pz * pz)
    return px / nrm, py / nrm, pz / nrm


@nb.njit(cache=True, inline="always")
def _eval_pixel(C, act, na, dx, dy, dz, f, sigma, al, z, sh, st):
    """Forward model of one pixel over its active primitives (``C``: the state's
    :func:`_cone_consts`): coverage al, front depth z, shading sh and the intermediates st[i] = (s,
    interior, t, dist2, dist, r, da, du, den, e, h2>0, q<1) that the backward pass needs.  Primitives
    that cover the pixel by less than sigmoid(-CUT) (or lie behind the camera) are dropped from act.
    Returns (alpha, reference depth of the most-covering primitive, number of primitives kept)."""
    prod = 1.0
    zref = 0.0
    amax = -1.0
    nk = 0
    for k in range(na):
        i = act[k]
        a_ = _cover(C, i, dx, dy, dz, f, sigma, st)
        if a_ < 0.0:
            continue
        act[nk] = i
        nk += 1
        al[i] = a_
        t, dist2, r = st[i, 2], st[i, 3], st[i, 5]
        h2 = r * r - dist2
        st[i, 10] = 1.0 if h2 > 0.0 else 0.0
        if h2 < 0.0:
            h2 = 0.0
        z[i] = t - math.sqrt(h2 + 0.04 * r * r)
        q = dist2 / (r * r)
        st[i, 11] = 1.0 if q < 1.0 else 0.0
        if q > 1.0:
            q = 1.0
        sh[i] = AMBIENT + (1.0 - AMBIENT) * (1.0 - q)
        prod *= 1.0 - a_
        if a_ > amax:
            amax = a_
            zref = z[i]
    return 1.0 - prod, zref, nk


@nb.njit(cache=True, inline="always")
def _eval_pixel_sil(C, act, na, dx, dy, dz, f, sigma, al, st):
    """:func:`_eval_pixel` for the silhouette alone (the Gauss-Newton pass without colour): the same
    coverage al and intermediates st[i, :10], without depth and shading.  Returns (alpha, number of
    primitives kept)."""
    prod = 1.0
    nk = 0
    for k in range(na):
        i = act[k]
        a_ = _cover(C, i, dx, dy, dz, f, sigma, st)
        if a_ < 0.0:
            continue
        act[nk] = i
        nk += 1
        al[i] = a_
        prod *= 1.0 - a_
    return 1.0 - prod, nk


@nb.njit(cache=True, inline="always")
def _visibility(al, z, act, na, zref, tau, E, clampd):
    """Occlusion weights: E[i] = exp(-max(z_i - zref, -3 tau) / tau) (clampd[i] = 1 where the clamp is
    active); returns the normaliser S = sum al_i E_i + 1e-3 (the background weight)."""
    S = 0.0
    for k in range(na):
        i = act[k]
        dzr = z[i] - zref
        clampd[i] = 1.0 if dzr < -3.0 * tau else 0.0
        E[i] = math.exp(-max(dzr, -3.0 * tau) / tau)
        S += al[i] * E[i]
    return S + 1e-3


@nb.njit(cache=True, inline="always")
def _shade_sum(al, E, S, sh, color, act, na):
    """Visibility-weighted shaded albedo sum_i W_i shade_i albedo_i (before the alpha factor)."""
    Q0 = 0.0
    Q1 = 0.0
    Q2 = 0.0
    for k in range(na):
        i = act[k]
        Wn = al[i] * E[i] / S
        Q0 += Wn * sh[i] * color[i, 0]
        Q1 += Wn * sh[i] * color[i, 1]
        Q2 += Wn * sh[i] * color[i, 2]
    return Q0, Q1, Q2


@nb.njit(cache=True, inline="always")
def _alpha_row(C, Kinv, fp, bi, y, W, f, sigma, cut, lo, hi, rays, row_o):
    """Silhouette coverage only (the scoring path: no depth, occlusion or shading) of row y of state
    bi into row_o (W,) (C: its :func:`_cone_consts`; lo, hi: the row's span scratch, rays (W, 3)) ->
    the span (xmin, xmax) it wrote (pixels outside it are left as they are).  A primitive whose edge
    is more than ``cut`` sigma away is dropped at that pixel.  Primitive by primitive over its own
    span (no per-pixel search for the primitives that reach it), each pixel's product of (1 - coverage)
    taken in primitive order: the same numbers as a pixel-by-pixel pass."""
    xmin, xmax = _row_spans(fp, bi, y, W, lo, hi)
    for x in range(xmin, xmax + 1):
        rays[x, 0], rays[x, 1], rays[x, 2] = _ray(Kinv, bi, x, y)
        row_o[x] = 1.0
    ncut = -cut * sigma
    for i in range(lo.shape[0]):
        x0, x1 = max(lo[i], xmin), min(hi[i], xmax)
        for x in range(x0, x1 + 1):
            _, _, _, _, _, t, _, dist, r = _prim(rays[x, 0], rays[x, 1], rays[x, 2], C, i)
            if t > 1e-6:
                e = (r - dist) * f / t
                if e > ncut:
                    row_o[x] *= 1.0 - 1.0 / (1.0 + math.exp(-e / sigma))
    for x in range(xmin, xmax + 1):
        row_o[x] = 1.0 - row_o[x]
    return xmin, xmax


@nb.njit(cache=True, parallel=True, fastmath=False)
def _forward(A, Bv, RA, RB, Kinv, F, color, part, fp, H, W, sigma, tau, alpha_o, parts_o, rgb_o, depth_o,
             want_parts, want_rgb, want_depth, cut):
    nB, P = A.shape[0], A.shape[1]
    for job in nb.prange(nB * H):
        bi = job // H
        y = job % H
        f = F[bi]
        al, z, sh, E, clampd, act, st, lo, hi = _row_scratch(P)
        C = _cone_consts(A, Bv, RA, RB, bi)
        if not (want_parts or want_rgb or want_depth):
            _alpha_row(C, Kinv, fp, bi, y, W, f, sigma, cut, lo, hi, np.empty((W, 3)), alpha_o[bi, y])
            continue
        xmin, xmax = _row_spans(fp, bi, y, W, lo, hi)
        for x in range(xmin, xmax + 1):
            na = _active(lo, hi, x, act)
            if na == 0:
                continue
            dx, dy, dz = _ray(Kinv, bi, x, y)
            alpha, zref, na = _eval_pixel(C, act, na, dx, dy, dz, f, sigma, al, z, sh, st)
            if na == 0:
                continue
            S = _visibility(al, z, act, na, zref, tau, E, clampd)
            c0, c1, c2 = _shade_sum(al, E, S, sh, color, act, na)
            dep = 0.0
            for k in range(na):
                i = act[k]
                Wn = al[i] * E[i] / S
                if want_parts:
                    parts_o[bi, part[i], y, x] += alpha * Wn
                dep += Wn * z[i]
            alpha_o[bi, y, x] = alpha
            if want_rgb:
                rgb_o[bi, y, x, 0] = alpha * c0
                rgb_o[bi, y, x, 1] = alpha * c1
                rgb_o[bi, y, x, 2] = alpha * c2
            if want_depth:
                depth_o[bi, y, x] = dep * dz


@nb.njit(cache=True, parallel=True, fastmath=False)
def _forward_alpha(A, Bv, RA, RB, Kinv, F, fp, H, W, sigma, cut, alpha_o):
    """The silhouette alone of many states (the coarse scoring): :func:`_forward`'s alpha, parallel
    over the batch, with one set of row scratch per state instead of per row."""
    nB, P = A.shape[0], A.shape[1]
    for bi in nb.prange(nB):
        f = F[bi]
        lo, hi, rays = _span_scratch(P, W)
        C = _cone_consts(A, Bv, RA, RB, bi)
        for y in range(H):
            _alpha_row(C, Kinv, fp, bi, y, W, f, sigma, cut, lo, hi, rays, alpha_o[bi, y])


@nb.njit(cache=True, parallel=True, fastmath=False)
def _score_alpha(A, Bv, RA, RB, Kinv, F, fp, H, W, sigma, cut, mask, valid, sums_o):
    """The silhouette's sums against a mask for many states, without the images (the coarse scoring):
    sums_o[b] = (sum a m v, sum (a - a m) v, sum (a^2 - 2 a m) v) over the pixels state b covers
    (a: its coverage as :func:`_forward_alpha` draws it; m, v: mask and valid (H, W)).  With the
    mask's own sum m v and m^2 v they give the IoU's intersection and union and the squared error."""
    nB, P = A.shape[0], A.shape[1]
    for bi in nb.prange(nB):
        f = F[bi]
        lo, hi, rays = _span_scratch(P, W)
        row = np.empty(W)
        C = _cone_consts(A, Bv, RA, RB, bi)
        si = su = sq = 0.0
        for y in range(H):
            xmin, xmax = _alpha_row(C, Kinv, fp, bi, y, W, f, sigma, cut, lo, hi, rays, row)
            for x in range(xmin, xmax + 1):
                a = row[x]
                if a != 0.0:
                    am = a * mask[y, x]
                    v = valid[y, x]
                    si += am * v
                    su += (a - am) * v
                    sq += (a * a - 2.0 * am) * v
        sums_o[bi, 0], sums_o[bi, 1], sums_o[bi, 2] = si, su, sq


@nb.njit(cache=True, parallel=True, fastmath=False)
def _backward(A, Bv, RA, RB, Kinv, F, color, part, fp, H, W, sigma, tau,
              gAl, gPa, gRgb, gDe, gA_o, gB_o, gRa_o, gRb_o):
    nB, P = A.shape[0], A.shape[1]
    for job in nb.prange(nB * H):
        bi = job // H
        y = job % H
        f = F[bi]
        al, z, sh, E, clampd, act, st, lo, hi = _row_scratch(P)
        C = _cone_consts(A, Bv, RA, RB, bi)
        Ppart = np.zeros(N_PARTS)
        xmin, xmax = _row_spans(fp, bi, y, W, lo, hi)
        for x in range(xmin, xmax + 1):
            na = _active(lo, hi, x, act)
            if na == 0:
                continue
            dx, dy, dz = _ray(Kinv, bi, x, y)
            # ---- forward recompute
            alpha, zref, na = _eval_pixel(C, act, na, dx, dy, dz, f, sigma, al, z, sh, st)
            if na == 0:
                continue
            S = _visibility(al, z, act, na, zref, tau, E, clampd)
            Q0, Q1, Q2 = _shade_sum(al, E, S, sh, color, act, na)
            for p in range(N_PARTS):
                Ppart[p] = 0.0
            for k in range(na):
                i = act[k]
                Ppart[part[i]] += al[i] * E[i] / S
            g0, g1, g2 = gRgb[bi, y, x, 0], gRgb[bi, y, x, 1], gRgb[bi, y, x, 2]
            gD = gDe[bi, y, x] * dz
            gal_tot = gAl[bi, y, x] + g0 * Q0 + g1 * Q1 + g2 * Q2
            for p in range(N_PARTS):
                gal_tot += gPa[bi, p, y, x] * Ppart[p]
            # dL/dW_i and the softmax correction
            sumWg = 0.0
            for k in range(na):
                i = act[k]
                Wn = al[i] * E[i] / S
                gc = g0 * color[i, 0] + g1 * color[i, 1] + g2 * color[i, 2]
                gW = alpha * gPa[bi, part[i], y, x] + alpha * gc * sh[i] + gD * z[i]
                sumWg += Wn * gW
            for k in range(na):
                i = act[k]
                Wn = al[i] * E[i] / S
                gc = g0 * color[i, 0] + g1 * color[i, 1] + g2 * color[i, 2]
                gW = alpha * gPa[bi, part[i], y, x] + alpha * gc * sh[i] + gD * z[i]
                gw = (gW - sumWg) / S
                # w = al * E  -> al and z
                g_al = gw * E[i]
                g_z = gD * Wn
                if clampd[i] == 0.0:
                    g_z += -gw * al[i] * E[i] / tau
                g_sh = Wn * alpha * gc
                # alpha = 1 - prod(1 - al_j): d alpha / d al_i = prod_{j != i} (1 - al_j)
                pe = 1.0
                for kk in range(na):
                    j = act[kk]
                    if j != i:
                        pe *= 1.0 - al[j]
                g_al += gal_tot * pe
                g_e = g_al * al[i] * (1.0 - al[i]) / sigma
                g_t, g_dist2, g_r = _scalar_grads(g_e, g_z, g_sh, st, i, f)
                gAx, gAy, gAz, gBx, gBy, gBz, g_ra, g_rb = _geom_grad(g_t, g_dist2, g_r, st, i, A, Bv, RA, RB, bi,
                                                                      dx, dy, dz)
                gA_o[bi, y, i, 0] += gAx
                gA_o[bi, y, i, 1] += gAy
                gA_o[bi, y, i, 2] += gAz
                gB_o[bi, y, i, 0] += gBx
                gB_o[bi, y, i, 1] += gBy
                gB_o[bi, y, i, 2] += gBz
                gRa_o[bi, y, i] += g_ra
                gRb_o[bi, y, i] += g_rb


@nb.njit(cache=True, inline="always")
def _scalar_grads(g_e, g_z, g_sh, st, i, f):
    """(dL/de, dL/dz, dL/dshade) of primitive i at this pixel -> (dL/dt, dL/ddist2, dL/dr)."""
    t, dist2, dist, r, e = st[i, 2], st[i, 3], st[i, 4], st[i, 5], st[i, 9]
    # e = (r - dist) f / t
    g_r = g_e * f / t
    g_dist = -g_e * f / t
    g_t = -g_e * e / t
    # z = t - sqrt(h2 + 0.04 r^2), h2 = max(r^2 - dist2, 0)
    h2 = r * r - dist2
    if h2 < 0.0:
        h2 = 0.0
    sq = math.sqrt(h2 + 0.04 * r * r)
    g_t += g_z
    g_h2 = -g_z / (2.0 * sq)
    g_r += -g_z * 0.04 * r / sq
    g_dist2 = g_dist / (2.0 * dist)
    if st[i, 10] > 0.0:
        g_r += g_h2 * 2.0 * r
        g_dist2 -= g_h2
    # shade = amb + (1 - amb)(1 - min(dist2 / r^2, 1))
    if st[i, 11] > 0.0:
        g_dist2 += -g_sh * (1.0 - AMBIENT) / (r * r)
        g_r += g_sh * (1.0 - AMBIENT) * 2.0 * dist2 / (r * r * r)
    if dist2 <= 1e-18:
        g_dist2 = 0.0
    return g_t, g_dist2, g_r


@nb.njit(cache=True, inline="always")
def _scalar_grads_e(st, i, f):
    """:func:`_scalar_grads` (1, 0, 0): the silhouette's basis, d e = 1 (no depth or shading terms,
    which add only zeros there) -> (de/dt, de/ddist2, de/dr)."""
    t, dist2, dist, e = st[i, 2], st[i, 3], st[i, 4], st[i, 9]
    g_r = f / t
    g_dist = -1.0 * f / t
    g_t = -1.0 * e / t
    g_dist2 = g_dist / (2.0 * dist)
    if dist2 <= 1e-18:
        g_dist2 = 0.0
    return g_t, g_dist2, g_r


@nb.njit(cache=True, inline="always")
def _geom_grad(g_t, g_dist2, g_r, st, i, A, Bv, RA, RB, bi, dx, dy, dz):
    """(dL/dt, dL/ddist2, dL/dr) -> gradients w.r.t. the end points A, B (camera frame) and radii."""
    s, interior, t = st[i, 0], st[i, 1], st[i, 2]
    da, du, den = st[i, 6], st[i, 7], st[i, 8]
    # geometry: t = da + s du; dist2 = |c|^2 - t^2, c = A + s U; r = ra + s (rb - ra)
    ax, ay, az = A[bi, i, 0], A[bi, i, 1], A[bi, i, 2]
    ux, uy, uz = Bv[bi, i, 0] - ax, Bv[bi, i, 1] - ay, Bv[bi, i, 2] - az
    cx, cy, cz = ax + s * ux, ay + s * uy, az + s * uz
    wx, wy, wz = cx - t * dx, cy - t * dy, cz - t * dz      # c - t d
    g_s = g_t * du + g_dist2 * 2.0 * (wx * ux + wy * uy + wz * uz) + g_r * (RB[bi, i] - RA[bi, i])
    gAx = g_t * dx + g_dist2 * 2.0 * wx
    gAy = g_t * dy + g_dist2 * 2.0 * wy
    gAz = g_t * dz + g_dist2 * 2.0 * wz
    gUx = g_t * s * dx + g_dist2 * 2.0 * s * wx
    gUy = g_t * s * dy + g_dist2 * 2.0 * s * wy
    gUz = g_t * s * dz + g_dist2 * 2.0 * s * wz
    if interior > 0.0:
        # s = (da du - au) / den
        gAx += g_s * (dx * du - ux) / den
        gAy += g_s * (dy * du - uy) / den
        gAz += g_s * (dz * du - uz) / den
        nx, ny, nz = da * dx - ax, da * dy - ay, da * dz - az          # dN/dU
        ex, ey, ez = 2.0 * (ux - du * dx), 2.0 * (uy - du * dy), 2.0 * (uz - du * dz)  # dden/dU
        gUx += g_s * (nx - s * ex) / den
        gUy += g_s * (ny - s * ey) / den
        gUz += g_s * (nz - s * ez) / den
    return gAx - gUx, gAy - gUy, gAz - gUz, gUx, gUy, gUz, g_r * (1.0 - s), g_r * s


@nb.njit(cache=True, parallel=True, fastmath=False)
def _gauss_newton(A, Bv, RA, RB, Kinv, F, color, fp, H, W, sigma, tau, M, mask, tgt, valid, w_sil, w_rgb,
                  want_j, alpha_o, JtJ_o, Jtr_o, cost_o, ext_o):
    """Gauss-Newton normal equations of the pixel residuals in one pass, without materialising J.

    Residuals per pixel: w_sil * valid * (alpha - mask) and, when w_rgb > 0, w_rgb * valid *
    (rgb_c - tgt_c).  M (B, P, 6, 9): d(A_i, B_i)/d state of each primitive.  Per (batch, row):
    JtJ_o (9 x 9), Jtr_o (9) and cost_o (sum of squared residuals); alpha_o (B, H, W) the silhouette.
    With want_j False only the cost and alpha are computed (the LM trial step).  ``ext_o`` (B, H, 11)
    (silhouette alone; last axis empty: skipped; filled also without want_j): the statistics of one
    more column, every primitive's edge moved outward by d px (d e_i / d d = 1):
    [J^T J_d (9), J_d^T J_d, J_d^T r] of the silhouette residuals."""
    nB, P = A.shape[0], A.shape[1]
    use_rgb = w_rgb > 0.0
    use_off = ext_o.shape[2] > 0 and not use_rgb
    for job in nb.prange(nB * H):
        bi = job // H
        y = job % H
        f = F[bi]
        al, z, sh, E, clampd, act, st, lo, hi = _row_scratch(P)
        G = np.zeros((3, 9))         # d(e, z, shade)/d state of one primitive
        Jr = np.zeros((4, 9))        # rows: alpha, r, g, b
        res = np.zeros(4)
        coef = np.zeros((4, 3))
        jtj = np.zeros((9, 9))
        jtr = np.zeros(9)
        ext = np.zeros(11)
        cost = 0.0
        C = _cone_consts(A, Bv, RA, RB, bi)
        xmin, xmax = _row_spans(fp, bi, y, W, lo, hi)
        for x in range(W):
            v = valid[y, x]
            if v == 0.0:
                continue
            na = 0
            if xmin <= x <= xmax:
                na = _active(lo, hi, x, act)
            alpha = 0.0
            Q0 = 0.0
            Q1 = 0.0
            Q2 = 0.0
            S = 1.0
            dx, dy, dz = 0.0, 0.0, 1.0
            if na > 0:
                dx, dy, dz = _ray(Kinv, bi, x, y)
                if use_rgb:
                    alpha, zref, na = _eval_pixel(C, act, na, dx, dy, dz, f, sigma, al, z, sh, st)
                else:
                    alpha, na = _eval_pixel_sil(C, act, na, dx, dy, dz, f, sigma, al, st)
                    zref = 0.0
            if na > 0:
                if use_rgb:
                    S = _visibility(al, z, act, na, zref, tau, E, clampd)
                    Q0, Q1, Q2 = _shade_sum(al, E, S, sh, color, act, na)
                alpha_o[bi, y, x] = alpha
            nres = 1
            res[0] = w_sil * v * (alpha - mask[y, x])
            if use_rgb:
                nres = 4
                res[1] = w_rgb * v * (alpha * Q0 - tgt[y, x, 0])
                res[2] = w_rgb * v * (alpha * Q1 - tgt[y, x, 1])
                res[3] = w_rgb * v * (alpha * Q2 - tgt[y, x, 2])
            for o in range(nres):
                cost += res[o] * res[o]
            if (not want_j and not use_off) or na == 0:
                continue
            for o in range(nres):
                for c in range(9):
                    Jr[o, c] = 0.0
            nj = 0                                      # primitives that add to this pixel's derivative
            jd = 0.0                                    # d res[0] / d outward offset
            for k in range(na):
                i = act[k]
                pe = 1.0
                for kk in range(na):
                    j = act[kk]
                    if j != i:
                        pe *= 1.0 - al[j]
                dal = al[i] * (1.0 - al[i]) / sigma            # d al_i / d e_i
                if not use_rgb and pe * dal < DAL_MIN:
                    continue                  # deep inside or outside its edge (or covered): a derivative below
                nj += 1                       # DAL_MIN of an edge pixel's 1 / (4 sigma), its J^T J term below its square
                # d output / d (e_i, z_i, shade_i)
                coef[0, 0] = w_sil * v * pe * dal
                coef[0, 1] = 0.0
                coef[0, 2] = 0.0
                if use_rgb:
                    Qs = (Q0, Q1, Q2)
                    for c in range(3):
                        diff = (sh[i] * color[i, c] - Qs[c]) / S
                        dw_dz = 0.0 if clampd[i] > 0.0 else -al[i] * E[i] / tau
                        coef[1 + c, 0] = w_rgb * v * (pe * Qs[c] + alpha * diff * E[i]) * dal
                        coef[1 + c, 1] = w_rgb * v * alpha * diff * dw_dz
                        coef[1 + c, 2] = w_rgb * v * alpha * (al[i] * E[i] / S) * color[i, c]
                if not use_rgb and coef[0, 0] == 0.0:
                    continue                          # a saturated pixel: no derivative
                jd += coef[0, 0]
                if not want_j:
                    continue
                # d (e, z, shade) / d (A_i, B_i), contracted with M_i -> G (3 x 9); the silhouette
                # alone needs only d e
                for bas in range(3 if use_rgb else 1):
                    if use_rgb:
                        g_t, g_dist2, g_r = _scalar_grads(1.0 if bas == 0 else 0.0, 1.0 if bas == 1 else 0.0,
                                                          1.0 if bas == 2 else 0.0, st, i, f)
                    else:
                        g_t, g_dist2, g_r = _scalar_grads_e(st, i, f)
                    g6 = _geom_grad(g_t, g_dist2, g_r, st, i, A, Bv, RA, RB, bi, dx, dy, dz)
                    for c in range(9):
                        acc = 0.0
                        for m in range(6):
                            acc += g6[m] * M[bi, i, m, c]
                        G[bas, c] = acc
                if use_rgb:
                    for o in range(nres):
                        for c in range(9):
                            Jr[o, c] += coef[o, 0] * G[0, c] + coef[o, 1] * G[1, c] + coef[o, 2] * G[2, c]
                else:
                    for c in range(9):
                        Jr[0, c] += coef[0, 0] * G[0, c]
            if nj == 0:
                continue
            if use_off:
                for c in range(9):
                    ext[c] += Jr[0, c] * jd
                ext[9] += jd * jd
                ext[10] += jd * res[0]
                if not want_j:
                    continue
            for o in range(nres):
                for c in range(9):
                    jtr[c] += Jr[o, c] * res[o]
                    for c2 in range(c, 9):
                        jtj[c, c2] += Jr[o, c] * Jr[o, c2]
        if use_off:
            for c in range(11):
                ext_o[bi, y, c] = ext[c]
        for c in range(9):
            Jtr_o[bi, y, c] = jtr[c]
            for c2 in range(c, 9):
                JtJ_o[bi, y, c, c2] = jtj[c, c2]
                JtJ_o[bi, y, c2, c] = jtj[c, c2]
        cost_o[bi, y] = cost


def _footprints(A, Bv, RA, RB, K, H, W, sigma, margin=None):
    """Conservative image footprint per (batch, primitive): the projected segment end points
    (u0, v0, u1, v1), a radius R (pixels) and a flag 'full' (cover the whole image: primitive near
    or behind the camera, or not finite).  A perspective round cone lies inside the 2-D stadium of
    radius R around its projected axis: R is the largest projected sphere radius, widened for
    off-axis ellipse elongation (|p|^2 / z^2), plus ``margin`` px (default 10 sigma + 2 px)."""
    shape = A.shape[:2]
    fp = np.empty(shape + (6,))
    c = lambda x, sh: (x if x.shape == sh and x.dtype == np.float64 and x.flags.c_contiguous
                       else np.ascontiguousarray(np.broadcast_to(x, sh), dtype=np.float64))
    _footprints_kernel(c(A, shape + (3,)), c(Bv, shape + (3,)), c(RA, shape), c(RB, shape), c(K, (shape[0], 3, 3)),
                       10.0 * sigma + 2.0 if margin is None else float(margin), fp)
    return fp


@nb.njit(cache=True, error_model="numpy")
def _footprints_kernel(A, Bv, RA, RB, K, pad, fp):
    for bi in range(A.shape[0]):
        fx, fy, cx, cy, skew = K[bi, 0, 0], K[bi, 1, 1], K[bi, 0, 2], K[bi, 1, 2], K[bi, 0, 1]
        for p in range(A.shape[1]):
            r = max(RA[bi, p], RB[bi, p])
            za, zb = A[bi, p, 2], Bv[bi, p, 2]
            zmin = min(za, zb)
            u0 = fx * A[bi, p, 0] / za + skew * A[bi, p, 1] / za + cx
            v0 = fy * A[bi, p, 1] / za + cy
            u1 = fx * Bv[bi, p, 0] / zb + skew * Bv[bi, p, 1] / zb + cx
            v1 = fy * Bv[bi, p, 1] / zb + cy
            na = A[bi, p, 0] * A[bi, p, 0] + A[bi, p, 1] * A[bi, p, 1] + A[bi, p, 2] * A[bi, p, 2]
            nb_ = Bv[bi, p, 0] * Bv[bi, p, 0] + Bv[bi, p, 1] * Bv[bi, p, 1] + Bv[bi, p, 2] * Bv[bi, p, 2]
            elong = max(na / (za * za), nb_ / (zb * zb))
            R = max(fx, fy) * r / max(zmin - r, 1e-9) * elong + pad
            full = (not zmin > r + 1e-4 or not (math.isfinite(u0) and math.isfinite(v0) and math.isfinite(u1)
                                                and math.isfinite(v1) and math.isfinite(R))
                    or abs(u0) > 1e6 or abs(v0) > 1e6 or abs(u1) > 1e6 or abs(v1) > 1e6)
            if full:
                u0 = v0 = u1 = v1 = R = 0.0
            fp[bi, p, 0], fp[bi, p, 1], fp[bi, p, 2], fp[bi, p, 3], fp[bi, p, 4] = u0, v0, u1, v1, R
            fp[bi, p, 5] = 1.0 if full else 0.0


def tail_cut(sigma: float, tail: float):
    """-> (cut in sigma, footprint margin in px or None) of a render that drops soft-edge coverage
    below ``tail`` (0: the full tail, see :class:`~surgipose.render.base.RenderSettings`)."""
    if tail <= 0.0:
        return CUT, None
    k = min(CUT, math.log((1.0 - tail) / tail))
    return k, min(10.0 * sigma + 2.0, k * sigma + 1.0)


def _run_forward(A, Bv, RA, RB, Kn, F, col, prt, H, W, sigma, tau, want_parts, want_rgb, want_depth, tail=0.0):
    """Kernel forward with outputs allocated only where wanted; returns the arrays and the kernel
    state the backward needs.  ``tail`` > 0 (silhouette alone, no backward): coverage below it dropped."""
    nB = A.shape[0]
    Kinv = np.linalg.inv(Kn)
    if tail > 0.0 and (want_parts or want_rgb or want_depth):
        raise ValueError("a render with a tail cut gives the silhouette alone (want_parts/rgb/depth must be off)")
    cut, margin = tail_cut(sigma, tail)
    fp = _footprints(A, Bv, RA, RB, Kn, H, W, sigma, margin)
    alpha = np.zeros((nB, H, W))
    parts = np.zeros((nB, N_PARTS, H, W)) if want_parts else np.zeros((1, 1, 1, 1))
    rgb = np.zeros((nB, H, W, 3)) if want_rgb else np.zeros((1, 1, 1, 1))
    depth = np.zeros((nB, H, W)) if want_depth else np.zeros((1, 1, 1))
    if not (want_parts or want_rgb or want_depth) and nB >= 16:
        _forward_alpha(A, Bv, RA, RB, Kinv, F, fp, H, W, float(sigma), float(cut), alpha)
    else:
        _forward(A, Bv, RA, RB, Kinv, F, col, prt, fp, H, W, float(sigma), float(tau), alpha, parts, rgb, depth,
                 bool(want_parts), bool(want_rgb), bool(want_depth), float(cut))
    return (alpha, parts if want_parts else None, rgb if want_rgb else None, depth if want_depth else None), \
        (A, Bv, RA, RB, Kinv, F, col, prt, fp, H, W, float(sigma), float(tau), tail)


def _run_backward(state, gAl, gPa, gRgb, gDe):
    A, Bv, RA, RB, Kinv, Fn, col, prt, fp, H, W, sigma, tau, tail = state
    if tail > 0.0:
        raise ValueError("a render with a tail cut (RenderSettings.tail) has no gradient")
    nB, P = A.shape[:2]
    z = lambda g, shape: np.zeros(shape) if g is None else np.ascontiguousarray(g.detach().double().numpy())
    gA = np.zeros((nB, H, P, 3))
    gB = np.zeros((nB, H, P, 3))
    gRa = np.zeros((nB, H, P))
    gRb = np.zeros((nB, H, P))
    _backward(A, Bv, RA, RB, Kinv, Fn, col, prt, fp, H, W, sigma, tau, z(gAl, (nB, H, W)),
              z(gPa, (nB, N_PARTS, H, W)), z(gRgb, (nB, H, W, 3)), z(gDe, (nB, H, W)), gA, gB, gRa, gRb)
    return gA.sum(1), gB.sum(1), gRa.sum(1), gRb.sum(1)


def _posed_ends(T, q, K, consts):
    """States (T (B, 4, 4), q (B, 3), K (B, 3, 3), tensors) -> (K, the primitives' end points A, Bv
    (B, P, 3) in the camera frame, R (B, 3, 3), the links' poses and screws from the FK) as numpy."""
    model, links, li, a_l, b_l = consts[:5]
    Tn = T.detach().double().numpy()
    Kn = np.ascontiguousarray(K.detach().double().numpy())
    T_sl, screws = model.fk_links_jac(q.detach().double().numpy(), links)
    nB, R = len(Tn), Tn[:, :3, :3]
    A, Bv = np.empty((nB, len(li), 3)), np.empty((nB, len(li), 3))
    _cone_ends(np.ascontiguousarray(T_sl), li, a_l, b_l, np.ascontiguousarray(R),
               np.ascontiguousarray(Tn[:, :3, 3]), np.zeros((1, 1, 9, 6)), False, A, Bv, np.zeros((1, 1, 6, 9)))
    return Kn, A, Bv, R, T_sl, screws


def silhouette_scores(T, q, K, consts, mask, valid, sigma, tail, w_sil, w_mse):
    """Forward-only silhouette loss of many states against one mask, the images never stored:
    w_sil (1 - soft IoU) + w_mse (pixel-averaged squared difference), over the ``valid`` pixels, as
    :func:`surgipose.objective.loss_terms` / ``total_loss`` give them for the render (T (B, 4, 4),
    q (B, 3), K (B, 3, 3) tensors; mask, valid (H, W) numpy; ``tail``: see :func:`tail_cut`) -> (B,) numpy."""
    RA, RB = consts[5], consts[6]
    Kn, A, Bv = _posed_ends(T, q, K, consts)[:3]
    nB = len(A)
    H, W = mask.shape
    cut, margin = tail_cut(sigma, tail)
    RA, RB = np.broadcast_to(RA, (nB, len(RA))).copy(), np.broadcast_to(RB, (nB, len(RB))).copy()
    fp = _footprints(A, Bv, RA, RB, Kn, H, W, sigma, margin)
    m = np.ascontiguousarray(mask, dtype=np.float64)
    v = np.ascontiguousarray(valid, dtype=np.float64)
    sums = np.zeros((nB, 3))
    _score_alpha(A, Bv, RA, RB, np.linalg.inv(Kn), 0.5 * (Kn[:, 0, 0] + Kn[:, 1, 1]), fp, H, W, float(sigma),
                 float(cut), m, v, sums)
    mv, mmv, npx = float((m * v).sum()), float((m * m * v).sum()), max(float(v.sum()), 1.0)
    union = np.maximum(mv + sums[:, 1], 1e-6)
    return w_sil * (1.0 - sums[:, 0] / union) + w_mse * (mmv + sums[:, 2]) / npx


class PosedRenderFn(torch.autograd.Function):
    """Pose + joints -> images in one step: numpy FK of the primitives, the numba kernels, and the
    chain rule back to T_camera_shaft (as a 4x4 matrix) and q done by hand (joint screws), so the
    real-time path has no per-link torch graph.  ``consts``: see :meth:`PrimitiveRenderer._posed_consts`."""

    @staticmethod
    def forward(ctx, T, q, K, consts, H, W, sigma, tau, want_parts, want_rgb, want_depth, tail=0.0):
        model, links, li, a_l, b_l, RA, RB, col, prt = consts
        Kn, A, Bv, R, T_sl, screws = _posed_ends(T, q, K, consts)
        nB = len(A)
        ctx.geo = None
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:       # the ends in the shaft frame, for backward
            Tp = T_sl[:, li]                                               # (B, P, 4, 4)
            a_s = np.einsum("bpij,pj->bpi", Tp[..., :3, :3], a_l) + Tp[..., :3, 3]
            b_s = np.einsum("bpij,pj->bpi", Tp[..., :3, :3], b_l) + Tp[..., :3, 3]
            ctx.geo = (R, a_s, b_s, screws, li)
        F = 0.5 * (Kn[:, 0, 0] + Kn[:, 1, 1])
        outs, state = _run_forward(A, Bv, np.broadcast_to(RA, (nB, len(RA))).copy(),
                                   np.broadcast_to(RB, (nB, len(RB))).copy(), Kn, F, col, prt, H, W, sigma, tau,
                                   want_parts, want_rgb, want_depth, tail)
        ctx.state = state
        ctx.dtype = T.dtype
        empty = torch.zeros(0, dtype=T.dtype)
        return tuple(torch.from_numpy(o).to(T.dtype) if o is not None else empty for o in outs)

    @staticmethod
    def backward(ctx, gAl, gPa, gRgb, gDe):
        keep = lambda g: None if g is None or g.numel() == 0 else g
        gA, gB, _, _ = _run_backward(ctx.state, keep(gAl), keep(gPa), keep(gRgb), keep(gDe))
        R, a_s, b_s, screws, li = ctx.geo
        gT, gq = ToolModel.point_grads_to_state(R, np.concatenate([a_s, b_s], 1), np.concatenate([gA, gB], 1),
                                                screws, np.concatenate([li, li]))
        t = lambda x: torch.from_numpy(x).to(ctx.dtype)
        return t(gT), t(gq), None, None, None, None, None, None, None, None, None, None


class _RenderFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b, ra, rb, K, f, color, part, H, W, sigma, tau):
        n = lambda x: np.ascontiguousarray(x.detach().double().numpy())
        outs, ctx.state = _run_forward(n(a), n(b), n(ra), n(rb), n(K), n(f), n(color),
                                       part.detach().numpy().astype(np.int64), H, W, sigma, tau, True, True, True)
        ctx.dtype = a.dtype
        return tuple(torch.from_numpy(o).to(a.dtype) for o in outs)

    @staticmethod
    def backward(ctx, gAl, gPa, gRgb, gDe):
        t = lambda x: torch.from_numpy(x).to(ctx.dtype)
        return tuple(t(g) for g in _run_backward(ctx.state, gAl, gPa, gRgb, gDe)) + (None,) * 8


def render_numba(a, b, ra, rb, K, f, color, part, H, W, sigma, tau):
    """Same signature/outputs as render_torch (ra, rb as (B, P)); autograd to a, b, ra, rb."""
    return _RenderFn.apply(a.contiguous(), b.contiguous(), ra.contiguous(), rb.contiguous(), K, f, color, part,
                           int(H), int(W), sigma, tau)


@nb.njit(cache=True)
def _cone_ends(T_sl, li, a_l, b_l, R0, t0, tw, want_j, A, Bv, M):
    """The primitives' end points in the camera frame, A / Bv (B, P, 3) = R0 (T_sl[li] (a | b)) + t0,
    and with ``want_j`` their derivatives M (B, P, 6, 9) (rows 0-2: end a, 3-5: end b) w.r.t. the
    increment x: omega_c x (R0 p) + v_c from the twists ``tw`` (B, L, 9, 6) of each primitive's link."""
    for bi in range(A.shape[0]):
        for p in range(A.shape[1]):
            l = li[p]
            for e in range(2):
                src = a_l if e == 0 else b_l
                # sums of three products in the order np.einsum adds them ((0 + 2) + 1): the same bits
                s0, s1, s2 = src[p, 0], src[p, 1], src[p, 2]
                p0 = (T_sl[bi, l, 0, 0] * s0 + T_sl[bi, l, 0, 2] * s2 + T_sl[bi, l, 0, 1] * s1) + T_sl[bi, l, 0, 3]
                p1 = (T_sl[bi, l, 1, 0] * s0 + T_sl[bi, l, 1, 2] * s2 + T_sl[bi, l, 1, 1] * s1) + T_sl[bi, l, 1, 3]
                p2 = (T_sl[bi, l, 2, 0] * s0 + T_sl[bi, l, 2, 2] * s2 + T_sl[bi, l, 2, 1] * s1) + T_sl[bi, l, 2, 3]
                X0 = R0[bi, 0, 0] * p0 + R0[bi, 0, 2] * p2 + R0[bi, 0, 1] * p1
                X1 = R0[bi, 1, 0] * p0 + R0[bi, 1, 2] * p2 + R0[bi, 1, 1] * p1
                X2 = R0[bi, 2, 0] * p0 + R0[bi, 2, 2] * p2 + R0[bi, 2, 1] * p1
                out = A if e == 0 else Bv
                out[bi, p, 0], out[bi, p, 1], out[bi, p, 2] = X0 + t0[bi, 0], X1 + t0[bi, 1], X2 + t0[bi, 2]
                if want_j:
                    r = 3 * e
                    for c in range(9):
                        o0, o1, o2 = tw[bi, l, c, 0], tw[bi, l, c, 1], tw[bi, l, c, 2]
                        M[bi, p, r, c] = o1 * X2 - o2 * X1 + tw[bi, l, c, 3]
                        M[bi, p, r + 1, c] = o2 * X0 - o0 * X2 + tw[bi, l, c, 4]
                        M[bi, p, r + 2, c] = o0 * X1 - o1 * X0 + tw[bi, l, c, 5]


def gauss_newton_pass(model, links, li, a_l, b_l, RA, RB, col, T0, q0, K, mask, tgt, valid, w_sil, w_rgb, want_j,
                      sigma, tau, offset_prior=None):
    """See :meth:`PrimitiveRenderer.gauss_newton`.  ``T0`` (B, 4, 4) and ``q0`` (B, 3): B states
    against one observation in one parallel pass -> JtJ (B, 9, 9), Jtr (B, 9), cost (B,), alpha (B, H, W),
    and with ``offset_prior`` (silhouette alone) the cost the outline's uniform offset took off (B,)
    (:func:`surgipose.render.base.eliminate_offset`), else None."""
    nB = len(T0)
    T_sl, screws = model.fk_links_jac(q0, links)
    P = len(li)
    R0, t0 = np.ascontiguousarray(T0[:, :3, :3]), np.ascontiguousarray(T0[:, :3, 3])
    A, Bv, M = np.empty((nB, P, 3)), np.empty((nB, P, 3)), np.zeros((nB, P, 6, 9))
    # both ends' d X / d x from the links' increment twists (in the kernel)
    tw = ToolModel.increment_twists(R0, np.zeros((nB, 3)), screws, int(li.max()) + 1) if want_j \
        else np.zeros((1, 1, 9, 6))
    _cone_ends(np.ascontiguousarray(T_sl), li, a_l, b_l, R0, t0, tw, bool(want_j), A, Bv, M)
    H, W = mask.shape
    one = nB == 1                   # (a single state: views, not broadcasts; the same values)
    Kn = K[None] if one and K.ndim == 2 else np.broadcast_to(K, (nB, 3, 3))
    RAb = np.ascontiguousarray(RA[None] if one and RA.ndim == 1 else np.broadcast_to(RA, (nB, P)))
    RBb = np.ascontiguousarray(RB[None] if one and RB.ndim == 1 else np.broadcast_to(RB, (nB, P)))
    fp = _footprints(A, Bv, RAb, RBb, Kn, H, W, sigma)
    alpha = np.zeros((nB, H, W))
    JtJ = np.zeros((nB, H, 9, 9))
    Jtr = np.zeros((nB, H, 9))
    cost = np.zeros((nB, H))
    if tgt is None:
        tgt, w_rgb = np.zeros((1, 1, 3)), 0.0
    offset = offset_prior is not None and w_rgb == 0.0
    ext = np.zeros((nB, H, 11) if offset else (1, 1, 0))
    _gauss_newton(A, Bv, RAb, RBb, np.ascontiguousarray(np.linalg.inv(Kn)), np.full(nB, 0.5 * (K[0, 0] + K[1, 1])), col,
                  fp, H, W, sigma, tau, M, np.ascontiguousarray(mask), np.ascontiguousarray(tgt),
                  np.ascontiguousarray(valid), w_sil, w_rgb, want_j, alpha, JtJ, Jtr, cost, ext)
    JtJ, Jtr, cost = JtJ.sum(1), Jtr.sum(1), cost.sum(1)
    if not offset:
        return JtJ, Jtr, cost, alpha, None
    off = np.array([eliminate_offset(JtJ[b], Jtr[b], e, offset_prior, want_j) for b, e in enumerate(ext.sum(1))])
    return JtJ, Jtr, cost + off, alpha, off
