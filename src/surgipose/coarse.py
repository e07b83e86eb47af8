"""Coarse pose on a single frame (first frame, and whenever tracking is lost).

Two strategies behind one function, :func:`coarse_estimate`:

* ``"paper"`` -- the seed's search: centre of the mask, a 3 x 3 grid of positions parallel to the
  image plane around it, 36 rotations about the camera z axis in [0, 2 pi); every hypothesis is
  refined (batched) and the lowest pixel-averaged loss wins.
* ``"fast"`` (default) -- mask geometry first: the shaft's image line from its two silhouette edges
  near its entry into the image, and its depth from the shaft's known diameter and its width there.
  Hypotheses put the shaft axis in the plane back-projected from that line (inclination x depth x
  roll x wrist pitch / yaw x jaw) and slide each along its axis until its tool tip meets the mask's
  distal end (:func:`line_hypotheses`).  All are scored forward-only on the silhouette; the best few
  of every shaft-direction / depth cell are refined together (batched Levenberg-Marquardt, small
  crops), the distinct best of those at full resolution; a wrist / jaw grid and the 180-degree roll
  twin are tried at the best poses, and the winner gets a final polish (with an exact renderer
  ``fine``, it decides among the best distinct states).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import torch

from .camera import Camera
from .crop import make_observation, make_views, mask_pixels
from .geometry import rotvec_to_matrix
from .joints import q_dvrk_to_model, roll_twin
from .objective import LossWeights, loss_terms, total_loss
from .refine import LMConfig, RefineConfig, refine, refine_lm, refine_lm_batch
from .render.base import RenderSettings


@dataclass
class CoarseConfig:
    mode: str = "fast"                 # fast | paper
    score_size: int = 48
    prescore_size: int = 32            # all hypotheses are scored at this size first, and the best prescore_keep
    prescore_keep: int = 20            # of each shaft-direction / depth cell (_cells) again at score_size (0: all at
                                       # score_size)
    score_tail: float = 1e-3           # the hypotheses' soft edges drawn down to this coverage (0: all; 1e-3
                                       # ranks 12,600 hypotheses alike at 1.2-1.4x the speed)
    score_rgb: bool = False            # rank hypotheses by silhouette + colour (SSIM: slow) or silhouette only
    joint_size: int = 64               # distal crop on which the wrist / jaw grid is scored
    refine_size: int = 128
    full_size: int = 96
    top_k: int = 40                    # distinct candidates refined (Levenberg-Marquardt) without a batched kernel
    score_window: str = "full"         # crop the hypotheses are scored on: "full" (whole mask) or "distal"
    batch_n: int = 72                  # hypotheses refined together (batched Levenberg-Marquardt), 0: off
    batch_per_cell: int = 4            # ... the best of each shaft-direction / depth cell (_stratified)
    batch_iters: int = 6
    batch_size: int = 48               # crop size (both crops) of the batched refinement
    polish_k: int = 4                  # distinct best of the batch refined at full resolution
    lm_iters: int = 6
    final_lm_iters: int = 20           # more Levenberg-Marquardt iterations for the winner
    fine_candidates: int = 3           # with an exact (fine) renderer: distinct best states it refines
    fine_lm_iters: int = 15            # ... with this many Levenberg-Marquardt iterations each
    joint_search_k: int = 2            # best refined candidates whose wrist / jaws are searched again
    joint_keep: int = 6                # joint configurations per candidate refined after that search (the 25-degree
                                       # grid's point nearest an open jaw can rank 7th-11th of 197 even at the true shaft pose)
    fine_joint_keep: int = 3           # ... and after the exact renderer's search at the winner (15 LM iterations each)
    good_cost: float = 0.003           # a refined candidate this good ends the search early
    retry_cost: float = 0.006          # a winner costing more than this is searched again with the mask's shaft line
    retry_turns_deg: tuple = (30.0, -30.0, 90.0)   # turned by these angles (in order, until one
                                       # costs under good_cost; the lowest cost wins): a tool clipped by the image
                                       # border close to its wrist shows too little shaft for the line (() : off)
    n_roll: int = 12
    line_depth_factors: tuple = (0.85, 1.0, 1.15)      # shaft-line hypotheses (line_hypotheses)
    line_incl_deg: tuple = (-15.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
    line_pitch_deg: tuple = (-60.0, -30.0, 0.0, 30.0, 60.0)
    line_yaw_deg: tuple = (-60.0, -30.0, 0.0, 30.0, 60.0)
    line_jaw_deg: tuple = (10.0, 50.0)
    grid_pitch_deg: tuple = (-70.0, -45.0, -20.0, 0.0, 20.0, 45.0, 70.0)
    grid_yaw_deg: tuple = (-70.0, -45.0, -20.0, 0.0, 20.0, 45.0, 70.0)
    grid_jaw_deg: tuple = (0.0, 20.0, 40.0, 60.0, 80.0)
    scan_step_deg: float = 5.0         # then each joint alone (jaw_1, jaw_2, wrist pitch) scanned over its range in these
    scan_rounds: int = 2               # steps, this many rounds, from the grid's best (a jaw the grid missed by half a
                                       # step overlaps the mask too little to score better than the others; 0: off)
    swap_deg: tuple = (-40.0, -25.0, -12.0, 12.0, 25.0, 40.0)   # pitch_swaps tried by joint_recheck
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
    """(distal end px, unit image direction toward the tip, shaft width px, a point on the shaft's
    image line[, the point where the width was measured]).

    The line is the shaft's centre line from its two silhouette edges near its entry into the image
    when they are found, else the principal axis of the mask's half nearest its entry (of the whole
    mask for a tool wholly in view)."""
    H, W = mask.shape
    ys, xs = mask_pixels(mask)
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
    edge = None
    if border.any():
        # the shaft's image direction from the half of the mask nearest its entry into the image
        # (the wrist and jaws bias a whole-mask principal axis)
        dist = np.linalg.norm(pts - entry, axis=1)
        far = pts[dist >= np.percentile(dist, 99.7)].mean(0)
        near = dist < 0.5 * dist.max()
        if near.sum() > 50:
            Xn = pts[near] - pts[near].mean(0)
            _, _, Vn = np.linalg.svd(Xn[:: max(1, len(Xn) // 5000)], full_matrices=False)
            ax = Vn[0] if Vn[0] @ (far - entry) > 0 else -Vn[0]
            c = pts[near].mean(0)
            edge = _shaft_edge_line(mask, entry, float(dist.max()), ax)
    if edge is not None:                     # the shaft's edges: not biased where the border clips it
        c, ax, width = edge                  # the width measured on the shaft itself, not on the wrist
        band_c = c
    else:
        width, band_c = _band_width(pts, c, ax)
    return (far, ax, max(width, 2.0), c) + ((band_c,) if with_band else ())


def _band_width(pts: np.ndarray, c: np.ndarray, ax: np.ndarray):
    """Width (px) across the line (c, ax): the perpendicular spread of the mask in a band 35-80 % of
    the way from the tip back, and the centre of that band."""
    X = pts - c
    s = X @ ax
    perp = X @ np.array([-ax[1], ax[0]])
    smax, smin = s.max(), s.min()
    band = (s < smax - 0.35 * (smax - smin)) & (s > smax - 0.8 * (smax - smin))
    if band.sum() < 20:
        band = np.ones_like(s, bool)
    return float(np.percentile(perp[band], 98) - np.percentile(perp[band], 2)), pts[band].mean(0)


def _shaft_edge_line(mask: np.ndarray, entry: np.ndarray, reach: float, guess: np.ndarray):
    """The shaft's image centre line from its two silhouette edges near its entry into the image
    (contour points off the image border within half the mask's reach of the entry) -> (point, unit
    direction along ``guess``, the shaft's width there in px) or None.  A principal axis of the mask
    pixels leans toward the image border wherever the border clips the shaft obliquely (25 deg in one
    test view)."""
    import cv2

    H, W = mask.shape
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return None
    b = np.concatenate([cc[:, 0, :] for cc in cs]).astype(float)
    b = b[(b[:, 0] > 1) & (b[:, 1] > 1) & (b[:, 0] < W - 2) & (b[:, 1] < H - 2)
          & (np.linalg.norm(b - entry, axis=1) < 0.5 * reach)]
    if len(b) < 40:
        return None
    a = guess / np.linalg.norm(guess)
    c = b.mean(0)
    for _ in range(3):                       # both edges together, then each side's robust offset
        n = np.array([-a[1], a[0]])
        off = (b - c) @ n
        sides = [b[off > 0], b[off < 0]]
        if min(len(x) for x in sides) < 15:
            return None
        dirs, mids = [], []
        for side in sides:
            sc = side.mean(0)
            _, sv, Vt = np.linalg.svd(side - sc, full_matrices=False)
            if sv[0] < 3 * max(sv[1], 1e-9):          # not a straight edge
                return None
            dirs.append(Vt[0] if Vt[0] @ a > 0 else -Vt[0])
            mids.append(sc)
        a_new = dirs[0] + dirs[1]
        a_new /= np.linalg.norm(a_new)
        if math.degrees(math.acos(np.clip(a_new @ a, -1, 1))) > 40:
            return None
        a = a_new
        n = np.array([-a[1], a[0]])
        c = 0.5 * (mids[0] + mids[1])
    return c, a, float(abs((mids[0] - mids[1]) @ n))


def _shaft_rotation(d_cam: np.ndarray, roll: float) -> np.ndarray:
    """R_camera_shaft with shaft +z along d_cam, then rolled about it."""
    z = d_cam / np.linalg.norm(d_cam)
    ref = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1) @ rotvec_to_matrix([0, 0, roll])


def line_hypotheses(model, camera: Camera, mask: np.ndarray, cfg: CoarseConfig, turn_deg: float = 0.0):
    """Hypotheses whose shaft axis projects onto the mask's shaft line (:func:`mask_geometry`),
    whatever the wrist does.

    The axis lies in the plane back-projected from that line, through the point whose depth the
    shaft's known diameter and apparent width give; in that plane its inclination is searched
    (positive: the shaft runs away from the camera toward the tip).  For each inclination x depth x
    roll x wrist / jaw state the tool slides along its axis until its tip is nearest the mask's
    distal end, so a bent wrist does not pull the shaft off its line (as anchoring the shaft at the
    tip does).  ``turn_deg``: the line turned about its point by this angle (the coarse retry)."""
    far, ax, width, c, band = mask_geometry(mask, with_band=True)
    if turn_deg:
        a = math.radians(turn_deg)
        ax = np.array([math.cos(a) * ax[0] - math.sin(a) * ax[1], math.sin(a) * ax[0] + math.cos(a) * ax[1]])
    f = 0.5 * (camera.fx + camera.fy)
    Kinv = np.linalg.inv(camera.K)
    u_far = Kinv @ np.array([far[0], far[1], 1.0])
    u_far /= np.linalg.norm(u_far)
    qs_w = [q_dvrk_to_model(np.array([p, y, j])) for p in np.radians(cfg.line_pitch_deg)
            for y in np.radians(cfg.line_yaw_deg) for j in np.radians(cfg.line_jaw_deg)]
    qs_w = np.array([q for q in qs_w if model.spec.limits.contains(q)])
    tips = model.tooltip_numpy(qs_w)[:, :3, 3]              # (J, 3) tool tip in the shaft frame
    Ts, qs, tip_z = [], [], []
    z_band = f * 2 * model.shaft_radius / width
    pb = c + ((band - c) @ ax) * ax                      # the width's point on the shaft line
    for zf in cfg.line_depth_factors:
        Xb = Kinv @ np.array([pb[0], pb[1], 1.0]) * z_band * zf
        X2 = Kinv @ np.array([pb[0] + 50 * ax[0], pb[1] + 50 * ax[1], 1.0]) * z_band * zf
        e1 = (X2 - Xb) / np.linalg.norm(X2 - Xb)                # in the plane, parallel to the image
        e3 = Xb - (Xb @ e1) * e1
        e3 /= np.linalg.norm(e3)                                # in the plane, away from the camera
        for inc in np.radians(cfg.line_incl_deg):
            d = math.cos(inc) * e1 + math.sin(inc) * e3
            for roll in np.linspace(0, 2 * math.pi, cfg.n_roll, endpoint=False):
                R = _shaft_rotation(d, roll)
                P0 = Xb + tips @ R.T                            # tips with the shaft origin at Xb
                # slide along d: the closest approach of the line P0 + s d to the distal end's ray
                b_, dd, e = d @ u_far, P0 @ d, P0 @ u_far
                s_ = (b_ * e - dd) / max(1.0 - b_ * b_, 1e-9)
                T = np.zeros((len(tips), 4, 4))
                T[:, :3, :3] = R
                T[:, :3, 3] = Xb + s_[:, None] * d
                T[:, 3, 3] = 1.0
                Ts.append(T)
                qs.append(qs_w)
                tip_z.append(P0[:, 2] + s_ * d[2])
    Ts, qs, tip_z = np.concatenate(Ts), np.concatenate(qs), np.concatenate(tip_z)
    keep = (Ts[:, 2, 3] > 0.01) & (tip_z > 0.01)
    return Ts[keep], qs[keep]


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


def score(renderer, obs, K, T, q, weights: LossWeights, chunk: int = 512, tail: float = 0.0) -> torch.Tensor:
    """Forward-only pixel-averaged loss of each hypothesis (B,); ``tail``: soft-edge coverage below it
    is not drawn (:class:`~surgipose.render.base.RenderSettings`; silhouette scores only)."""
    out = []
    rgb = obs.rgb is not None and weights.rgb > 0
    st = RenderSettings(want_depth=False, want_parts=False, want_rgb=rgb, tail=0.0 if rgb else tail)
    if (not rgb and (weights.parts <= 0 or obs.parts is None) and T.device.type == "cpu"
            and getattr(renderer, "has_silhouette_scores", False)):      # one pass, no images stored
        return renderer.silhouette_scores(T, q, K, obs.mask, obs.valid, weights.silhouette, weights.mask_mse, st)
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
    scored with it at the winner's shaft pose; the cost returned is its cost.

    A winner costing more than ``cfg.retry_cost`` (mode "fast") is searched again with the mask's
    shaft line turned by each of ``cfg.retry_turns_deg`` until one costs under ``cfg.good_cost``; the
    lowest cost wins."""
    cfg = cfg or CoarseConfig()
    t0 = time.perf_counter()
    if mask.sum() < 10:
        raise ValueError("mask too small for a coarse estimate")
    best = _coarse_once(renderer, model, camera, mask, image, cfg, fine, 0.0)
    n = best.n_hypotheses
    if cfg.mode != "paper" and best.loss > cfg.retry_cost:
        for turn in cfg.retry_turns_deg:
            try:
                r = _coarse_once(renderer, model, camera, mask, image, cfg, fine, turn)
            except ValueError:
                continue
            n += r.n_hypotheses
            if r.loss < best.loss:
                best = r
            if best.loss < cfg.good_cost:
                break
    return replace(best, n_hypotheses=n, seconds=time.perf_counter() - t0)


def _coarse_once(renderer, model, camera, mask, image, cfg: CoarseConfig, fine, turn_deg: float) -> CoarseResult:
    """One search of :func:`coarse_estimate` (the shaft line turned by ``turn_deg``)."""
    t0 = time.perf_counter()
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
        Ts, qs = line_hypotheses(model, camera, mask, cfg, turn_deg)
        if len(Ts) == 0:
            raise ValueError("no valid coarse hypothesis (every one puts the tool behind the camera)")
        sw = cfg.weights if cfg.score_rgb else replace(cfg.weights, rgb=0.0)
        img_s = image if cfg.score_rgb else None
        cell = _cells(Ts)
        scores = _cascade_scores(renderer, camera, mask, img_s, wins[0] if cfg.score_window == "full" else win,
                                 Ts, qs, cell, cfg, sw, dtype)
        refined = []
        if cfg.batch_n > 0 and getattr(renderer, "has_gauss_newton", False):
            # batched Levenberg-Marquardt on the best few of every shaft-direction / depth cell: a
            # good hypothesis in the right cell can score worse than thousands of wrong ones
            sel = _stratified(Ts, scores, cell, cfg.batch_per_cell, cfg.batch_n)
            Kb, vb, _ = make_views(camera, mask, None, cfg.batch_size, cfg.batch_size, dtype=dtype)
            Tb, qb, cb = refine_lm_batch(renderer, model, Kb, vb, Ts[sel], qs[sel], LMConfig(max_iters=cfg.batch_iters))
            order = _diverse(Tb, np.argsort(cb), cfg.polish_k, min_mm=2.0, min_deg=5.0)
            cands = [(Tb[i], qb[i]) for i in order if np.isfinite(cb[i])]
        else:
            cands = [(Ts[i], qs[i]) for i in _diverse(Ts, np.argsort(scores), cfg.top_k)]
        # Levenberg-Marquardt on the distinct best at full resolution, in order, until one fits well
        for T, q in cands:
            b = _polish(renderer, model, Ks, views, [(T, q)], lm)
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
            cand = _joint_search(renderer, model, K_j, obs_j, T, q, cfg, sw) + [roll_twin(T, q)]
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
            cand = _joint_search(fine, model, K_j, obs_j, T, q, cfg, sw, cfg.fine_joint_keep) + [roll_twin(T, q)]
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
                          torch.as_tensor(q, dtype=torch.float64), lm, terms="iou")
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
    w = replace(cfg.weights, rgb=0.0)
    obs_j, K_j, _ = make_observation(camera, mask, None, window, cfg.score_size, torch.float32)
    grid, sc = _joint_grid_scores(renderer, model, K_j, obs_j, T, q, cfg, w)
    cands = [(T, grid[i]) for i in torch.argsort(sc).tolist() if sc[i] < 0.98 * sc[-1]][:keep]   # sc[-1]: q itself
    # the shaft turned about the wrist-pitch axis with the pitch undoing it: the same wrist and jaws,
    # another shaft inclination (which a short or end-on shaft barely shows), scored on the whole-mask crop
    swaps = pitch_swaps(model, T, q, np.radians(cfg.swap_deg))
    if swaps:
        Tw = torch.tensor(np.array([T] + [x[0] for x in swaps]), dtype=Ks[0].dtype)
        qw = torch.tensor(np.array([q] + [x[1] for x in swaps]), dtype=Ks[0].dtype)
        ssw = score(renderer, views[0], Ks[0], Tw, qw, w)
        cands += [swaps[i - 1] for i in torch.argsort(ssw).tolist() if i > 0 and ssw[i] < 0.98 * ssw[0]][:1]
    if not cands:
        return None
    return _polish(renderer, model, Ks, views, cands, LMConfig(max_iters=lm_iters))


