"""Temporal smoothing of a tracked trajectory (an option; the SurgiPose paper lists it as future work).

Per-frame fits on SAM2-like masks jitter, and a single bad mask can throw one frame's jaw or wrist
off by 10-15 deg while its neighbours are right.  :func:`smooth_table` replaces every valid frame's
state by a robust estimate from the valid states within ``window`` frames around it, in the tool state
the tracker estimates (``SmoothConfig.method``):

* ``"median"`` (``SmoothConfig``'s default): every coordinate by the **running median** of ``window``
  frames (shaft position and dVRK joints per coordinate; the orientation by the per-component median of the window's
  quaternions, signs aligned with the centre frame's, renormalised): an isolated spike does not move a
  median, a real motion of a few frames' length does;
* ``"local"``: the shaft pose and the wrist pitch and yaw by a **robust local quadratic fit**
  over time (each frame's own window of ``window`` frames; Tukey-biweight iterations drop a bad frame
  from its neighbours' fits).  The rotation is fitted in the tangent space of the frame's own rotation
  (rotation vectors of ``R_i^T R_j``), the position in metres.  A quadratic follows a motion's
  acceleration, which a median or a mean lags; the fit averages the jitter of ~``window`` frames.  The
  jaw opens and closes in a few frames (a step a quadratic would round off), so it takes the running
  median of ``jaw_window`` frames instead.

* ``"information"`` (``surgipose track``'s default): the running median of ``window`` frames first (an
  isolated bad fit is no measurement to weigh), then the whole trajectory at once, each frame weighted
  by **what its own mask shows**.  A silhouette pins some directions of the state (the shaft's position
  across the image, its in-plane direction) to a fraction of a millimetre and barely shows others (the
  roll about the shaft, the inclination against wrist pitch, the depth); a per-frame fit on a noisy mask
  wanders along those.  Each frame's Gauss-Newton information ``H_i`` (``J^T J`` of its silhouette
  residuals at the tracked state, :func:`frame_information`), scaled by ``information_scale`` / the
  video's median fit cost (clean masks weigh more than noisy ones), says how far the frame may move in
  which direction; a constant-velocity prior (second differences of the shaft pose and model joints over
  time, standard deviations ``accel_position`` m/s^2, ``accel_rotation`` rad/s^2, ``accel_joints``
  rad/s^2) joins the frames, and a weak prior on the wrist yaw's first differences (std ``velocity_yaw``
  rad/s) brings a yaw that no frame shows to rest instead of running it on at its last seen speed.
  The state minimising ``sum_i d_i^T (k H_i) d_i + sum_i |a_i / sigma|^2``
  (``d_i``: the departure from the frame's median-filtered fit, in the fit's increments ``[omega, dt,
  dq]``, rotation ``Exp(omega) R``; ``a_i``: the second difference) is found by Gauss-Newton on the
  sparse block-banded system (``information_iters`` linearisations; the yaw prior adds
  ``|(yaw_{i+1} - yaw_i) / (velocity_yaw dt)|^2``).  A direction a frame's mask shows
  stays at that frame's fit; one it does not show is filled in from the neighbours.  The jaw opening
  keeps the median's value (it opens and closes in a few frames).  It needs the information
  (``smooth_table(..., information=...)``; ``surgipose track`` computes it from the masks with
  :func:`surgipose.track.tracked_information`).

The tool tip is then recomputed from the smoothed state by FK, so the table stays consistent.

Frames are only smoothed with frames of the same **segment**: a lost / no-mask frame, a missing
frame or a re-initialisation starts a new one (a jump is not motion).  A median's window stays
centred on its frame, shrinking near a segment's ends (a one-sided median would lag the motion); a
local fit uses what the segment holds of its window on either side (a fit extrapolates without that
lag).  A frame with fewer than 3 valid frames of its segment in its window, and invalid frames, are
left as they are.

Measured (``local`` with ``window=11`` against the median of 5): on the 16 60-frame bench rows (both tool
models, exact and noisy masks) mean tool-tip rotation error 0.99 -> 0.87 deg, ADE 0.51 -> 0.45 mm, jaw
unchanged, within 5 mm / 5 deg on average unchanged; on a 300-frame noisy dvrk_model video ADE 0.84 ->
0.67 mm.  But where the motion turns faster than a quadratic over the window follows (the 30-frame demo,
exact masks) it rounds the turns: ADE 0.53 mm against the median's 0.13 and the raw 0.20 (window 7:
0.23).  ``local`` suits long noisy videos of slow motion.

Measured (``information`` against the median of 5, same tracked tables): over the 8 noisy 60-frame bench
rows within 5 mm / 5 deg is at least 0.967 on every row (median: 0.900 on dvrk_model needle pickup, 0.950
built-in needle pickup) and ADE 0.73-1.01 mm (median 0.81-1.10); on the 30-frame demo (fast motion, exact
masks) ADE 0.16 mm against the median's 0.13 (raw 0.20): a prior rounds fast motion a little where a
median does not.  The numbers are in the README.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import matrix_from_quat_xyzw, np_skew, quat_xyzw_from_matrix, rotvec_from_matrix, rotvec_to_matrix
from .joints import q_dvrk_to_model, q_model_to_dvrk
from .table import KinematicsTable


METHODS = ("information", "local", "median")


@dataclass
class SmoothConfig:
    window: int = 5            # frames (odd): window // 2 frames on each side
    method: str = "median"     # "median" (running median), "local" (robust local quadratic; jaw by median) or
                               # "information" (median, then information-weighted; needs the information):
                               # module docstring
    jaw_window: int = 5        # "local": the jaw's running-median window (odd)
    degree: int = 2            # "local": degree of the polynomial in time
    tukey_c: float = 4.685     # "local": Tukey biweight cut-off, x the window's robust residual scale
    robust_iters: int = 3      # "local": fits per frame, the first unweighted, each next weighted by the last one's
                               # residuals (1: plain least squares)
    information_scale: float = 1.5    # "information": a frame's H_i weighs this / the video's median fit cost
    accel_position: float = 2.0       # "information": prior std of the shaft origin's acceleration (m/s^2)
    accel_rotation: float = 16.0      # "information": ... of the shaft's angular acceleration (rad/s^2)
    accel_joints: float = 45.0        # "information": ... of the joints' (wrist pitch, jaws) acceleration (rad/s^2)
    velocity_yaw: float | None = 5.0  # "information": prior std of the wrist yaw's velocity (rad/s; None: no such
                                      # prior): a yaw no frame shows comes to rest instead of running on at its
                                      # last speed
    information_iters: int = 3        # "information": Gauss-Newton linearisations

    def __post_init__(self):
        for name in ("window", "jaw_window"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                what = "smoothing window" if name == "window" else "jaw smoothing window"
                raise ValueError(f"{what} must be an odd number of frames >= 1 (got {v})")
        if self.method not in METHODS:
            raise ValueError(f"unknown smoothing method '{self.method}' ({' | '.join(METHODS)})")
        if self.degree < 0:
            raise ValueError(f"smoothing polynomial degree must be >= 0 (got {self.degree})")
        for name in ("information_scale", "accel_position", "accel_rotation", "accel_joints",
                     *(("velocity_yaw",) if self.velocity_yaw is not None else ())):
            if not getattr(self, name) > 0:
                raise ValueError(f"smoothing {name} must be > 0 (got {getattr(self, name)})")


def _segments(table: KinematicsTable) -> np.ndarray:
    """Segment id per row: a new segment after each invalid row and at each re-initialisation."""
    valid = table.valid
    status = table.extras.get("status")
    seg = np.zeros(len(table), dtype=int)
    s = 0
    for i in range(len(table)):
        if not valid[i] or (status is not None and status[i] == "reinitialised"):
            s += 1
        seg[i] = s
    return seg


def smooth_table(table: KinematicsTable, model, cfg: SmoothConfig | None = None,
                 information: tuple | None = None) -> KinematicsTable:
    """The table with every valid frame's state smoothed (module docstring).  Rows are in frame order;
    extras (status, loss, ...) are kept.  ``information``: (H (N, 9, 9), cost (N,)) per row, from
    :func:`frame_information` (method "information" only)."""
    cfg = cfg or SmoothConfig()
    if np.any(np.diff(table.frame) < 0):
        raise ValueError(f"{table.source or 'table'}: rows must be in frame order to be smoothed")
    if cfg.method == "information":
        if information is None:
            raise ValueError("smoothing method 'information' needs each frame's information (frame_information)")
        H, cost = (np.asarray(a, dtype=float) for a in information)
        if H.shape != (len(table), 9, 9) or cost.shape != (len(table),):
            raise ValueError(f"information arrays of shapes {H.shape}, {cost.shape} do not match the "
                             f"table's {len(table)} rows (expected ({len(table)}, 9, 9), ({len(table)},))")
    valid = table.valid
    seg = _segments(table)
    fr = table.frame.astype(int)
    same = lambda i, j: 0 <= j < len(table) and valid[j] and seg[j] == seg[i] and abs(fr[j] - fr[i]) == abs(j - i)
    T = table.T_camera_shaft.copy()
    d = table.dvrk.copy()
    q = table.q.copy()
    if cfg.method == "information":
        # the running median first (an isolated bad fit is no measurement to weigh), then each frame held
        # where its mask shows the tool; the jaw keeps the median's value
        _median(table, cfg.window, same, T, d, range(3), rotation=True)
        q[valid] = q_dvrk_to_model(d[valid])
        _information(table, cfg, same, T, q, H, cost)
        d_info = q_model_to_dvrk(q[valid])
        d[valid, :2] = d_info[:, :2]
        q[valid] = model.spec.limits.project(q_dvrk_to_model(d[valid]))
    else:
        if cfg.method == "median":
            _median(table, cfg.window, same, T, d, range(3), rotation=True)
        else:
            _local(table, cfg, same, T, d)
            _median(table, cfg.jaw_window, same, T, d, [2], rotation=False)
        q[valid] = model.spec.limits.project(q_dvrk_to_model(d[valid]))
    out = KinematicsTable.from_states(model, table.frame, table.time_s, T, q, table.extras)
    out.T_camera_tooltip[~valid] = table.T_camera_tooltip[~valid]      # invalid rows: as they were
    out.source = table.source
    return out


def _median(table: KinematicsTable, window: int, same, T, d, joints, rotation: bool):
    """Running median (centred window, shrinking at a segment's ends) of the dVRK ``joints`` columns
    of ``d`` and, with ``rotation``, of the shaft pose into ``T``; a window of fewer than 3 leaves a
    frame as it is."""
    h = window // 2
    src_T, src_d = table.T_camera_shaft, table.dvrk
    valid = table.valid
    if rotation:
        quats = np.full((len(table), 4), np.nan)
        quats[valid] = quat_xyzw_from_matrix(src_T[valid, :3, :3])
    for i in np.flatnonzero(valid):
        r = 0
        while r < h and same(i, i - r - 1) and same(i, i + r + 1):
            r += 1
        if r == 0:                 # a median of fewer than 3 is no filter
            continue
        nb = list(range(i - r, i + r + 1))
        for k in joints:
            d[i, k] = np.median(src_d[nb, k])
        if rotation:
            T[i, :3, 3] = np.median(src_T[nb, :3, 3], axis=0)
            Q = quats[nb] * np.sign(quats[nb] @ quats[i])[:, None]
            m = np.median(Q, axis=0)
            T[i, :3, :3] = matrix_from_quat_xyzw(m / np.linalg.norm(m))


# residual units of the robust weights: 1 mm of position ~ 1 deg of rotation ~ 1 deg of a joint
_SCALE = np.array([1e-3] * 3 + [np.radians(1.0)] * 5)


def _local(table: KinematicsTable, cfg: SmoothConfig, same, T, d):
    """Robust local polynomial fit of the shaft pose and the wrist pitch / yaw (columns 0, 1 of ``d``)."""
    h = cfg.window // 2
    src_T, src_d = table.T_camera_shaft, table.dvrk
    fr = table.frame.astype(float)
    for i in np.flatnonzero(table.valid):
        lo = hi = i
        while lo - 1 >= i - h and same(i, lo - 1):
            lo -= 1
        while hi + 1 <= i + h and same(i, hi + 1):
            hi += 1
        nb = np.arange(lo, hi + 1)
        if len(nb) < 3:
            continue
        Ri = src_T[i, :3, :3]
        X = np.concatenate([src_T[nb, :3, 3], rotvec_from_matrix(Ri.T @ src_T[nb, :3, :3]), src_d[nb, :2]], axis=1)
        A = np.vander(fr[nb] - fr[i], min(cfg.degree, len(nb) - 2) + 1, increasing=True)
        w = np.ones(len(nb))
        for _ in range(max(cfg.robust_iters, 1)):
            sw = np.sqrt(w)[:, None]
            coef = np.linalg.lstsq(A * sw, X * sw, rcond=None)[0]
            res = (X - A @ coef) / _SCALE
            r = np.maximum.reduce([np.linalg.norm(res[:, a:b], axis=1) for a, b in ((0, 3), (3, 6), (6, 8))])
            u = r / (cfg.tukey_c * 1.4826 * np.median(r) + 1e-12)
            w_new = np.where(u < 1.0, (1.0 - u ** 2) ** 2, 0.0)
            if np.count_nonzero(w_new) < A.shape[1] + 1:     # too few frames left to fit: keep the last weights
                break
            w = w_new
        x = coef[0]              # the fit at the frame itself (t = 0)
        T[i, :3, 3] = x[:3]
        T[i, :3, :3] = Ri @ rotvec_to_matrix(x[3:6])
        d[i, :2] = x[6:8]


def frame_information(renderer, table: KinematicsTable, camera, masks, crop_size: int = 128, full_size: int = 64,
                      sigma_px: float = 0.35, depth_tau: float = 0.5e-3, progress=None, offset_prior: float | None = None):
    """Each valid row's Gauss-Newton information: ``J^T J`` (9, 9) of the silhouette residuals of its
    frame's mask at the row's state, in the Levenberg-Marquardt increments ``[omega, dt, dq]`` (rotation
    ``Exp(omega) R``), over the tracker's two crops (whole mask and distal end, each weighted by 1 /
    (its valid pixels x 2), as :func:`~surgipose.refine.refine_lm`), and the fit's cost there.
    ``renderer``: one with a ``gauss_newton`` pass (the tracker's final renderer); ``masks``: frame
    index -> boolean mask or None (as the tracker read it); ``sigma_px``, ``depth_tau``: the render
    settings of the fit (:class:`~surgipose.render.base.RenderSettings`); ``offset_prior``: the fit's
    mask-offset nuisance (:attr:`surgipose.refine.LMConfig.offset_prior`, :func:`view_information`).  Rows that are not valid, or
    whose mask is missing or empty, get H = 0 and cost NaN.  -> (H (N, 9, 9), cost (N,))."""
    from .crop import make_views

    n = len(table)
    H, cost = np.zeros((n, 9, 9)), np.full(n, np.nan)
    for i in range(n):
        if progress is not None:
            progress.update(1)
        if not table.valid[i]:
            continue
        m = masks(int(table.frame[i]))
        if m is None or not np.any(m):
            continue
        Ks, obs, _ = make_views(camera, np.asarray(m, dtype=bool), None, crop_size, full_size)   # the tracker's crops
        H[i], cost[i] = view_information(renderer, table.T_camera_shaft[i], table.q[i], Ks, obs, sigma_px, depth_tau,
                                         offset_prior)
    return H, cost


def view_information(renderer, T_camera_shaft, q, Ks, obs, sigma_px: float = 0.35, depth_tau: float = 0.5e-3,
                     offset_prior: float | None = None):
    """One frame's Gauss-Newton information and cost (:func:`frame_information`) at the state
    (``T_camera_shaft``, ``q``) from its crops (``Ks``, ``obs``: :func:`surgipose.crop.make_views`)
    -> (H (9, 9), cost).  ``offset_prior`` (None: off), for a fit that had the mask's uniform
    dilation / erosion as a nuisance (:attr:`surgipose.refine.LMConfig.offset_prior`, renderers with
    ``supports_offset``): the information of the state with that offset eliminated (what a mask's
    width tells about depth is shared with the offset), and the cost at the best offset."""
    from .refine import valid_pixels

    H, c = np.zeros((9, 9)), 0.0
    extra = ({"offset_prior": offset_prior} if offset_prior is not None and getattr(renderer, "supports_offset", False)
             else {})
    for K, o in zip(Ks, obs):
        v, npx = valid_pixels(o)
        a, _, ci, _ = renderer.gauss_newton(np.asarray(T_camera_shaft, dtype=np.float64), np.asarray(q, dtype=np.float64),
                                            np.asarray(K.numpy(), dtype=np.float64), o.mask.numpy(), None, v,
                                            math.sqrt(1.0 / (npx * len(Ks))), 0.0, True, sigma_px, depth_tau, **extra)
        H += a
        c += ci
    return H, c


SD_COLS = ("pitch_sd", "yaw_sd", "jaw_sd", "tip_sd")


def information_sd(model, T_camera_shaft, q, H, cost) -> np.ndarray:
    """Standard deviations of one fit from its Gauss-Newton information ``H`` (9, 9) and ``cost``
    (:func:`view_information`): the covariance ``cost x H^-1`` of the increments [omega, dt, dq]
    (the residuals' mean square as their noise), mapped to the dVRK wrist pitch, yaw and jaw (rad)
    and to the tool tip's position in the camera frame (its RMS over x, y, z, m) -> (4,) =
    :data:`SD_COLS`.  A local measure: it grows where the silhouette stops telling a joint (a jaw
    the view hides, an end-on shaft's depth) and with a noisier mask, but it does not see a second
    basin that fits as well (the roll twin, a mirrored jaw pair).  A singular H (a joint that does
    not change the silhouette at all) is regularised by 1e-9 of its mean diagonal: a very large sd."""
    H = np.asarray(H, float)
    if not (np.isfinite(cost) and np.isfinite(H).all()) or np.trace(H) <= 0:
        return np.full(4, np.nan)
    S = np.linalg.inv(H + 1e-9 * np.trace(H) / 9.0 * np.eye(9)) * max(float(cost), 0.0)
    A = q_model_to_dvrk(np.eye(3)).T      # model joints -> dVRK (linear)
    sd_q = np.sqrt(np.maximum(np.diag(A @ S[6:, 6:] @ A.T), 0.0))
    T = np.asarray(T_camera_shaft, float)
    q = np.asarray(q, float)
    h = 1e-6                              # the tip and its joint derivatives from one batched FK
    tips = model.tooltip_numpy(np.concatenate([q[None], q + h * np.eye(3)]))[:, :3, 3]
    p0, Jq = tips[0], ((tips[1:] - tips[0]) / h).T
    rp = T[:3, :3] @ p0                   # d tip = omega x (R p) + dt + R (dp / dq) dq
    J = np.concatenate([-np_skew(rp), np.eye(3), T[:3, :3] @ Jq], 1)
    return np.append(sd_q, math.sqrt(max(float(np.trace(J @ S @ J.T)), 0.0)))


def _information(table: KinematicsTable, cfg: SmoothConfig, same, T, q, H, cost):
    """Information-weighted constant-velocity smoothing (module docstring) of the valid rows with
    information, into ``T`` and ``q``."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    has = table.valid & np.isfinite(cost) & np.isfinite(H).all(axis=(1, 2))
    idx = np.flatnonzero(has)
    if len(idx) < 3:
        return
    col = np.full(len(table), -1)
    col[idx] = np.arange(len(idx))
    trip = np.array([(i - 1, i, i + 1) for i in idx
                     if same(i, i - 1) and same(i, i + 1) and has[i - 1] and has[i + 1]], dtype=int).reshape(-1, 3)
    if not len(trip):
        return
    t = table.time_s.astype(float)
    steps = (t[trip[:, 2]] - t[trip[:, 1]])
    dt = float(np.median(steps)) if np.all(np.isfinite(steps)) and np.median(steps) > 0 else 1.0 / 30.0
    # second differences per frame step, weighted by 1 / (acceleration std x dt^2)
    W = 1.0 / (np.array([cfg.accel_rotation] * 3 + [cfg.accel_position] * 3 + [cfg.accel_joints] * 3) * dt * dt)
    k = cfg.information_scale / max(float(np.median(cost[idx])), 1e-12)
    Hk = k * H[idx]
    # a direction no frame shows (the prior alone leaves it a free straight line) stays put: a ridge far
    # below each direction's typical information, and at least 1e-12 of the best-seen direction's (the
    # jaws that a whole segment's view hides carry no information at all: without that floor the system
    # is singular to machine precision)
    typical = np.median(np.einsum("kii->ki", Hk), axis=0)
    Hk = Hk + np.diag(1e-9 * np.maximum(typical, max(1e-3 * float(typical.max()), 1e-12)))
    m = len(idx)
    # the block-banded normal matrix: data blocks (full 9x9) + the prior's diagonal blocks c_a c_b W^2
    ca = np.array([1.0, -2.0, 1.0])
    blk = 9 * np.arange(m)[:, None, None]
    ii = np.broadcast_to(blk + np.arange(9)[:, None], (m, 9, 9))       # block k's row / column indices
    jj = np.broadcast_to(blk + np.arange(9), (m, 9, 9))
    kt = col[trip]                                                      # (P, 3) unknown blocks
    pr = (9 * kt[:, :, None, None] + np.arange(9)).repeat(3, axis=2)   # (P, 3, 3, 9) rows
    pc = (9 * kt[:, None, :, None] + np.arange(9)).repeat(3, axis=1)
    pv = np.broadcast_to((ca[:, None] * ca[None, :])[None, :, :, None] * W ** 2, pr.shape)
    # the yaw's first differences, weighted by 1 / (velocity std x dt): yaw = (jaw_1 + jaw_2) / 2, so each
    # pair of frames weighs w = 1 / (2 std dt)^2 on the 2x2 of their jaw components (state entries 7, 8)
    pair = np.array([(i, i + 1) for i in idx if same(i, i + 1) and has[i + 1]] if cfg.velocity_yaw else [],
                    dtype=int).reshape(-1, 2)
    w = 0.25 / (cfg.velocity_yaw * dt) ** 2 if cfg.velocity_yaw else 0.0
    cv = np.array([-1.0, 1.0])
    jaw = np.array([7, 8])
    kp = col[pair]                                                      # (Q, 2) unknown blocks
    shape = (len(pair), 2, 2, 2, 2)                                     # pair, block a, block b, jaw a, jaw b
    vr = np.broadcast_to(9 * kp[:, :, None, None, None] + jaw[:, None], shape)
    vc = np.broadcast_to(9 * kp[:, None, :, None, None] + jaw, shape)
    vv = np.broadcast_to((cv[:, None] * cv[None, :])[None, :, :, None, None] * w, shape)
    A = sp.csc_matrix((np.concatenate([Hk.ravel(), pv.ravel(), vv.ravel()]),
                       (np.concatenate([ii.ravel(), pr.ravel(), vr.ravel()]),
                        np.concatenate([jj.ravel(), pc.ravel(), vc.ravel()]))),
                      shape=(9 * m, 9 * m))
    T0, q0 = T[idx].copy(), q[idx].copy()
    Tc, qc = T0.copy(), q0.copy()
    for _ in range(max(cfg.information_iters, 1)):
        e = np.concatenate([rotvec_from_matrix(Tc[:, :3, :3] @ np.swapaxes(T0[:, :3, :3], 1, 2)),
                            Tc[:, :3, 3] - T0[:, :3, 3], qc - q0], axis=1)
        b = np.einsum("kij,kj->ki", Hk, e)
        a, c_, n_ = (col[trip[:, j]] for j in range(3))
        v1 = rotvec_from_matrix(Tc[c_, :3, :3] @ np.swapaxes(Tc[a, :3, :3], 1, 2))
        v2 = rotvec_from_matrix(Tc[n_, :3, :3] @ np.swapaxes(Tc[c_, :3, :3], 1, 2))
        r = np.concatenate([v2 - v1, Tc[n_, :3, 3] - 2 * Tc[c_, :3, 3] + Tc[a, :3, 3],
                            qc[n_] - 2 * qc[c_] + qc[a]], axis=1) * W ** 2
        for j, kk in enumerate((a, c_, n_)):
            np.add.at(b, kk, ca[j] * r)
        rv = np.repeat(w * (qc[kp[:, 1], 1:] - qc[kp[:, 0], 1:]).sum(1, keepdims=True), 2, axis=1)  # both jaws
        np.add.at(b[:, 7:], kp[:, 0], -rv)
        np.add.at(b[:, 7:], kp[:, 1], rv)
        dx = -spsolve(A, b.ravel()).reshape(m, 9)
        if not np.isfinite(dx).all():       # a system the ridge could not save: the rows stay as they are
            return
        Tc[:, :3, :3] = rotvec_to_matrix(dx[:, :3]) @ Tc[:, :3, :3]
        Tc[:, :3, 3] += dx[:, 3:6]
        qc = qc + dx[:, 6:]
    T[idx], q[idx] = Tc, qc
