"""Temporal smoothing of a tracked trajectory (an option; the SurgiPose paper lists it as future work).

Per-frame fits on SAM2-like masks jitter, and a single bad mask can throw one frame's jaw or wrist
off by 10-15 deg while its neighbours are right.  :func:`smooth_table` replaces every valid frame's
state by a robust estimate from the valid states within ``window`` frames around it, in the tool state
the tracker estimates (``SmoothConfig.method``):

* ``"median"`` (default): every coordinate by the **running median** of ``window`` frames (shaft position
  and dVRK joints per coordinate; the orientation by the per-component median of the window's
  quaternions, signs aligned with the centre frame's, renormalised): an isolated spike does not move a
  median, a real motion of a few frames' length does;
* ``"local"``: the shaft pose and the wrist pitch and yaw by a **robust local quadratic fit**
  over time (each frame's own window of ``window`` frames; Tukey-biweight iterations drop a bad frame
  from its neighbours' fits).  The rotation is fitted in the tangent space of the frame's own rotation
  (rotation vectors of ``R_i^T R_j``), the position in metres.  A quadratic follows a motion's
  acceleration, which a median or a mean lags; the fit averages the jitter of ~``window`` frames.  The
  jaw opens and closes in a few frames (a step a quadratic would round off), so it takes the running
  median of ``jaw_window`` frames instead.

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
0.23).  The median therefore stays the default; ``local`` suits long noisy videos of slow motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import matrix_from_quat_xyzw, quat_xyzw_from_matrix, rotvec_from_matrix, rotvec_to_matrix
from .joints import q_dvrk_to_model
from .table import KinematicsTable


METHODS = ("local", "median")


@dataclass
class SmoothConfig:
    window: int = 5            # frames (odd): window // 2 frames on each side
    method: str = "median"     # "median" (running median) or "local" (robust local quadratic; jaw by median): module docstring
    jaw_window: int = 5        # "local": the jaw's running-median window (odd)
    degree: int = 2            # "local": degree of the polynomial in time
    tukey_c: float = 4.685     # "local": Tukey biweight cut-off, x the window's robust residual scale
    robust_iters: int = 3      # "local": fits per frame, the first unweighted, each next weighted by the last one's
                               # residuals (1: plain least squares)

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


def smooth_table(table: KinematicsTable, model, cfg: SmoothConfig | None = None) -> KinematicsTable:
    """The table with every valid frame's state smoothed (module docstring).  Rows are in frame order;
    extras (status, loss, ...) are kept."""
    cfg = cfg or SmoothConfig()
    if np.any(np.diff(table.frame) < 0):
        raise ValueError(f"{table.source or 'table'}: rows must be in frame order to be smoothed")
    valid = table.valid
    seg = _segments(table)
    fr = table.frame.astype(int)
    same = lambda i, j: 0 <= j < len(table) and valid[j] and seg[j] == seg[i] and abs(fr[j] - fr[i]) == abs(j - i)
    T = table.T_camera_shaft.copy()
    d = table.dvrk.copy()
    if cfg.method == "median":
        _median(table, cfg.window, same, T, d, range(3), rotation=True)
    else:
        _local(table, cfg, same, T, d)
        _median(table, cfg.jaw_window, same, T, d, [2], rotation=False)
    q = table.q.copy()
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