def pitch_swaps(model, T, q, deltas) -> list:
    """States (T', q') with the shaft turned by each angle of ``deltas`` (rad) about the wrist-pitch
    axis and the wrist pitch changed to undo it: every link beyond the pitch joint keeps its pose in
    the camera frame.  States outside the joint limits are left out."""
    _, screws = model.fk_links_jac(np.asarray(q, float)[None], model.geometry_links)
    ax = [(sg, w[0], o[0]) for i, sg, jt, _, w, o in screws if i == 0 and jt != "prismatic"]
    if not ax:
        return []
    sg, w, o = ax[0]
    out = []
    for d in deltas:
        qn = np.array(q, float)
        qn[0] -= d
        if not model.spec.limits.contains(qn):
            continue
        G = np.eye(4)
        G[:3, :3] = rotvec_to_matrix(w * sg * d)
        G[:3, 3] = o - G[:3, :3] @ o
        out.append((T @ G, qn))
    return out


def _joint_grid_scores(renderer, model, K, obs, T, q, cfg: CoarseConfig, weights: LossWeights):
    """Wrist pitch x yaw x jaw grid (within the limits) at a fixed shaft pose, plus ``q`` last, scored
    forward-only -> (grid (N, 3), scores (N,))."""
    grid = np.concatenate([_joint_grid(tuple(cfg.grid_pitch_deg), tuple(cfg.grid_yaw_deg), tuple(cfg.grid_jaw_deg),
                                       model.spec.limits), np.asarray(q, float)[None]])
    return grid, _score_at(renderer, obs, K, T, grid, weights)


