"""Articulated tool model: links with meshes, joints, and differentiable forward kinematics.

A :class:`ToolModel` is a kinematic tree rooted at the URDF root link.  Its :class:`ToolSpec`
says how the three SurgiPose joints (``wrist_pitch``, ``jaw_1``, ``jaw_2``) drive the model's
URDF joints (name, sign and offset per joint), where the **shaft frame** sits in the root link
(origin on the wrist-pitch axis, +z along the shaft toward the tip) and how the dVRK
**tool-tip frame** is built (``T_shaft_jawparent(pitch) . R(jaw_axis, yaw) . T_yaw_tooltip``).
Model-specific facts (such as the 2024 dvrk_model file's inverted pitch axis) live in the spec,
not in code paths.

All FK results are ``T_shaft_X``: they map points in frame X to the shaft frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch
import trimesh

from ..geometry import axis_angle_to_matrix, np_cross, np_invert, rotvec_to_matrix
from ..errors import SurgiposeError
from ..joints import JOINT_NAMES, JointLimits
from . import _kinematics_kernels as _kin

PARTS = ("shaft", "wrist", "jaw_1", "jaw_2")


class ToolModelError(SurgiposeError):
    """A tool description that cannot be used (message names the file and the problem)."""


class Screws(list):
    """The joint screws of :meth:`ToolModel.fk_links_jac`: a list of ``(canonical joint index, sign,
    type, downstream (bool per link), w (B, 3), o (B, 3))``, plus ``packed``, the same as arrays
    (canon (S,), sign (S,), prismatic (S,), down (S, L), W (B, S, 3), O (B, S, 3)) for the kernels."""

    packed = None

    @staticmethod
    def pack(screws):
        """``screws.packed``, or the arrays built from a plain list of screw tuples."""
        if getattr(screws, "packed", None) is not None:
            return screws.packed
        if not len(screws):
            return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.bool_), np.zeros((0, 0), np.bool_),
                    np.zeros((1, 0, 3)), np.zeros((1, 0, 3)))
        return (np.array([sc[0] for sc in screws], np.int64), np.array([sc[1] for sc in screws], float),
                np.array([sc[2] == "prismatic" for sc in screws], np.bool_),
                np.ascontiguousarray(np.stack([np.asarray(sc[3], bool) for sc in screws])),
                np.ascontiguousarray(np.stack([sc[4] for sc in screws], 1), dtype=float),
                np.ascontiguousarray(np.stack([sc[5] for sc in screws], 1), dtype=float))


@dataclass
class Visual:
    mesh: trimesh.Trimesh          # vertices in the *link* frame (visual origin and scale applied)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)


@dataclass
class Link:
    name: str
    visuals: list[Visual] = field(default_factory=list)

    @property
    def has_geometry(self) -> bool:
        return any(len(v.mesh.faces) for v in self.visuals)


@dataclass
class Joint:
    name: str
    type: str                      # "revolute" | "continuous" | "prismatic" | "fixed"
    parent: str
    child: str
    origin: np.ndarray             # T_parent_jointframe (4x4)
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    lower: float = -np.inf
    upper: float = np.inf


@dataclass(frozen=True)
class JointMapping:
    """URDF joint value = sign * surgipose value + offset."""

    urdf_joint: str
    sign: float = 1.0
    offset: float = 0.0


@dataclass
class ToolSpec:
    """How a URDF maps onto the SurgiPose tool description (see module docstring)."""

    joint_map: dict[str, JointMapping] = field(
        default_factory=lambda: {n: JointMapping(n) for n in JOINT_NAMES})
    T_root_shaft: np.ndarray = field(default_factory=lambda: np.eye(4))
    # dVRK tool tip in the jaw_1 joint frame evaluated at the mean jaw angle (= wrist yaw)
    T_yaw_tooltip: np.ndarray = field(default_factory=lambda: np.eye(4))
    limits: JointLimits = field(default_factory=JointLimits)
    shaft_radius: float | None = None              # metres; measured from the mesh when None
    # metres of shaft behind the wrist-pitch axis; when the URDF's shaft mesh is shorter (dvrk_model
    # ships a clipped 40 mm piece) a cylinder of the shaft's radius extends it, so that the model
    # reaches the image border as the real instrument does.  None: as modelled.
    shaft_length: float | None = None


class ToolModel:
    """Kinematic tree + meshes + batched differentiable FK (torch, CPU or CUDA, any float dtype)."""

    def __init__(self, name: str, links: list[Link], joints: list[Joint], spec: ToolSpec,
                 source: str = "<built-in>"):
        self.name = name
        self.source = source
        self.spec = spec
        self.links = {l.name: l for l in links}
        self.joints = {j.name: j for j in joints}
        children = {j.child for j in joints}
        roots = [l.name for l in links if l.name not in children]
        if len(roots) != 1:
            raise ToolModelError(f"{source}: expected one root link, found {roots}")
        self.root = roots[0]
        for j in joints:
            for ln in (j.parent, j.child):
                if ln not in self.links:
                    raise ToolModelError(f"{source}: joint '{j.name}' names unknown link '{ln}'")
        # topological order of joints
        order, frontier = [], [self.root]
        by_parent: dict[str, list[Joint]] = {}
        for j in joints:
            by_parent.setdefault(j.parent, []).append(j)
        while frontier:
            p = frontier.pop(0)
            for j in by_parent.get(p, []):
                order.append(j)
                frontier.append(j.child)
        self.joint_order = order
        for canon, m in spec.joint_map.items():
            if canon not in JOINT_NAMES:
                raise ToolModelError(f"{source}: unknown surgipose joint '{canon}' in tool spec")
            if m.urdf_joint not in self.joints:
                raise ToolModelError(
                    f"{source}: tool joint '{canon}' maps to URDF joint '{m.urdf_joint}', which the "
                    f"URDF does not have (joints: {', '.join(self.joints)})")
            if self.joints[m.urdf_joint].type == "fixed":
                raise ToolModelError(f"{source}: URDF joint '{m.urdf_joint}' is fixed, cannot drive '{canon}'")
        self._urdf_to_canon = {m.urdf_joint: (JOINT_NAMES.index(c), m) for c, m in spec.joint_map.items()}
        self._cache: dict = {}
        self.primitives = None   # optional exact round-cone description (render.primitives.PrimitiveSet)
        if spec.shaft_length is not None and self.geometry_links:
            self._extend_shaft(float(spec.shaft_length))

    def _extend_shaft(self, length: float):
        """Add a cylinder visual (shaft radius) from z = -length to the proximal end of the shaft mesh."""
        T0 = self.fk_numpy(np.zeros(3))
        shaft_links = [ln for ln in self.geometry_links if self.link_parts[ln] == "shaft"]
        if not shaft_links:
            return
        zmin, host = np.inf, None
        for ln in shaft_links:
            z = trimesh.transform_points(self.link_mesh(ln).vertices, T0[ln])[:, 2].min()
            if z < zmin:
                zmin, host = z, ln
        if zmin <= -length + 1e-3:
            return
        radius = self.shaft_radius
        top = zmin + 0.5e-3                                  # overlap the mesh by half a millimetre
        cyl = _tube(radius, -length, top)
        cyl.apply_transform(np_invert(T0[host]))            # shaft frame -> host link frame
        rgba = self.links[host].visuals[0].rgba if self.links[host].visuals else (0.7, 0.7, 0.7, 1.0)
        self.links[host].visuals.append(Visual(cyl, rgba))
        self._cache = {k: v for k, v in self._cache.items() if not (isinstance(k, tuple) and k[0] == "mesh")}

    # ------------------------------------------------------------------ structure
    @cached_property
    def link_parts(self) -> dict[str, str]:
        """Part label of every link: shaft / wrist / jaw_1 / jaw_2 (by which driven joint is upstream)."""
        parent_joint = {j.child: j for j in self.joint_order}
        labels = {}
        for ln in self.links:
            part, cur = "shaft", ln
            while cur in parent_joint:
                j = parent_joint[cur]
                if j.name in self._urdf_to_canon:
                    c = JOINT_NAMES[self._urdf_to_canon[j.name][0]]
                    part = {"wrist_pitch": "wrist"}.get(c, c)
                    break
                cur = j.parent
            labels[ln] = part
        return labels

    @property
    def geometry_links(self) -> list[str]:
        return [n for n, l in self.links.items() if l.has_geometry]

    def link_mesh(self, link: str, max_faces: int | None = None) -> trimesh.Trimesh:
        """All visuals of a link merged (link frame); optionally decimated to ``max_faces``."""
        key = ("mesh", link, max_faces)
        if key not in self._cache:
            vs = [v.mesh for v in self.links[link].visuals if len(v.mesh.faces)]
            m = trimesh.util.concatenate(vs) if len(vs) > 1 else vs[0].copy()
            if max_faces is not None and len(m.faces) > max_faces:
                m = decimate(m, max_faces)
            self._cache[key] = m
        return self._cache[key]

    def link_color(self, link: str) -> np.ndarray:
        vs = self.links[link].visuals
        return np.array(vs[0].rgba[:3]) if vs else np.array([0.7, 0.7, 0.7])

    @property
    def shaft_radius(self) -> float:
        if self.spec.shaft_radius is not None:
            return float(self.spec.shaft_radius)
        # radius of shaft-part geometry about the shaft (z) axis, measured at least 3 mm behind the pitch axis
        pts = []
        T0 = self.fk_numpy(np.zeros(3))
        for ln in self.geometry_links:
            if self.link_parts[ln] != "shaft":
                continue
            v = trimesh.transform_points(self.link_mesh(ln).vertices, T0[ln])
            pts.append(v[v[:, 2] < -0.003])
        pts = np.concatenate(pts) if pts else np.zeros((0, 3))
        if len(pts) == 0:
            raise ToolModelError(f"{self.source}: cannot measure the shaft radius (no shaft geometry behind the wrist)")
        return float(np.percentile(np.linalg.norm(pts[:, :2], axis=1), 99))

    # ------------------------------------------------------------------ kinematics
    def _tensors(self, dtype, device):
        key = ("tensors", dtype, str(device))
        if key not in self._cache:
            f = lambda a: torch.as_tensor(np.asarray(a, dtype=float), dtype=dtype, device=device)
            self._cache[key] = {
                "origins": {j.name: f(j.origin) for j in self.joint_order},
                "axes": {j.name: f(j.axis / np.linalg.norm(j.axis)) for j in self.joint_order},
                "T_shaft_root": f(np_invert(self.spec.T_root_shaft)),
                "T_yaw_tooltip": f(self.spec.T_yaw_tooltip),
            }
        return self._cache[key]

    def urdf_joint_values(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """SurgiPose joints (..., 3) -> URDF joint values {name: (...,)} (sign/offset of the spec)."""
        out = {}
        for uj, (i, m) in self._urdf_to_canon.items():
            out[uj] = m.sign * q[..., i] + m.offset
        return out

    def fk(self, q: torch.Tensor, links: list[str] | None = None) -> dict[str, torch.Tensor]:
        """Batched FK.  ``q``: (..., 3) = (wrist_pitch, jaw_1, jaw_2) in radians.

        Returns ``{link: T_shaft_link (..., 4, 4)}`` for every link (or ``links``), plus the keys
        ``"tooltip"`` (the dVRK tool-tip frame) and ``"shaft"`` (identity).  Differentiable w.r.t. q.
        """
        q = torch.as_tensor(q)
        if not torch.is_floating_point(q):
            q = q.double()
        if q.shape[-1] != 3:
            raise ValueError(f"joint vector must end in 3 values (wrist_pitch, jaw_1, jaw_2), got {tuple(q.shape)}")
        tens = self._tensors(q.dtype, q.device)
        batch = q.shape[:-1]
        vals = self.urdf_joint_values(q)
        T = {self.root: tens["T_shaft_root"].expand(batch + (4, 4))}
        for j in self.joint_order:
            Tj = T[j.parent] @ tens["origins"][j.name]
            if j.name in vals:
                ang = vals[j.name]
            else:
                ang = None  # fixed or undriven joint: held at 0
            if ang is not None and j.type in ("revolute", "continuous"):
                R = axis_angle_to_matrix(ang[..., None] * tens["axes"][j.name])
                M = torch.zeros(batch + (4, 4), dtype=q.dtype, device=q.device)
                M[..., :3, :3] = R
                M[..., 3, 3] = 1.0
                Tj = Tj @ M
            elif ang is not None and j.type == "prismatic":
                M = torch.eye(4, dtype=q.dtype, device=q.device).expand(batch + (4, 4)).clone()
                M[..., :3, 3] = ang[..., None] * tens["axes"][j.name]
                Tj = Tj @ M
            T[j.child] = Tj
        # dVRK tool tip: the jaw_1 joint frame turned by the yaw (mean of both jaws), then a fixed offset
        j1 = self.joints[self.spec.joint_map["jaw_1"].urdf_joint]
        j2 = self.spec.joint_map["jaw_2"].urdf_joint
        yaw = 0.5 * (vals[j1.name] + vals[j2])
        Rm = torch.zeros(batch + (4, 4), dtype=q.dtype, device=q.device)
        Rm[..., :3, :3] = axis_angle_to_matrix(yaw[..., None] * tens["axes"][j1.name])
        Rm[..., 3, 3] = 1.0
        T["tooltip"] = T[j1.parent] @ tens["origins"][j1.name] @ Rm @ tens["T_yaw_tooltip"]
        T["shaft"] = torch.eye(4, dtype=q.dtype, device=q.device).expand(batch + (4, 4))
        if links is not None:
            return {k: T[k] for k in links}
        return T

    def fk_links_jac(self, q: np.ndarray, links: list[str]):
        """Float64 numpy FK of ``links`` with the joint screws for analytic Jacobians (no autograd).

        ``q``: (B, 3).  Returns ``T`` (B, L, 4, 4) = T_shaft_link and ``screws``: one entry per driven
        URDF joint, ``(canonical joint index, sign, type, downstream (bool per link), w (B,3), o (B,3))``
        with the joint axis w and a point o on it in the shaft frame, so that a point p fixed to a
        downstream link moves as dp/dq_i = sign * w x (p - o) (revolute) or sign * w (prismatic)."""
        q = np.asarray(q, dtype=np.float64)
        memo = (q.tobytes(), q.shape, tuple(links))
        last = self._cache.get("fk_links_jac_last")
        if last is not None and last[0] == memo:       # the same state again (one render per crop)
            return last[1]
        out = self._fk_links_jac(q, links)
        out[0].flags.writeable = False                  # shared with the next identical call
        for sc in out[1]:
            sc[4].flags.writeable = sc[5].flags.writeable = sc[3].flags.writeable = False
        self._cache["fk_links_jac_last"] = (memo, out)
        return out

    def _fk_links_jac(self, q: np.ndarray, links: list[str]):
        c = self._np_chain(tuple(links))
        B = q.shape[0]
        T = np.empty((B, c["n_frames"], 4, 4))
        S = len(c["screw_canon"])
        W, O = np.empty((B, S, 3)), np.empty((B, S, 3))
        _kin.fk_chain(np.ascontiguousarray(q), c["parent"], c["origin"], c["axis"], c["jtype"], c["canon"], c["sign"],
                      c["offset"], c["T_shaft_root"], T, W, O)
        screws = Screws((int(c["screw_canon"][k]), float(c["screw_sign"][k]), c["screw_type"][k], c["down"][k],
                         W[:, k], O[:, k]) for k in range(S))
        screws.packed = (c["screw_canon"], c["screw_sign"], c["screw_prism"], c["down"], W, O)
        return T[:, c["link_frames"]], screws

    def _np_chain(self, links: tuple):
        """The kinematic tree as the arrays of :func:`surgipose.tool._kinematics_kernels.fk_chain`, and the
        screws' constant parts for ``links`` (cached per links tuple)."""
        key = ("np_chain", links)
        if key in self._cache:
            return self._cache[key]
        frame = {self.root: 0}
        parent, origin, axis, jtype, canon, sign, offset = [], [], [], [], [], [], []
        s_canon, s_sign, s_type = [], [], []
        moved_by = {self.root: []}
        for k, j in enumerate(self.joint_order):
            parent.append(frame[j.parent])
            frame[j.child] = k + 1
            origin.append(np.asarray(j.origin, float))
            axis.append(np.asarray(j.axis, float) / np.linalg.norm(j.axis))
            up = list(moved_by[j.parent])
            if j.name in self._urdf_to_canon and j.type in ("revolute", "continuous", "prismatic"):
                i, m = self._urdf_to_canon[j.name]
                jtype.append(_kin.PRISMATIC if j.type == "prismatic" else _kin.REVOLUTE)
                canon.append(i)
                sign.append(float(m.sign))
                offset.append(float(m.offset))
                s_canon.append(i)
                s_sign.append(float(m.sign))
                s_type.append(j.type)
                up.append(len(s_canon) - 1)
            else:                            # fixed, or a joint no SurgiPose joint drives (held at 0)
                jtype.append(_kin.FIXED)
                canon.append(0)
                sign.append(0.0)
                offset.append(0.0)
            moved_by[j.child] = up
        down = np.zeros((len(s_canon), len(links)), bool)
        for li, ln in enumerate(links):
            down[moved_by[ln], li] = True
        down.flags.writeable = False
        c = {"parent": np.array(parent, np.int64), "origin": np.array(origin, float).reshape(-1, 4, 4),
             "axis": np.array(axis, float).reshape(-1, 3), "jtype": np.array(jtype, np.int64),
             "canon": np.array(canon, np.int64), "sign": np.array(sign, float), "offset": np.array(offset, float),
             "T_shaft_root": np.ascontiguousarray(np_invert(self.spec.T_root_shaft), dtype=float),
             "n_frames": len(frame), "link_frames": np.array([frame[ln] for ln in links], np.int64),
             "screw_canon": np.array(s_canon, np.int64), "screw_sign": np.array(s_sign, float), "screw_type": s_type,
             "screw_prism": np.array([t == "prismatic" for t in s_type], np.bool_), "down": down}
        self._cache[key] = c
        return c

    @staticmethod
    def increment_twists(R0: np.ndarray, t0: np.ndarray, screws, n_links: int) -> np.ndarray:
        """Per-link twists (L, 9, 6) = [omega_c, v_c] of the increment x = [omega, dt, dq] of
        :func:`surgipose.refine.refine_lm` (R = Exp(omega) R0, t = t0 + dt, q = q0 + dq): a camera-frame
        point X fixed to link l moves as dX/dx_c = omega_c x X + v_c.  ``screws`` from
        :meth:`fk_links_jac` (one state).  Batched: ``R0`` (B, 3, 3), ``t0`` (B, 3) and screws of B
        states -> (B, L, 9, 6)."""
        batched = R0.ndim == 3
        R0, t0 = (R0, t0) if batched else (R0[None], t0[None])
        canon, sign, prism, down, W, O = Screws.pack(screws)
        tw = np.empty((len(R0), n_links, 9, 6))
        _kin.increment_twists(np.ascontiguousarray(R0, dtype=float), np.ascontiguousarray(t0, dtype=float), canon, sign,
                              prism, down, W, O, tw)
        return tw if batched else tw[0]

    @staticmethod
    def point_grads_to_state(R: np.ndarray, p_s: np.ndarray, g: np.ndarray, screws, li: np.ndarray):
        """Chain rule for X = R p_s + t: camera-frame gradients ``g`` (B, N, 3) of points ``p_s``
        (B, N, 3, shaft frame) fixed to links ``li`` (N,) -> dL/dT_camera_shaft (B, 4, 4) and dL/dq (B, 3)."""
        nB = g.shape[0]
        gT = np.zeros((nB, 4, 4))
        gT[:, :3, :3] = np.einsum("bpi,bpj->bij", g, p_s)
        gT[:, :3, 3] = g.sum(1)
        g_s = np.einsum("bji,bpj->bpi", R, g)                            # R^T g: shaft frame
        mom_p = np_cross(p_s, g_s)                                       # moments about the origin
        gq = np.zeros((nB, 3))
        for i, sign, jtype, down, w, o in screws:
            sel = down[li]
            if not sel.any():
                continue
            gsum = g_s[:, sel].sum(1)
            if jtype == "prismatic":
                gq[:, i] += sign * (w * gsum).sum(1)
            else:
                gq[:, i] += sign * (w * (mom_p[:, sel].sum(1) - np_cross(o, gsum))).sum(1)
        return gT, gq

    def tooltip_numpy(self, q) -> np.ndarray:
        """T_shaft_tooltip (..., 4, 4) of joints ``q`` (..., 3): the ``"tooltip"`` of :meth:`fk`, in
        float64 numpy without torch (the jaws' parent link from the compiled chain, then the yaw turn
        and the fixed offset), about 30x faster for a few states."""
        q = np.asarray(q, dtype=np.float64)
        batch = q.shape[:-1]
        q2 = np.ascontiguousarray(q.reshape(-1, 3))
        j1 = self.joints[self.spec.joint_map["jaw_1"].urdf_joint]
        m1, m2 = self.spec.joint_map["jaw_1"], self.spec.joint_map["jaw_2"]
        T_parent = self._fk_links_jac(q2, [j1.parent])[0][:, 0]
        i1, i2 = JOINT_NAMES.index("jaw_1"), JOINT_NAMES.index("jaw_2")
        yaw = 0.5 * ((m1.sign * q2[:, i1] + m1.offset) + (m2.sign * q2[:, i2] + m2.offset))
        c = self._cache.get("tooltip_consts")
        if c is None:
            axis = np.asarray(j1.axis, float) / np.linalg.norm(j1.axis)
            c = self._cache["tooltip_consts"] = (np.asarray(j1.origin, float), axis,
                                                 np.asarray(self.spec.T_yaw_tooltip, float))
        origin, axis, T_yt = c
        Rm = np.zeros((len(q2), 4, 4))
        Rm[:, :3, :3] = rotvec_to_matrix(yaw[:, None] * axis)
        Rm[:, 3, 3] = 1.0
        return (T_parent @ origin @ Rm @ T_yt).reshape(batch + (4, 4))

    def fk_numpy(self, q) -> dict[str, np.ndarray]:
        out = self.fk(torch.as_tensor(np.asarray(q, dtype=float)))
        return {k: v.numpy() for k, v in out.items()}

    def model_points(self, n: int = 500, seed: int = 0) -> dict[str, np.ndarray]:
        """Surface samples per geometry link (link frame), for ADD-style metrics; deterministic."""
        rng = np.random.default_rng(seed)
        areas = {ln: self.link_mesh(ln).area for ln in self.geometry_links}
        total = sum(areas.values())
        out = {}
        for ln, a in areas.items():
            k = max(8, int(round(n * a / total)))
            m = self.link_mesh(ln)
            pts, _ = trimesh.sample.sample_surface(m, k, seed=int(rng.integers(1 << 31)))
            out[ln] = np.asarray(pts)
        return out

    def __repr__(self):
        return (f"ToolModel({self.name!r}, links={len(self.links)}, joints={len(self.joints)}, "
                f"source={self.source!r})")


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Quadric decimation to at most ``max_faces`` (fast-simplification); the exact mesh is unchanged.

    Quadric decimation stalls on some meshes (the 2026 jaws stop near 3.4k faces, the 2026 wrist near
    600); the exact mesh is then simplified by vertex clustering on the finest grid that fits instead."""
    import fast_simplification

    if len(mesh.faces) <= max_faces:
        return mesh.copy()
    reduction = 1.0 - max_faces / len(mesh.faces)
    v0, f0 = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    v, f = fast_simplification.simplify(v0, f0, target_reduction=reduction)
    if len(f) > max_faces:
        v, f = _cluster_to(v0, f0, max_faces)
    return trimesh.Trimesh(v, f, process=True)


def _cluster_once(v: np.ndarray, f: np.ndarray, cell: float):
    keys = np.floor((v - v.min(0)) / cell).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    nv = np.zeros((inv.max() + 1, 3))
    np.add.at(nv, inv, v)
    nv /= np.bincount(inv)[:, None]
    nf = inv[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    _, keep = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    return nv, nf[np.sort(keep)]


def _cluster_to(v: np.ndarray, f: np.ndarray, max_faces: int):
    """Vertex clustering with the smallest grid cell (bisection) that leaves <= max_faces faces."""
    size = float(np.ptp(v, axis=0).max()) or 1.0
    lo, hi = size * 1e-5, size * 2.0
    best = _cluster_once(v, f, hi)
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        cand = _cluster_once(v, f, mid)
        if len(cand[1]) <= max_faces:
            best, hi = cand, mid
        else:
            lo = mid
        if hi / lo < 1.02:
            break
    return best


def _tube(radius: float, z0: float, z1: float, sections: int = 32, ring_step: float = 0.01) -> trimesh.Trimesh:
    """Closed cylinder about z from z0 to z1 with a ring every ``ring_step`` (short faces, so that
    clipping at the camera plane drops little of it)."""
    zs = np.linspace(z0, z1, max(2, int(np.ceil((z1 - z0) / ring_step)) + 1))
    th = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(th), radius * np.sin(th)], 1)
    V = np.concatenate([np.c_[ring, np.full(sections, z)] for z in zs] + [[[0.0, 0.0, z0], [0.0, 0.0, z1]]])
    F = []
    n, c0, c1 = len(zs), len(zs) * sections, len(zs) * sections + 1
    for k in range(n - 1):
        for j in range(sections):
            a, b = k * sections + j, k * sections + (j + 1) % sections
            F += [[a, b, a + sections], [b, b + sections, a + sections]]
    for j in range(sections):
        F += [[c0, (j + 1) % sections, j], [c1, (n - 1) * sections + j, (n - 1) * sections + (j + 1) % sections]]
    return trimesh.Trimesh(V, np.array(F), process=False)
