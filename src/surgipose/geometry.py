"""Rigid-body helpers shared by every stage (torch and numpy).

Conventions (docs/conventions.md): metres and radians; quaternions are (x, y, z, w);
``T_a_b`` is a 4x4 homogeneous transform mapping points in frame b to frame a
(``p_a = T_a_b @ p_b``).  Rotations are optimised on the manifold through axis-angle
(so(3)) increments, never as raw matrices.
"""
from __future__ import annotations

import math

import numpy as np
import torch

# ----------------------------------------------------------------------------- torch


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, batched (..., 3) -> (..., 3, 3), smooth (and differentiable) at 0."""
    theta2 = (v * v).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # sin(t)/t and (1-cos t)/t^2 with Taylor fall-backs near 0
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    K = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`axis_angle_to_matrix` (..., 3, 3) -> (..., 3); robust near 0 and pi."""
    Rn = R.detach().cpu().double().numpy()
    out = np.stack([rotvec_from_matrix(r) for r in Rn.reshape(-1, 3, 3)]).reshape(Rn.shape[:-2] + (3,))
    return torch.as_tensor(out, dtype=R.dtype, device=R.device)


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """6-D representation (first two columns, stacked) -> rotation matrix (Zhou et al. 2019)."""
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(...,3,3), (...,3) -> (...,4,4)."""
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def invert_transform(T: torch.Tensor) -> torch.Tensor:
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_transform(Rt, -(Rt @ t[..., None])[..., 0])


def rot_about_axis(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices about a fixed unit ``axis`` (3,) by ``angle`` (...,) -> (...,3,3)."""
    return axis_angle_to_matrix(angle[..., None] * axis)


# ----------------------------------------------------------------------------- numpy


def np_transform(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float)
    return T


def np_invert(T: np.ndarray) -> np.ndarray:
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def np_cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v over the last axis, broadcasting (np.cross is slow for small arrays)."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def np_skew(v) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices (numpy)."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def rotvec_to_matrix(v) -> np.ndarray:
    """Rodrigues' formula: a rotation vector (3,) -> (3, 3), or a batch (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    K = np_skew(v)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    s = np.where(small, 1.0, np.sin(ths) / ths)
    c = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + s * K + c * (K @ K)


def rotvec_from_matrix(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def quat_xyzw_from_matrix(R) -> np.ndarray:
    """(...,3,3) -> (...,4) unit quaternions (x, y, z, w) with w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=float)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # scipy is (x, y, z, w)
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def matrix_from_quat_xyzw(q) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rotation_angle(R_a, R_b) -> np.ndarray:
    """Geodesic angle (rad) between rotation matrices (...,3,3)."""
    R = np.einsum("...ji,...jk->...ik", np.asarray(R_a, float), np.asarray(R_b, float))
    # atan2(|sin|, cos) instead of arccos(cos): arccos loses all precision below ~1e-8 rad
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = 0.5 * np.linalg.norm(w, axis=-1)
    return np.arctan2(s, c)


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes X, then Y, then Z): R = Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def look_at(eye, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """T_world_camera of an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=float) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up), z)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(np.array([1.0, 0, 0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np_transform(np.stack([x, y, z], axis=1), eye)