def _score_at(renderer, obs, K, T, qs, weights: LossWeights) -> torch.Tensor:
    """:func:`score` of the joints ``qs`` (N, 3) at one shaft pose ``T`` -> (N,)."""
    return score(renderer, obs, K, torch.tensor(np.broadcast_to(T, (len(qs), 4, 4)), dtype=torch.float32),
                 torch.tensor(qs, dtype=torch.float32), weights)


def _joint_lines(q, joints, cfg: CoarseConfig, limits) -> np.ndarray:
    """Joint values from ``q`` with each joint index of ``joints`` alone set to every ``cfg.scan_step_deg``
    step of [-90, 90] deg, the others held, within the coupled ``limits`` -> (N, 3)."""
    vals = np.radians(np.arange(-90.0, 90.0 + 1e-9, cfg.scan_step_deg))
    cand = np.repeat(np.asarray(q, float)[None], len(vals) * len(joints), 0)
    for k, j in enumerate(joints):
        cand[k * len(vals):(k + 1) * len(vals), j] = vals
    return cand[limits.contains(cand)]


def _yaw_line(q, cfg: CoarseConfig, limits) -> np.ndarray:
    """Joint values from ``q`` with both jaws turned together (the dVRK yaw set to every
    ``cfg.scan_step_deg`` step of [-90, 90] deg, the jaw opening and the wrist pitch held), within the
    coupled ``limits`` -> (N, 3)."""
    q = np.asarray(q, float)
    vals = np.radians(np.arange(-90.0, 90.0 + 1e-9, cfg.scan_step_deg))
    half = 0.5 * (q[1] - q[2])
    cand = np.repeat(q[None], len(vals), 0)
    cand[:, 1], cand[:, 2] = vals + half, vals - half
    return cand[limits.contains(cand)]


