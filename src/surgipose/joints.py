"""The three tool joints, their dVRK meaning and the coupled dVRK limits.

Model joints (SurgiPose q1..q3): ``wrist_pitch``, ``jaw_1``, ``jaw_2``.
dVRK joints: ``wrist_yaw = (jaw_1 + jaw_2) / 2`` and ``jaw = jaw_1 - jaw_2`` (opening positive).

The coupled Large Needle Driver limits are |pitch| <= 80 deg, |yaw| <= 80 deg and
-20 deg <= jaw <= 80 deg.  They are a box in (pitch, yaw, jaw), i.e. a rotated box in
(jaw_1, jaw_2) that a per-joint URDF box cannot express.  Two tools are given to optimisers:

* :meth:`JointLimits.project` clamps any model-joint vector onto the feasible set;
* :meth:`JointLimits.from_unbounded` / :meth:`JointLimits.to_unbounded` are a smooth bijection
  between R^3 and the open feasible set (tanh on each dVRK coordinate), for unconstrained solvers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

JOINT_NAMES = ("wrist_pitch", "jaw_1", "jaw_2")
DVRK_NAMES = ("wrist_pitch", "wrist_yaw", "jaw")


def roll_twin(T_camera_shaft, q):
    """The near-symmetric twin of tool states: rolled 180 deg about the shaft with wrist pitch and yaw
    negated.  The Large Needle Driver's silhouette is the same but for the one-sided pin heads and
    the jaw order, so a silhouette fit cannot tell the two apart.  (4, 4), (3,) or batched
    (N, 4, 4), (N, 3) numpy -> the same shapes."""
    T = np.array(T_camera_shaft, dtype=float)
    qq = np.array(q, dtype=float)
    Rz = np.diag([-1.0, -1.0, 1.0])          # 180 deg about the shaft (+z)
    T[..., :3, :3] = T[..., :3, :3] @ Rz
    p, y, j = model_to_dvrk(qq[..., 0], qq[..., 1], qq[..., 2])
    return T, np.stack(dvrk_to_model(-p, -y, j), axis=-1)


def dvrk_to_model(pitch, yaw, jaw):
    """dVRK (pitch, yaw, jaw) -> model (wrist_pitch, jaw_1, jaw_2); works on floats, numpy, torch."""
    return pitch, yaw + jaw / 2.0, yaw - jaw / 2.0


def model_to_dvrk(wrist_pitch, jaw_1, jaw_2):
    """model (wrist_pitch, jaw_1, jaw_2) -> dVRK (pitch, yaw, jaw)."""
    return wrist_pitch, (jaw_1 + jaw_2) / 2.0, jaw_1 - jaw_2


def q_model_to_dvrk(q):
    """(..., 3) model joints -> (..., 3) dVRK joints."""
    if isinstance(q, torch.Tensor):
        return torch.stack(model_to_dvrk(q[..., 0], q[..., 1], q[..., 2]), dim=-1)
    q = np.asarray(q, dtype=float)
    return np.stack(model_to_dvrk(q[..., 0], q[..., 1], q[..., 2]), axis=-1)


def q_dvrk_to_model(d):
    """(..., 3) dVRK joints -> (..., 3) model joints."""
    if isinstance(d, torch.Tensor):
        return torch.stack(dvrk_to_model(d[..., 0], d[..., 1], d[..., 2]), dim=-1)
    d = np.asarray(d, dtype=float)
    return np.stack(dvrk_to_model(d[..., 0], d[..., 1], d[..., 2]), axis=-1)


@dataclass(frozen=True)
class JointLimits:
    """Coupled limits as a box in dVRK coordinates (radians)."""

    pitch: tuple[float, float] = (-1.39626, 1.39626)
    yaw: tuple[float, float] = (-1.39626, 1.39626)
    jaw: tuple[float, float] = (-0.349066, 1.39626)

    def _lo_hi(self, like):
        lo = [self.pitch[0], self.yaw[0], self.jaw[0]]
        hi = [self.pitch[1], self.yaw[1], self.jaw[1]]
        if isinstance(like, torch.Tensor):
            return (torch.tensor(lo, dtype=like.dtype, device=like.device),
                    torch.tensor(hi, dtype=like.dtype, device=like.device))
        return np.array(lo), np.array(hi)

    def contains(self, q_model, tol: float = 1e-9):
        """Boolean (...,) whether model joints satisfy the coupled limits."""
        d = q_model_to_dvrk(q_model)
        lo, hi = self._lo_hi(d)
        ok = (d >= lo - tol) & (d <= hi + tol)
        return ok.all(-1) if isinstance(ok, torch.Tensor) else np.all(ok, axis=-1)

    def project(self, q_model):
        """Clamp model joints onto the feasible set (Euclidean-nearest in dVRK coordinates)."""
        d = q_model_to_dvrk(q_model)
        lo, hi = self._lo_hi(d)
        d = torch.minimum(torch.maximum(d, lo), hi) if isinstance(d, torch.Tensor) else np.clip(d, lo, hi)
        return q_dvrk_to_model(d)

    def from_unbounded(self, u: torch.Tensor) -> torch.Tensor:
        """R^3 -> feasible model joints; u = 0 maps to the centre of the dVRK box."""
        lo, hi = self._lo_hi(u)
        d = lo + (hi - lo) * 0.5 * (torch.tanh(u) + 1.0)
        return q_dvrk_to_model(d)

    def to_unbounded(self, q_model, margin: float = 1e-6):
        """Inverse of :meth:`from_unbounded` (points on the boundary are pulled in by ``margin``)."""
        is_t = isinstance(q_model, torch.Tensor)
        d = q_model_to_dvrk(q_model)
        lo, hi = self._lo_hi(d)
        s = 2.0 * (d - lo) / (hi - lo) - 1.0
        if is_t:
            return torch.atanh(s.clamp(-1 + margin, 1 - margin))
        return np.arctanh(np.clip(s, -1 + margin, 1 - margin))

    @classmethod
    def lnd(cls) -> "JointLimits":
        return cls()

    def as_degrees(self) -> dict:
        return {k: tuple(math.degrees(v) for v in getattr(self, k)) for k in ("pitch", "yaw", "jaw")}
