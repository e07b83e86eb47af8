"""Numba kernels of the tool's float64 forward kinematics and joint screws
(:meth:`surgipose.tool.model.ToolModel.fk_links_jac`) and of the per-link increment twists
(:meth:`~surgipose.tool.model.ToolModel.increment_twists`): the per-frame LMs call them a few dozen
times a frame with one or a few states, where numpy's per-call overhead was most of their time.

The kinematic tree is flattened into arrays, joints in topological order (a joint's parent frame is
computed before it): frame 0 is the root link, frame k + 1 the child link of joint k.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2


@nb.njit(cache=True)
def fk_chain(q, parent, origin, axis, jtype, canon, sign, offset, T_root, T, W, O):
    """For each state b of ``q`` (B, 3): T[b, k] (4, 4) = T_shaft_frame of every frame, and per driven
    joint s (in joint order) its axis W[b, s] and a point O[b, s] on it, in the shaft frame.
    ``parent`` (J,) frame index of each joint's parent link; ``origin`` (J, 4, 4); ``axis`` (J, 3) unit;
    ``jtype`` (J,) FIXED / REVOLUTE / PRISMATIC; ``canon``, ``sign``, ``offset`` (J,): the URDF joint
    value is sign * q[canon] + offset."""
    B = q.shape[0]
    M = np.empty((4, 4))
    for b in range(B):
        for r in range(4):
            for c in range(4):
                T[b, 0, r, c] = T_root[r, c]
        s = 0
        for j in range(parent.shape[0]):
            P = T[b, parent[j]]
            Tj = T[b, j + 1]
            for r in range(4):
                for c in range(4):
                    Tj[r, c] = (P[r, 0] * origin[j, 0, c] + P[r, 1] * origin[j, 1, c] + P[r, 2] * origin[j, 2, c]
                                + P[r, 3] * origin[j, 3, c])
            if jtype[j] == FIXED:
                continue
            ang = sign[j] * q[b, canon[j]] + offset[j]
            ax, ay, az = axis[j, 0], axis[j, 1], axis[j, 2]
            for r in range(3):
                W[b, s, r] = Tj[r, 0] * ax + Tj[r, 1] * ay + Tj[r, 2] * az
                O[b, s, r] = Tj[r, 3]
            s += 1
            for r in range(4):
                for c in range(4):
                    M[r, c] = 1.0 if r == c else 0.0
            if jtype[j] == PRISMATIC:
                M[0, 3], M[1, 3], M[2, 3] = ang * ax, ang * ay, ang * az
            else:                                   # Rodrigues, as geometry.rotvec_to_matrix
                vx, vy, vz = ang * ax, ang * ay, ang * az
                th = math.sqrt(vx * vx + vy * vy + vz * vz)
                if th < 1e-8:
                    sa, ca = 1.0, 0.5
                else:
                    sa, ca = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
                # K = skew(v); R = I + sa K + ca K^2, K^2 = v v^T - |v|^2 I
                kk = vx * vx + vy * vy + vz * vz
                M[0, 0] = 1.0 + ca * (vx * vx - kk)
                M[1, 1] = 1.0 + ca * (vy * vy - kk)
                M[2, 2] = 1.0 + ca * (vz * vz - kk)
                M[0, 1] = -sa * vz + ca * vx * vy
                M[1, 0] = sa * vz + ca * vx * vy
                M[0, 2] = sa * vy + ca * vx * vz
                M[2, 0] = -sa * vy + ca * vx * vz
                M[1, 2] = -sa * vx + ca * vy * vz
                M[2, 1] = sa * vx + ca * vy * vz
            for r in range(4):
                a0, a1, a2, a3 = Tj[r, 0], Tj[r, 1], Tj[r, 2], Tj[r, 3]
                for c in range(4):
                    Tj[r, c] = a0 * M[0, c] + a1 * M[1, c] + a2 * M[2, c] + a3 * M[3, c]


@nb.njit(cache=True)
def increment_twists(R0, t0, canon, sign, prism, down, W, O, tw):
    """tw (B, L, 9, 6) = [omega_c, v_c] per state, link and increment component (see
    :meth:`surgipose.tool.model.ToolModel.increment_twists`); ``down`` (S, L): links moved by screw s."""
    B, L = tw.shape[0], tw.shape[1]
    for b in range(B):
        tx, ty, tz = t0[b, 0], t0[b, 1], t0[b, 2]
        for l in range(L):
            for r in range(9):
                for c in range(6):
                    tw[b, l, r, c] = 0.0
            for c in range(3):
                tw[b, l, c, c] = 1.0
                tw[b, l, 3 + c, 3 + c] = 1.0
            # omega x (X - t0): the rotation increment turns about the camera origin, t stays
            tw[b, l, 0, 4], tw[b, l, 0, 5] = tz, -ty          # -(e_x x t0)
            tw[b, l, 1, 3], tw[b, l, 1, 5] = -tz, tx
            tw[b, l, 2, 3], tw[b, l, 2, 4] = ty, -tx
        for s in range(canon.shape[0]):
            i = canon[s]
            wc0 = sign[s] * (R0[b, 0, 0] * W[b, s, 0] + R0[b, 0, 1] * W[b, s, 1] + R0[b, 0, 2] * W[b, s, 2])
            wc1 = sign[s] * (R0[b, 1, 0] * W[b, s, 0] + R0[b, 1, 1] * W[b, s, 1] + R0[b, 1, 2] * W[b, s, 2])
            wc2 = sign[s] * (R0[b, 2, 0] * W[b, s, 0] + R0[b, 2, 1] * W[b, s, 1] + R0[b, 2, 2] * W[b, s, 2])
            # a prismatic joint translates what it moves (v = w); a revolute one turns it about its axis
            # through oc (omega = w, v = -w x oc)
            if prism[s]:
                for l in range(L):
                    if down[s, l]:
                        tw[b, l, 6 + i, 3] += wc0
                        tw[b, l, 6 + i, 4] += wc1
                        tw[b, l, 6 + i, 5] += wc2
                continue
            ocx = R0[b, 0, 0] * O[b, s, 0] + R0[b, 0, 1] * O[b, s, 1] + R0[b, 0, 2] * O[b, s, 2] + tx
            ocy = R0[b, 1, 0] * O[b, s, 0] + R0[b, 1, 1] * O[b, s, 1] + R0[b, 1, 2] * O[b, s, 2] + ty
            ocz = R0[b, 2, 0] * O[b, s, 0] + R0[b, 2, 1] * O[b, s, 1] + R0[b, 2, 2] * O[b, s, 2] + tz
            cx = wc1 * ocz - wc2 * ocy
            cy = wc2 * ocx - wc0 * ocz
            cz = wc0 * ocy - wc1 * ocx
            for l in range(L):
                if down[s, l]:
                    tw[b, l, 6 + i, 0] += wc0
                    tw[b, l, 6 + i, 1] += wc1
                    tw[b, l, 6 + i, 2] += wc2
                    tw[b, l, 6 + i, 3] -= cx
                    tw[b, l, 6 + i, 4] -= cy
                    tw[b, l, 6 + i, 5] -= cz