@lru_cache(maxsize=8)
def _joint_grid(pitch_deg: tuple, yaw_deg: tuple, jaw_deg: tuple, limits) -> np.ndarray:
    """Model joints (N, 3) of the dVRK pitch x yaw x jaw grid inside ``limits`` (built once per grid)."""
    d = np.radians(np.array([(p, y, j) for p in pitch_deg for y in yaw_deg for j in jaw_deg], float))
    g = q_dvrk_to_model(d)
    g = g[limits.contains(g)]
    g.flags.writeable = False
    return g


def _joint_search(renderer, model, K, obs, T, q, cfg: CoarseConfig, weights: LossWeights, keep: int | None = None):
    """The best ``keep`` (default ``cfg.joint_keep``) (T, q) of the joint grid at a fixed shaft pose,
    and the joint scan (:func:`_joint_scan`) from the grid's best."""
    grid, sc = _joint_grid_scores(renderer, model, K, obs, T, q, cfg, weights)
    order = torch.argsort(sc).tolist()
    out = [(T, grid[i]) for i in order[: cfg.joint_keep if keep is None else keep]]
    if cfg.scan_rounds > 0:
        qs = _joint_scan(renderer, model, K, obs, T, grid[order[0]], float(sc[order[0]]), cfg, weights)
        if qs is not None:
            out.append((T, qs))
    return out


