"""Coarse pose on a single frame (first frame, and whenever tracking is lost).

Two strategies behind one function, :func:`coarse_estimate`:

* ``"paper"`` -- the seed's search: centre of the mask, a 3 x 3 grid of positions parallel to the
  image plane around it, 36 rotations about the camera z axis in [0, 2 pi); every hypothesis is
  refined (batched) and the lowest pixel-averaged loss wins.
* ``"fast"`` (default) -- mask geometry first: the 3-D shaft axis from the shaft's two silhouette
  edges, and (always) depth from the shaft's known diameter and the mask's width with the in-plane
  direction from the mask's principal axis (+-12 deg), then hypotheses over shaft inclination x roll
  x wrist pitch/yaw x jaw; all are scored forward-only (silhouette) and Levenberg-Marquardt refines
  the distinct best until one fits well; a wrist/jaw grid and the 180-degree roll twin are tried at
  the best poses, and the winner gets a final polish.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .camera import Camera
from .crop import make_observation, make_views
from .geometry import rotvec_to_matrix
from .joints import q_dvrk_to_model, q_model_to_dvrk
from .objective import LossWeights, loss_terms, total_loss
from .refine import LMConfig, RefineConfig, refine, refine_lm
from .render.base import RenderSettings


@dataclass
class CoarseConfig:
    mode: str = "fast"                 # fast | paper
    score_size: int = 48
    score_rgb: bool = False            # rank hypotheses by silhouette + colour (SSIM: slow) or silhouette only
    joint_size: int = 64               # distal crop on which the wrist / jaw grid is scored
    refine_size: int = 128
    full_size: int = 96
    top_k: int = 40                    # distinct candidates refined (Levenberg-Marquardt)
    lm_iters: int = 6
    final_lm_iters: int = 20           # more Levenberg-Marquardt iterations for the winner
    fine_candidates: int = 3           # with an exact (fine) renderer: distinct best states it refines
    fine_lm_iters: int = 15            # ... with this many Levenberg-Marquardt iterations each
    joint_search_k: int = 2            # best refined candidates whose wrist / jaws are searched again
    joint_keep: int = 3                # joint configurations per candidate refined after that search
    good_cost: float = 0.003           # a refined candidate this good ends the search early
    inclinations_deg: tuple = (15.0, 35.0, 55.0, 75.0)
    depth_factors: tuple = (0.7, 0.85, 1.0, 1.15, 1.3)
    direction_offsets_deg: tuple = (-12.0, 0.0, 12.0)   # about the mask's principal axis, in the image
    n_roll: int = 12
    wrist_deg: tuple = (-45.0, 0.0, 45.0)
    jaw_deg: float = 15.0
    jaw_open_deg: tuple = (10.0, 45.0, 75.0)     # jaw openings tried in the shaft-edge hypotheses
    axis_scan_mm: tuple = (-20.0, 6.0, 2.0)      # shaft-edge hypotheses: wrist position along the axis (from, to, step)
    grid_pitch_deg: tuple = (-70.0, -45.0, -20.0, 0.0, 20.0, 45.0, 70.0)
    grid_yaw_deg: tuple = (-70.0, -45.0, -20.0, 0.0, 20.0, 45.0, 70.0)
    grid_jaw_deg: tuple = (0.0, 20.0, 40.0, 60.0, 80.0)
    paper_iters: int = 30
    weights: LossWeights = field(default_factory=LossWeights)


@dataclass
class CoarseResult:
    T_camera_shaft: np.ndarray
    q: np.ndarray
    loss: float
    iou: float
    n_hypotheses: int
    seconds: float
    window: tuple


def mask_geometry(mask: np.ndarray, with_band: bool = False):
    """(distal end px, unit image direction toward the tip, shaft width px, mask centre[, centre of
    the band where the width was measured])."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(float)
    c = pts.mean(0)
    X = pts - c
    sub = X[:: max(1, len(X) // 5000)]
    _, _, Vt = np.linalg.svd(sub, full_matrices=False)
    ax = Vt[0]
    s = X @ ax
    border = (xs == 0) | (ys == 0) | (xs == W - 1) | (ys == H - 1)
    if border.any():
        entry = pts[border].mean(0)
        if (entry - c) @ ax > 0:
            ax = -ax
            s = -s
    else:
        ends = [c + ax * np.percentile(s, 99.5), c - ax * np.percentile(-s, 99.5)]
        db = [min(e[0], e[1], W - 1 - e[0], H - 1 - e[1]) for e in ends]
        if db[1] > db[0]:
            ax, s = -ax, -s
    far = c + ax * np.percentile(s, 99.7)
    if border.any():
        # the shaft's image direction from the half of the mask nearest its entry into the image
        # (the wrist and jaws bias a whole-mask principal axis)
        dist = np.linalg.norm(pts - entry, axis=1)
        far = pts[dist >= np.percentile(dist, 99.7)].mean(0)
        near = dist < 0.5 * dist.max()
        if near.sum() > 50:
            Xn = pts[near] - pts[near].mean(0)
            _, _, Vn = np.linalg.svd(Xn[:: max(1, len(Xn) // 5000)], full_matrices=False)
            an = Vn[0] if Vn[0] @ (far - entry) > 0 else -Vn[0]
            ax = an
            c = pts[near].mean(0)
            X = pts - c
            s = X @ ax
    # width across the shaft: perpendicular spread in a band 35-80% of the way from the tip back
    perp = X @ np.array([-ax[1], ax[0]])
    smax, smin = s.max(), s.min()
    band = (s < smax - 0.35 * (smax - smin)) & (s > smax - 0.8 * (smax - smin))
    if band.sum() < 20:
        band = np.ones_like(s, bool)
    width = float(np.percentile(perp[band], 98) - np.percentile(perp[band], 2))
    if with_band:
        return far, ax, max(width, 2.0), c, pts[band].mean(0)
    return far, ax, max(width, 2.0), c


def _shaft_rotation(d_cam: np.ndarray, roll: float) -> np.ndarray:
    """R_camera_shaft with shaft +z along d_cam, then rolled about it."""
    z = d_cam / np.linalg.norm(d_cam)
    ref = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1) @ rotvec_to_matrix([0, 0, roll])


def fast_hypotheses(model, camera: Camera, mask: np.ndarray, cfg: CoarseConfig):
    """Hypotheses placed so that the tool tip lands on the mask's distal end and the shaft's depth
    agrees with its apparent width (known diameter), for each shaft inclination x roll x wrist."""
    far, ax, width, c, band = mask_geometry(mask, with_band=True)
    f = 0.5 * (camera.fx + camera.fy)
    z_band = f * 2 * model.shaft_radius / width           # depth of the shaft where its width was measured
    Kinv = np.linalg.inv(camera.K)
    r_far = Kinv @ np.array([far[0], far[1], 1.0])
    L_px = float(np.linalg.norm(far - band))
    qs_w = [q_dvrk_to_model(np.array([wp, wy, math.radians(cfg.jaw_deg)]))
            for wp in np.radians(cfg.wrist_deg) for wy in np.radians(cfg.wrist_deg)]
    tips = model.fk_numpy(np.array(qs_w))["tooltip"][:, :3, 3]          # tool tip in the shaft frame
    Ts, qs = [], []
    for inc, sgn, zf, rot in itertools.product(np.radians(cfg.inclinations_deg), (1.0, -1.0), cfg.depth_factors,
                                               np.radians(cfg.direction_offsets_deg)):
        # the width band may fall on the (narrower) wrist when little shaft is visible: scan depth;
        # a bent wrist or open jaws pull the mask's axis off the shaft's: scan the in-plane direction
        c_, s_ = math.cos(rot), math.sin(rot)
        axr = np.array([c_ * ax[0] - s_ * ax[1], s_ * ax[0] + c_ * ax[1]])
        d = np.array([axr[0] * math.cos(inc), axr[1] * math.cos(inc), sgn * math.sin(inc)])
        zb = z_band * zf
        L3 = L_px * zb / f / max(math.cos(inc), 0.2)                # band -> tip along the shaft (m)
        z_tip = max(zb + d[2] * L3, 0.01)
        tip = r_far / r_far[2] * z_tip
        for roll in np.linspace(0, 2 * math.pi, cfg.n_roll, endpoint=False):
            R = _shaft_rotation(d, roll)
            for qw, pt in zip(qs_w, tips):
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = tip - R @ pt
                Ts.append(T)
                qs.append(qw)
    return np.array(Ts), np.array(qs)


def _fit_line(pts):
    c = pts.mean(0)
    _, _, Vt = np.linalg.svd(pts - c, full_matrices=False)
    return c, Vt[0]


def shaft_from_mask(mask: np.ndarray, camera: Camera, radius: float):
    """3-D shaft axis from the two silhouette edges of the shaft (exact for a cylinder of known radius).

    Each edge line back-projects to a plane through the camera centre tangent to the shaft; the axis
    lies at distance ``radius`` inside both planes: n1.p = n2.p = radius.  Returns (point on the axis,
    unit direction toward the tip) in the camera frame, or None when the edges cannot be found."""
    import cv2

    H, W = mask.shape
    far, ax, width, c = mask_geometry(mask)
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(float)
    dist_far = np.linalg.norm(pts - far, axis=1)
    shaft = dist_far > 0.45 * dist_far.max()
    if shaft.sum() < 100:
        return None
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return None
    b = np.concatenate([cc[:, 0, :] for cc in cs]).astype(float)
    inner = (b[:, 0] > 1) & (b[:, 1] > 1) & (b[:, 0] < W - 2) & (b[:, 1] < H - 2)
    b = b[inner & (np.linalg.norm(b - far, axis=1) > 0.45 * dist_far.max())]
    sc, sa = _fit_line(pts[shaft])
    if sa @ ax < 0:
        sa = -sa
    perp = np.array([-sa[1], sa[0]])
    off = (b - sc) @ perp
    sides = [b[off > 0], b[off < 0]]
    if min(len(x) for x in sides) < 20:
        return None
    Kinv = np.linalg.inv(camera.K)
    ray_c = Kinv @ np.array([sc[0], sc[1], 1.0])
    normals = []
    for side in sides:
        for _ in range(2):                   # refit without outliers (the wrist, mask noise)
            lc, la = _fit_line(side)
            dn = np.abs((side - lc) @ np.array([-la[1], la[0]]))
            keep = dn < max(1.5, 2.5 * np.median(dn) + 1e-9)
            if keep.sum() < 10:
                break
            side = side[keep]
        lc, la = _fit_line(side)
        r1 = Kinv @ np.array([lc[0], lc[1], 1.0])
        r2 = Kinv @ np.array([lc[0] + 50 * la[0], lc[1] + 50 * la[1], 1.0])
        n = np.cross(r1, r2)
        n /= np.linalg.norm(n)
        if n @ ray_c < 0:
            n = -n
        normals.append(n)
    N = np.stack(normals)
    d = np.cross(N[0], N[1])
    if np.linalg.norm(d) < 1e-6:
        return None
    d /= np.linalg.norm(d)
    p0 = N.T @ np.linalg.solve(N @ N.T, np.array([radius, radius]))
    if p0[2] <= 0:
        return None
    # orient toward the tip: the projection must move toward the distal end
    uv0 = camera.project(p0[None], distort=False)[0]
    uv1 = camera.project((p0 + 0.01 * d)[None], distort=False)[0]
    if (uv1 - uv0) @ (far - uv0) < 0:
        d = -d
    return p0, d, far


def shaft_hypotheses(model, camera: Camera, mask: np.ndarray, cfg: CoarseConfig):
    """Shaft axis from its edges; search the position along the axis x roll x wrist x jaw."""
    sh = shaft_from_mask(mask, camera, model.shaft_radius)
    if sh is None:
        return None
    p0, d, far = sh
    Kinv = np.linalg.inv(camera.K)
    r_far = Kinv @ np.array([far[0], far[1], 1.0])
    r_far /= np.linalg.norm(r_far)
    # the axis point closest to the far pixel's ray, then back by the straight-wrist tip distance
    w0 = p0
    a, b_, c_ = d @ d, d @ r_far, r_far @ r_far
    dd, e = d @ w0, r_far @ w0
    lam = (b_ * e - c_ * dd) / max(a * c_ - b_ * b_, 1e-12)
    tip_on_axis = p0 + lam * d
    origin0 = tip_on_axis - 0.0193 * d
    qs_w = [q_dvrk_to_model(np.array([wp, wy, math.radians(jw)]))
            for wp in np.radians(cfg.wrist_deg) for wy in np.radians(cfg.wrist_deg) for jw in cfg.jaw_open_deg]
    Ts, qs = [], []
    for ds in np.arange(cfg.axis_scan_mm[0], cfg.axis_scan_mm[1] + 1e-9, cfg.axis_scan_mm[2]) * 1e-3:
        for roll in np.linspace(0, 2 * math.pi, cfg.n_roll, endpoint=False):
            R = _shaft_rotation(d, roll)
            for qw in qs_w:
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = origin0 + ds * d
                Ts.append(T)
                qs.append(qw)
    return np.array(Ts), np.array(qs)


def paper_hypotheses(model, camera: Camera, mask: np.ndarray, cfg: CoarseConfig):
    """3 x 3 grid around the mask centre x 36 rotations about the camera z axis (seed paper)."""
    _, ax, width, c = mask_geometry(mask)
    f = 0.5 * (camera.fx + camera.fy)
    z = f * 2 * model.shaft_radius / width
    Kinv = np.linalg.inv(camera.K)
    centre = Kinv @ np.array([c[0], c[1], 1.0]) * z
    step = 0.005
    base = _shaft_rotation(np.array([1.0, 0.0, 0.3]), 0.0)
    Ts, qs = [], []
    for gx in (-1, 0, 1):
        for gy in (-1, 0, 1):
            for k in range(36):
                T = np.eye(4)
                T[:3, :3] = rotvec_to_matrix([0, 0, 2 * math.pi * k / 36]) @ base
                T[:3, 3] = centre + np.array([gx * step, gy * step, 0.0])
                Ts.append(T)
                qs.append(np.zeros(3))
    return np.array(Ts), np.array(qs)


def score(renderer, obs, K, T, q, weights: LossWeights, chunk: int = 512) -> torch.Tensor:
    """Forward-only pixel-averaged loss of each hypothesis (B,)."""
    out = []
    st = RenderSettings(want_depth=False, want_parts=False, want_rgb=obs.rgb is not None and weights.rgb > 0)
    with torch.no_grad():
        for i in range(0, len(T), chunk):
            r = renderer.render(T[i:i + chunk], q[i:i + chunk], K, tuple(obs.mask.shape), st)
            out.append(total_loss(loss_terms(r, obs, weights), weights))
    return torch.cat(out)


def coarse_estimate(renderer, model, camera: Camera, mask: np.ndarray, image: np.ndarray | None = None,
                    cfg: CoarseConfig | None = None, fine=None) -> CoarseResult:
    """Pose and joints of the tool on one frame with no prior (see the module docstring).

    ``fine``: an exact renderer (:class:`~surgipose.render.mesh.MeshRenderer`) for the last step: the
    ``cfg.fine_candidates`` best distinct states are refined with it and its cost picks the winner
    (the search renderer's model error can rank a wrong basin first), then the wrist / jaw grid is
    scored with it at the winner's shaft pose; the cost returned is its cost."""
    cfg = cfg or CoarseConfig()
    t0 = time.perf_counter()
    if mask.sum() < 10:
        raise ValueError("mask too small for a coarse estimate")
    dtype = torch.float32
    lm = LMConfig(max_iters=cfg.lm_iters)
    Ks, views, wins = make_views(camera, mask, image if lm.uses_rgb else None, cfg.refine_size, cfg.full_size,
                                 dtype=dtype)
    win = wins[-1]                           # the distal window
    if cfg.mode == "paper":
        Ts, qs = paper_hypotheses(model, camera, mask, cfg)
        obs, K, _ = make_observation(camera, mask, image, win, cfg.score_size, dtype)
        rc = RefineConfig(max_iters=cfg.paper_iters, weights=cfg.weights)
        res = refine(renderer, model, K, obs, torch.tensor(Ts, dtype=dtype), torch.tensor(qs, dtype=dtype), rc)
        order = torch.argsort(res.loss)[:2].tolist()
        cands = [(res.T_camera_shaft[i].double().numpy(), res.q[i].double().numpy()) for i in order if res.ok[i]]
        best = _polish(renderer, model, Ks, views, cands, lm)
    else:
        Ts, qs = fast_hypotheses(model, camera, mask, cfg)
        hyp = shaft_hypotheses(model, camera, mask, cfg)
        if hyp is not None:                  # both sets: the scores decide
            Ts, qs = np.concatenate([hyp[0], Ts]), np.concatenate([hyp[1], qs])
        sw = cfg.weights if cfg.score_rgb else replace(cfg.weights, rgb=0.0)
        img_s = image if cfg.score_rgb else None
        obs, K, _ = make_observation(camera, mask, img_s, win, cfg.score_size, dtype)
        scores = score(renderer, obs, K, torch.tensor(Ts, dtype=dtype), torch.tensor(qs, dtype=dtype), sw)
        order = _diverse(Ts, torch.argsort(scores).numpy(), cfg.top_k)
        # Levenberg-Marquardt on the distinct best, in score order, until one fits well
        refined = []
        for i in order:
            b = _polish(renderer, model, Ks, views, [(Ts[i], qs[i])], lm)
            if b is not None:
                refined.append(b)
                if b[2] < cfg.good_cost:
                    break
        if not refined:
            raise ValueError("no valid coarse hypothesis")
        refined.sort(key=lambda b: b[2])
        finalists = list(refined)
        # the wrist and jaws: a grid of joint values at each of the best shaft poses, scored on the
        # distal crop, the best few refined (a wrong yaw or jaw opening is a local minimum of its own)
        best = refined[0]
        obs_j, K_j, _ = make_observation(camera, mask, img_s, win, cfg.joint_size, dtype)
        for T, q, _, _ in refined[: cfg.joint_search_k]:
            cand = _joint_search(renderer, model, K_j, obs_j, T, q, cfg, sw) + [_roll_flip(T, q)]
            b = _polish(renderer, model, Ks, views, cand, lm)
            if b is not None:
                finalists.append(b)
                if b[2] < best[2]:
                    best = b
    if best is None:
        raise ValueError("no valid coarse hypothesis")
    if cfg.final_lm_iters > 0:               # the winner converges further
        b = _polish(renderer, model, Ks, views, [best[:2]], LMConfig(max_iters=cfg.final_lm_iters))
        if b is not None and b[2] <= best[2]:
            best = b
    if fine is not None:                     # the exact model decides among the best distinct states
        cands = [best[:2]]
        if cfg.mode != "paper":
            for b in sorted(finalists, key=lambda b: b[2]):
                if len(cands) >= cfg.fine_candidates:
                    break
                if all(_distinct(b[0], b[1], T, q) for T, q in cands):
                    cands.append(b[:2])
        b = _polish(fine, model, Ks, views, cands, LMConfig(max_iters=cfg.fine_lm_iters))
        if b is not None:
            best = b
        if cfg.mode != "paper":      # the wrist / jaw grid again, scored by the exact model
            T, q = best[:2]
            cand = _joint_search(fine, model, K_j, obs_j, T, q, cfg, sw) + [_roll_flip(T, q)]
            b = _polish(fine, model, Ks, views, cand, LMConfig(max_iters=cfg.fine_lm_iters))
            if b is not None and b[2] < best[2]:
                best = b
    Tb, qb, cost, iou = best
    return CoarseResult(Tb, qb, float(cost), float(iou), len(Ts), time.perf_counter() - t0, win)


def _polish(renderer, model, Ks, views, cands, lm: LMConfig):
    """Levenberg-Marquardt from each (T, q); the lowest cost -> (T, q, cost, hard IoU) or None."""
    best = None
    for T, q in cands:
        try:
            r = refine_lm(renderer, model, Ks, views, torch.as_tensor(T, dtype=torch.float64),
                          torch.as_tensor(q, dtype=torch.float64), lm)
        except ValueError:
            continue
        if not r.ok[0]:
            continue
        c = float(r.loss[0])
        if best is None or c < best[2]:
            best = (r.T_camera_shaft[0].numpy(), r.q[0].numpy(), c, float(r.terms["hard_iou"][0]))
    return best


def joint_recheck(renderer, model, camera: Camera, mask: np.ndarray, window, Ks, views, T, q,
                  cfg: CoarseConfig | None = None, keep: int = 2, lm_iters: int = 4):
    """The wrist / jaw grid of the coarse estimator at a known shaft pose: when some joint values
    explain the distal silhouette better than ``q`` does, the best ``keep`` are refined -> the best
    (T, q, cost, hard IoU); None when ``q`` already scores best (the usual case: one batched forward
    pass).  The tracker runs it now and then, so that a jaw configuration chosen in an ambiguous view
    is corrected once the view tells.  ``window``: the distal crop window (the tracker's); scored at
    ``cfg.score_size`` (coarser than the coarse estimator's ``joint_size``: it runs every few frames)."""
    cfg = cfg or CoarseConfig()
    T, q = np.asarray(T, float), np.asarray(q, float)
    obs_j, K_j, _ = make_observation(camera, mask, None, window, cfg.score_size, torch.float32)
    grid, sc = _joint_grid_scores(renderer, model, K_j, obs_j, T, q, cfg, replace(cfg.weights, rgb=0.0))
    better = [i for i in torch.argsort(sc).tolist() if sc[i] < 0.98 * sc[-1]][:keep]      # sc[-1]: q itself
    if not better:
        return None
    return _polish(renderer, model, Ks, views, [(T, grid[i]) for i in better], LMConfig(max_iters=lm_iters))


def _roll_flip(T, q):
    """The near-symmetric twin of a state: rolled 180 deg about the shaft with wrist pitch and yaw
    negated (the same silhouette but for the one-sided pin heads and the jaw order)."""
    Tf = T.copy()
    Tf[:3, :3] = T[:3, :3] @ rotvec_to_matrix([0.0, 0.0, math.pi])
    p, y, j = q_model_to_dvrk(q)
    return Tf, q_dvrk_to_model(np.array([-p, -y, j]))


def _joint_grid_scores(renderer, model, K, obs, T, q, cfg: CoarseConfig, weights: LossWeights):
    """Wrist pitch x yaw x jaw grid (within the limits) at a fixed shaft pose, plus ``q`` last, scored
    forward-only -> (grid (N, 3), scores (N,))."""
    grid = [q_dvrk_to_model(np.array([p, y, j])) for p in np.radians(cfg.grid_pitch_deg)
            for y in np.radians(cfg.grid_yaw_deg) for j in np.radians(cfg.grid_jaw_deg)]
    grid = np.array([g for g in grid if model.spec.limits.contains(g)] + [q])
    Tb = np.broadcast_to(T, (len(grid), 4, 4))
    sc = score(renderer, obs, K, torch.tensor(Tb, dtype=torch.float32), torch.tensor(grid, dtype=torch.float32),
               weights)
    return grid, sc


def _joint_search(renderer, model, K, obs, T, q, cfg: CoarseConfig, weights: LossWeights):
    """The best ``joint_keep`` (T, q) of the joint grid at a fixed shaft pose."""
    grid, sc = _joint_grid_scores(renderer, model, K, obs, T, q, cfg, weights)
    return [(T, grid[i]) for i in torch.argsort(sc)[: cfg.joint_keep].tolist()]


def _distinct(T1, q1, T2, q2, mm: float = 2.0, deg: float = 5.0) -> bool:
    """Two refined states are different answers (not one basin reached twice)."""
    from .geometry import rotation_angle

    return bool(np.linalg.norm(T1[:3, 3] - T2[:3, 3]) * 1e3 > mm
                or math.degrees(rotation_angle(T1[:3, :3], T2[:3, :3])) > deg
                or np.degrees(np.abs(np.asarray(q1) - np.asarray(q2))).max() > deg)


def _diverse(Ts: np.ndarray, order: np.ndarray, k: int, min_mm: float = 4.0, min_deg: float = 25.0) -> list:
    """The k best hypotheses that differ from each other (position or orientation)."""
    from .geometry import rotation_angle

    keep = []
    for i in order:
        if all(np.linalg.norm(Ts[i, :3, 3] - Ts[j, :3, 3]) * 1e3 > min_mm
               or math.degrees(rotation_angle(Ts[i, :3, :3], Ts[j, :3, :3])) > min_deg for j in keep):
            keep.append(int(i))
        if len(keep) == k:
            break
    return keep
