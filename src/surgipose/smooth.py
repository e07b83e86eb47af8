"""Temporal smoothing of a tracked trajectory (an option; the SurgiPose paper lists it as future work).

Per-frame fits on SAM2-like masks jitter, and a single bad mask can throw one frame's jaw or wrist
off by 10-15 deg while its neighbours are right.  :func:`smooth_table` replaces every valid frame's
state by the **running median** of the valid states within ``window`` frames around it (an isolated
spike does not move a median, a real motion of a few frames' length does), in the tool state the
tracker estimates:

* shaft position (``T_camera_shaft`` translation) and the dVRK joints (pitch, yaw, jaw): per-coordinate
  median;
* shaft orientation: the quaternion median per component of the window's quaternions, signs aligned
  with the centre frame's, renormalised (a close approximation of the rotation median for the small
  spreads within a window);
* the tool tip is then recomputed from the smoothed state by FK, so the table stays consistent.

Frames are only smoothed with frames of the same **segment**: a lost / no-mask frame, a missing
frame or a re-initialisation starts a new one (a jump is not motion).  The window stays centred on its
frame, shrinking near a segment's ends (a one-sided median would lag the motion); the first and last
frame of a segment and invalid frames are left as they are.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from .joints import q_dvrk_to_model
from .table import KinematicsTable


@dataclass
class SmoothConfig:
    window: int = 5            # frames (odd): the median is taken over window // 2 frames on each side

    def __post_init__(self):
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"smoothing window must be an odd number of frames >= 1 (got {self.window})")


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
    """The table with every valid frame's state replaced by the running median (module docstring).
    Rows are in frame order; extras (status, loss, ...) are kept."""
    cfg = cfg or SmoothConfig()
    if np.any(np.diff(table.frame) < 0):
        raise ValueError(f"{table.source or 'table'}: rows must be in frame order to be smoothed")
    h = cfg.window // 2
    valid = table.valid
    seg = _segments(table)
    T = table.T_camera_shaft.copy()
    q = table.q.copy()
    d = table.dvrk
    quats = np.full((len(table), 4), np.nan)
    quats[valid] = quat_xyzw_from_matrix(table.T_camera_shaft[valid, :3, :3])
    fr = table.frame.astype(int)
    same = lambda i, j: 0 <= j < len(table) and valid[j] and seg[j] == seg[i] and abs(fr[j] - fr[i]) == abs(j - i)
    for i in np.flatnonzero(valid):
        r = 0                      # the window is kept centred (no lag at a segment's ends): it shrinks there
        while r < h and same(i, i - r - 1) and same(i, i + r + 1):
            r += 1
        if r == 0:                 # a median of fewer than 3 is no filter
            continue
        nb = list(range(i - r, i + r + 1))
        T[i, :3, 3] = np.median(table.T_camera_shaft[nb, :3, 3], axis=0)
        q[i] = q_dvrk_to_model(np.median(d[nb], axis=0))
        Q = quats[nb] * np.sign(quats[nb] @ quats[i])[:, None]
        m = np.median(Q, axis=0)
        T[i, :3, :3] = matrix_from_quat_xyzw(m / np.linalg.norm(m))
    q[valid] = model.spec.limits.project(q[valid])
    out = KinematicsTable.from_states(model, table.frame, table.time_s, T, q, table.extras)
    out.T_camera_tooltip[~valid] = table.T_camera_tooltip[~valid]      # invalid rows: as they were
    out.source = table.source
    return out