def jaw_scan(renderer, model, camera: Camera, mask: np.ndarray, window, T, q, cfg: CoarseConfig | None = None,
             gain: float = 0.98, yaw: bool = True):
    """Each jaw alone from ``q`` (the other joints held), and both jaws turned together (the dVRK yaw,
    the opening held: :func:`_yaw_line`), over their ranges in ``cfg.scan_step_deg`` steps, scored on
    the distal crop ``window`` at ``cfg.score_size`` by the mean squared silhouette difference alone
    -> the best joints of each of those three lines that score under ``gain`` x ``q``'s, best first
    ((N, 3), N <= 3), or None.  The tracker runs it with the exact mesh and refines each: a jaw that
    lay hidden along the other parts while the view was ambiguous can sit on a local minimum of its
    own once it shows (the LM cannot cross back), between the wrist / jaw grid's points; a closed
    pair can sit at the wrong yaw, which no one jaw's turn reaches (it opens the pair: dvrk_model
    tissue lift seed 6, exact masks, yaw 44 deg where the truth had 16); the soft IoU's edge term, the
    same for every jaw angle, would hide the difference.  ``yaw`` False: the two jaws' lines alone."""
    cfg = cfg or CoarseConfig()
    T, q = np.asarray(T, float), np.asarray(q, float)
    obs, K, _ = make_observation(camera, mask, None, window, cfg.score_size, torch.float32)
    w = replace(cfg.weights, rgb=0.0, silhouette=0.0)
    lines = [_joint_lines(q, (j,), cfg, model.spec.limits) for j in (1, 2)]
    if yaw:
        lines.append(_yaw_line(q, cfg, model.spec.limits))
    sc = _score_at(renderer, obs, K, T, np.concatenate(lines + [q[None]]), w).numpy()     # q itself last
    best, at = [], 0
    for c in lines:
        if len(c):
            i = at + int(np.argmin(sc[at:at + len(c)]))
            if sc[i] < gain * sc[-1]:
                best.append((float(sc[i]), c[i - at]))
        at += len(c)
    if not best:
        return None
    return np.array([b[1] for b in sorted(best, key=lambda b: b[0])])


def _joint_scan(renderer, model, K, obs, T, q, cost: float, cfg: CoarseConfig, weights: LossWeights):
    """Coordinate scans at a fixed shaft pose from the joints ``q`` (scoring ``cost``): jaw_1, jaw_2
    and the wrist pitch in turn, each over its range in ``cfg.scan_step_deg`` steps with the others
    held (within the coupled limits), for ``cfg.scan_rounds`` rounds -> the best joints when they
    score better than ``q``, else None.  The two jaws are nearly separate in the silhouette, so one
    jaw the grid missed is found with the other held, where the grid's coupled (yaw, jaw) steps left
    it between points."""
    best, found = np.asarray(q, float), None
    for _ in range(cfg.scan_rounds):
        moved = False
        for j in (1, 2, 0):
            cand = _joint_lines(best, (j,), cfg, model.spec.limits)
            if len(cand) == 0:
                continue
            sc = _score_at(renderer, obs, K, T, cand, weights)
            i = int(torch.argmin(sc))
            if float(sc[i]) < cost:
                best, cost, found, moved = cand[i], float(sc[i]), cand[i], True
        if not moved:
            break
    return found


def _distinct(T1, q1, T2, q2, mm: float = 2.0, deg: float = 5.0) -> bool:
    """Two refined states are different answers (not one basin reached twice)."""
    from .geometry import rotation_angle

    return bool(np.linalg.norm(T1[:3, 3] - T2[:3, 3]) * 1e3 > mm
                or math.degrees(rotation_angle(T1[:3, :3], T2[:3, :3])) > deg
                or np.degrees(np.abs(np.asarray(q1) - np.asarray(q2))).max() > deg)


def _cascade_scores(renderer, camera, mask, image, window, Ts, qs, cell, cfg: CoarseConfig, weights,
                    dtype) -> np.ndarray:
    """Forward-only scores of the hypotheses on ``window`` at ``cfg.score_size``: with
    ``cfg.prescore_size`` (smaller), all are scored at that size first and only the best
    ``cfg.prescore_keep`` of every cell (``cell``: :func:`_cells` of ``Ts``, which :func:`_stratified`
    draws from) again at full size; the others score inf."""
    def at(size, idx):
        obs, K, _ = make_observation(camera, mask, image, window, size, dtype)
        return score(renderer, obs, K, torch.tensor(Ts[idx], dtype=dtype), torch.tensor(qs[idx], dtype=dtype),
                     weights, tail=cfg.score_tail).numpy()

    if not 0 < cfg.prescore_size < cfg.score_size:
        return at(cfg.score_size, slice(None))
    pre = at(cfg.prescore_size, slice(None))
    order = np.argsort(pre, kind="stable")
    rank = np.empty(len(order), np.int64)
    ranked_cells = cell[order]
    for c in np.unique(cell):          # each hypothesis' rank within its cell
        m = ranked_cells == c
        rank[order[m]] = np.arange(int(m.sum()))
    keep = np.nonzero(rank < max(cfg.prescore_keep, 1))[0]
    out = np.full(len(Ts), np.inf)
    out[keep] = at(cfg.score_size, keep)
    return out


def _cells(Ts: np.ndarray) -> np.ndarray:
    """Cell index of each hypothesis: shaft direction (15 deg bins of inclination and of image
    direction) x depth (5 mm bins of the shaft origin)."""
    d = Ts[:, :3, 2]
    inc = np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    key = np.stack([np.round(inc / 15), np.round(az / 15) % 24, np.round(Ts[:, 2, 3] / 0.005)], 1).astype(np.int64)
    return np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)


def _stratified(Ts: np.ndarray, scores: np.ndarray, cell: np.ndarray, per_cell: int, n: int) -> np.ndarray:
    """Indices of up to ``n`` scored hypotheses: the ``per_cell`` best distinct ones of every cell
    (``cell``: :func:`_cells` of ``Ts``), taken round-robin (every cell's best, in score order, then every
    cell's second, ...); one left unscored by the prescore (inf) is never taken."""
    order = np.argsort(scores)
    order = order[np.isfinite(scores[order])]
    ranked = []                              # (rank within its cell, score, index)
    for c in np.unique(cell[order]):
        members = order[cell[order] == c]
        ranked += [(k, scores[i], i) for k, i in enumerate(_diverse(Ts, members[: 20 * per_cell], per_cell,
                                                                     min_mm=2.0, min_deg=10.0))]
    ranked.sort()                            # every cell's best first, then every cell's second, ...
    return np.array([i for _, _, i in ranked[:n]], dtype=np.int64)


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
