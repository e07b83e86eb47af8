"""Tool trajectories for synthetic videos: ``Trajectory`` = per-frame ``T_camera_shaft`` (N,4,4) + ``q`` (N,3).

Generators (all seeded, deterministic, inside the coupled joint limits ``model.spec.limits``):

* :func:`tissue_lift` -- approach the tissue with the jaws opening, close on it, lift it towards the
  camera, hold;
* :func:`needle_pickup` -- approach a (virtual) needle lying on the tissue, turn the wrist to align,
  close on it, lift while rolling the shaft to present the needle;
* :func:`random_motion` -- smooth random motion: a uniform cubic B-spline through random control states
  (tool-tip position inside a shrunken view frustum at 70-130 mm, shaft direction in a cone, roll, dVRK
  joints inside the limit box); a B-spline stays inside the convex hull of its control points, so the
  tip stays in view and the joints stay within the (convex) limits;
* :func:`replay` -- a recorded dVRK PSM motion (``measured_cp`` + ``measured_js`` CSVs, see
  :func:`replay` for how it is mapped into view), jaw synthesised.

Poses are planned for the **dVRK tool tip** (the frame in ``ToolModel.fk(q)["tooltip"]``), and the shaft
pose follows as ``T_camera_shaft = T_camera_tooltip . inv(T_shaft_tooltip(q))``.  The shaft enters the
image from an edge (mostly the top): its direction ``d`` (shaft +z, towards the tip) points away from the
camera and down/sideways, so ``-d`` leaves the image.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..geometry import np_invert, np_transform
from ..joints import q_dvrk_to_model
from .scene import SynthError

from ._names import TRAJECTORIES  # noqa: F401  (re-exported; torch-free for the command line)


@dataclass
class Trajectory:
    """Per-frame ground truth of a tool motion seen from a fixed endoscope.

    ``T_camera_shaft`` (N,4,4) maps the shaft frame to the camera frame; ``q`` (N,3) are the model joints
    (wrist_pitch, jaw_1, jaw_2); frame k is shown at ``k / fps`` seconds."""

    T_camera_shaft: np.ndarray
    q: np.ndarray
    fps: float = 30.0
    name: str = ""
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.T_camera_shaft = np.asarray(self.T_camera_shaft, dtype=float).reshape(-1, 4, 4)
        self.q = np.asarray(self.q, dtype=float).reshape(-1, 3)
        if len(self.T_camera_shaft) != len(self.q):
            raise SynthError(f"trajectory '{self.name}': {len(self.T_camera_shaft)} poses but {len(self.q)} joint rows")

    def __len__(self) -> int:
        return len(self.q)

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self)) / float(self.fps)

    def T_camera_tooltip(self, model) -> np.ndarray:
        return self.T_camera_shaft @ model.fk_numpy(self.q)["tooltip"].reshape(-1, 4, 4)

    def to_table(self, model):
        """The ground-truth :class:`~surgipose.table.KinematicsTable` (time_s = frame / fps)."""
        from ..table import KinematicsTable

        return KinematicsTable.from_states(model, np.arange(len(self)), self.times, self.T_camera_shaft, self.q)

    def in_limits(self, model) -> np.ndarray:
        return np.asarray(model.spec.limits.contains(self.q))

    def tooltip_pixels(self, model, camera: Camera) -> np.ndarray:
        return camera.project(self.T_camera_tooltip(model)[:, :3, 3], distort=False)


# ----------------------------------------------------------------------------- pose helpers


def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-9:
        p = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def shaft_rotation(d: np.ndarray, roll: float, d_ref: np.ndarray) -> np.ndarray:
    """R_camera_shaft with shaft +z along ``d``: the minimal rotation from a reference frame whose z is
    ``d_ref`` (continuous for d within a cone around d_ref), then ``roll`` about the shaft."""
    z = d_ref / np.linalg.norm(d_ref)
    x = np.cross([0.0, 1.0, 0.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0, 0])
    R0 = np.stack([x, np.cross(z, x), z], 1)
    return _rot_between(z, d) @ R0 @ _rz(roll)


def shaft_direction(entry_deg: float, incline_deg: float) -> np.ndarray:
    """Unit shaft direction (towards the tip) for a shaft that leaves the image towards image angle
    ``entry_deg`` (0 = right, 90 = down, 270 = up; y down) and is inclined ``incline_deg`` from the
    optical axis."""
    e, i = math.radians(entry_deg + 180.0), math.radians(incline_deg)
    return np.array([math.sin(i) * math.cos(e), math.sin(i) * math.sin(e), math.cos(i)])


def states_to_trajectory(model, tip: np.ndarray, d: np.ndarray, roll: np.ndarray, dvrk: np.ndarray,
                         d_ref: np.ndarray, fps: float, name: str, info: dict | None = None) -> Trajectory:
    """Per-frame tool-tip position (N,3), shaft direction (N,3), roll (N,), dVRK joints (N,3) -> Trajectory."""
    q = q_dvrk_to_model(dvrk)
    q = model.spec.limits.project(q)
    T_st = model.fk_numpy(q)["tooltip"].reshape(-1, 4, 4)
    T = np.zeros((len(q), 4, 4))
    for k in range(len(q)):
        R = shaft_rotation(d[k], float(roll[k]), d_ref)
        T_ct_rot = np_transform(R, [0, 0, 0]) @ T_st[k]       # tooltip orientation/offset for this shaft rotation
        T[k] = np_transform(R, tip[k] - T_ct_rot[:3, 3])
    return Trajectory(T, q, fps, name, dict(info or {}))


def _minjerk(tau):
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def keyframes(times: np.ndarray, keys: list[tuple[float, dict]]) -> dict:
    """Piecewise minimum-jerk interpolation of keyframed values at normalised ``times`` in [0, 1].

    ``keys`` = [(s, {name: value}), ...] with increasing s; every key must define every name."""
    ss = np.array([k[0] for k in keys])
    out = {}
    for name in keys[0][1]:
        vals = np.array([np.asarray(k[1][name], float) for k in keys])
        res = np.zeros((len(times),) + vals.shape[1:])
        for i, t in enumerate(times):
            j = int(np.clip(np.searchsorted(ss, t, side="right") - 1, 0, len(ss) - 2))
            tau = (t - ss[j]) / max(ss[j + 1] - ss[j], 1e-12)
            w = _minjerk(tau)
            res[i] = (1 - w) * vals[j] + w * vals[j + 1]
        out[name] = res
    return out


def _visible(model, camera: Camera, traj: Trajectory, margin: float = 0.08, zmin=0.055, zmax=0.155) -> bool:
    """Every frame: the tool tip inside the image by ``margin`` (fraction of its size), the wrist-pitch
    axis (shaft origin) inside the image, both at 55-155 mm depth."""
    W, H = camera.width, camera.height
    ok = True
    for pts, mg in ((traj.T_camera_tooltip(model)[:, :3, 3], margin), (traj.T_camera_shaft[:, :3, 3], 0.0)):
        uv = camera.project(pts, distort=False)
        ok &= bool(np.all(np.isfinite(uv).all(1) & (uv[:, 0] >= mg * W - 0.5) & (uv[:, 0] <= (1 - mg) * W - 0.5)
                          & (uv[:, 1] >= mg * H - 0.5) & (uv[:, 1] <= (1 - mg) * H - 0.5)
                          & (pts[:, 2] > zmin) & (pts[:, 2] < zmax)))
    return ok


def _point_at(camera: Camera, fu: float, fv: float, z: float) -> np.ndarray:
    """Camera-frame point at depth z that projects to (fu*W, fv*H)."""
    u, v = fu * camera.width, fv * camera.height
    return np.array([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z])


def _retry(make, model, camera, seed: int, name: str, tries: int = 40) -> Trajectory:
    for k in range(tries):
        tr = make(np.random.default_rng([int(seed), k]))
        if _visible(model, camera, tr):
            tr.info["attempt"] = k
            return tr
    raise SynthError(f"trajectory '{name}': could not keep the tool in view for this camera "
                     f"({camera.width}x{camera.height}, fx={camera.fx:g}) after {tries} seeded attempts")


def _common(rng, camera):
    entry = rng.uniform(215.0, 325.0)            # the shaft leaves through the top edge (or a top corner)
    incline = rng.uniform(40.0, 62.0)
    d = shaft_direction(entry, incline)
    return d, rng.uniform(-math.pi, math.pi)


def _lim(model):
    L = model.spec.limits
    return L.pitch, L.yaw, L.jaw


def tissue_lift(model, camera: Camera, n_frames: int, fps: float = 30.0, seed: int = 0) -> Trajectory:
    """Approach, open the jaws, grasp the tissue (close), lift it ~15-20 mm towards the camera, hold."""
    def make(rng):
        d, roll = _common(rng, camera)
        G = _point_at(camera, rng.uniform(0.36, 0.64), rng.uniform(0.55, 0.72), rng.uniform(0.095, 0.125))
        lift = np.array([rng.uniform(-0.003, 0.003), -rng.uniform(0.004, 0.008), -rng.uniform(0.006, 0.012)])
        start = G - d * rng.uniform(0.010, 0.016) + np.array([rng.uniform(-0.003, 0.003), 0, 0])
        p0, y0 = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
        pg, yg = rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6)
        jo = rng.uniform(0.7, 1.1)
        jg = rng.uniform(-0.05, 0.08)          # closed on tissue (slightly open or squeezed)
        dr = rng.normal(0, 0.05, 3)
        keys = [
            (0.00, dict(tip=start, d=d, roll=roll, dv=[p0, y0, 0.1])),
            (0.25, dict(tip=G - d * 0.006 + [0, -0.002, 0], d=d + dr * 0.5, roll=roll + 0.1, dv=[pg, yg, jo])),
            (0.38, dict(tip=G, d=d + dr * 0.5, roll=roll + 0.1, dv=[pg, yg, jo])),
            (0.50, dict(tip=G, d=d + dr * 0.5, roll=roll + 0.1, dv=[pg, yg, jg])),
            (0.80, dict(tip=G + lift, d=d + dr, roll=roll + 0.2, dv=[pg * 0.6, yg * 0.6, jg])),
            (1.00, dict(tip=G + lift * 1.05, d=d + dr, roll=roll + 0.25, dv=[pg * 0.5, yg * 0.5, jg])),
        ]
        return _from_keys(model, keys, n_frames, fps, "tissue_lift", d)
    return _retry(make, model, camera, seed, "tissue_lift")


def needle_pickup(model, camera: Camera, n_frames: int, fps: float = 30.0, seed: int = 0) -> Trajectory:
    """Approach a needle on the tissue, yaw the wrist to align, open, close on it, lift while rolling."""
    def make(rng):
        d, roll = _common(rng, camera)
        N = _point_at(camera, rng.uniform(0.36, 0.64), rng.uniform(0.55, 0.72), rng.uniform(0.095, 0.125))
        start = N - d * rng.uniform(0.010, 0.016) + np.array([rng.uniform(-0.004, 0.004), 0, 0])
        ya = rng.uniform(-0.9, 0.9)            # wrist yaw that aligns the jaws with the needle
        pa = rng.uniform(-0.5, 0.5)
        jo = rng.uniform(0.5, 0.9)
        jn = rng.uniform(0.03, 0.08)           # jaws closed on a needle (~0.5 mm wire)
        lift = np.array([0, -rng.uniform(0.004, 0.007), -rng.uniform(0.006, 0.012)])
        droll = rng.choice([-1, 1]) * rng.uniform(0.6, 1.2)
        keys = [
            (0.00, dict(tip=start, d=d, roll=roll, dv=[0.0, 0.0, 0.0])),
            (0.20, dict(tip=N - d * 0.008, d=d, roll=roll, dv=[pa, ya, 0.2])),
            (0.32, dict(tip=N - d * 0.004, d=d, roll=roll, dv=[pa, ya, jo])),
            (0.42, dict(tip=N, d=d, roll=roll, dv=[pa, ya, jo])),
            (0.52, dict(tip=N, d=d, roll=roll, dv=[pa, ya, jn])),
            (0.75, dict(tip=N + lift, d=d, roll=roll + 0.5 * droll, dv=[pa * 0.5, ya * 0.3, jn])),
            (1.00, dict(tip=N + lift * 1.1, d=d, roll=roll + droll, dv=[-pa * 0.3, ya * 0.1, jn])),
        ]
        return _from_keys(model, keys, n_frames, fps, "needle_pickup", d)
    return _retry(make, model, camera, seed, "needle_pickup")


def _from_keys(model, keys, n_frames, fps, name, d_ref):
    lo = np.array([l[0] for l in _lim(model)]) * 0.97
    hi = np.array([l[1] for l in _lim(model)]) * 0.97
    for _, k in keys:
        k["dv"] = np.clip(np.asarray(k["dv"], float), lo, hi)
        k["d"] = np.asarray(k["d"], float) / np.linalg.norm(k["d"])
    s = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    v = keyframes(s, keys)
    dd = v["d"] / np.linalg.norm(v["d"], axis=1, keepdims=True)
    return states_to_trajectory(model, v["tip"], dd, v["roll"], v["dv"], d_ref, fps, name)


def _bspline(ctrl: np.ndarray, n: int) -> np.ndarray:
    """Uniform cubic B-spline through (approximating) control points (M, D), sampled at n points."""
    M = len(ctrl)
    t = np.linspace(0.0, M - 3 - 1e-9, n) if n > 1 else np.zeros(1)
    i = np.clip(np.floor(t).astype(int), 0, M - 4)
    u = (t - i)[:, None]
    b0 = (1 - u) ** 3 / 6
    b1 = (3 * u ** 3 - 6 * u ** 2 + 4) / 6
    b2 = (-3 * u ** 3 + 3 * u ** 2 + 3 * u + 1) / 6
    b3 = u ** 3 / 6
    return b0 * ctrl[i] + b1 * ctrl[i + 1] + b2 * ctrl[i + 2] + b3 * ctrl[i + 3]


def random_motion(model, camera: Camera, n_frames: int, fps: float = 30.0, seed: int = 0,
                  seconds_per_knot: float = 0.9) -> Trajectory:
    """Smooth random motion (see module docstring): everything stays in view and within the limits."""
    def make(rng):
        d0, roll0 = _common(rng, camera)
        M = max(4, int(math.ceil(n_frames / fps / seconds_per_knot)) + 3)
        z = rng.uniform(0.07, 0.13, M)
        fu, fv = rng.uniform(0.3, 0.7, M), rng.uniform(0.5, 0.75, M)
        tip = np.stack([_point_at(camera, a, b, c) for a, b, c in zip(fu, fv, z)])
        # shaft directions within 15 deg of d0
        dirs = []
        for _ in range(M):
            v = d0 + np.tan(math.radians(15)) * rng.uniform(-1, 1, 3) / math.sqrt(3)
            dirs.append(v / np.linalg.norm(v))
        roll = roll0 + np.cumsum(rng.uniform(-0.5, 0.5, M))
        lo = np.array([l[0] for l in _lim(model)]) * 0.95
        hi = np.array([l[1] for l in _lim(model)]) * 0.95
        dv = lo + (hi - lo) * rng.random((M, 3))
        dv[:, 0] *= 0.8
        ctrl = np.concatenate([tip, np.array(dirs), roll[:, None], dv], 1)
        c = _bspline(ctrl, n_frames)
        dd = c[:, 3:6] / np.linalg.norm(c[:, 3:6], axis=1, keepdims=True)
        return states_to_trajectory(model, c[:, :3], dd, c[:, 6], c[:, 7:10], d0, fps, "random")
    return _retry(make, model, camera, seed, "random")


# ----------------------------------------------------------------------------- replay of recorded dVRK motion


def _read_csv_columns(path: Path, need: list[str]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise SynthError(f"{path}: file not found")
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise SynthError(f"{path}: unreadable ({e})") from None
    if len(rows) < 3:
        raise SynthError(f"{path}: needs a header and at least 2 rows")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in need if c not in header]
    if missing:
        raise SynthError(f"{path}: missing columns {', '.join(missing)}")
    out = {}
    for c in need:
        i = header.index(c)
        try:
            out[c] = np.array([float(r[i]) for r in rows[1:] if r])
        except (ValueError, IndexError):
            raise SynthError(f"{path}: column '{c}' has a non-numeric or missing value") from None
    return out


def load_dvrk_recording(cp_csv, js_csv=None) -> dict:
    """Read a dVRK ``measured_cp`` CSV (``header_stamp_s, x_m, y_m, z_m, qx, qy, qz, qw``: the PSM tool-tip
    pose, ``frame_id`` ECM) and its ``measured_js`` sibling (``header_stamp_s, pos_outer_wrist_pitch,
    pos_outer_wrist_yaw``; default: the same name with ``_cp`` replaced by ``_js``).
    Returns {t (N,), T_ecm_tooltip (N,4,4), pitch (N,), yaw (N,)} on the cp time stamps."""
    from scipy.spatial.transform import Rotation

    cp = Path(cp_csv)
    if js_csv is None:
        name = cp.name.replace("measured_cp", "measured_js").replace("setpoint_cp", "setpoint_js")
        if name == cp.name:
            raise SynthError(f"{cp}: cannot find the joint-state CSV (expected a name containing 'measured_cp')")
        js_csv = cp.with_name(name)
    js = Path(js_csv)
    c = _read_csv_columns(cp, ["header_stamp_s", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"])
    j = _read_csv_columns(js, ["header_stamp_s", "pos_outer_wrist_pitch", "pos_outer_wrist_yaw"])
    t = c["header_stamp_s"]
    if not np.all(np.diff(t) > 0):
        order = np.argsort(t, kind="stable")
        c = {k: v[order] for k, v in c.items()}
        t = c["header_stamp_s"]
        keep = np.concatenate([[True], np.diff(t) > 0])
        c = {k: v[keep] for k, v in c.items()}
        t = c["header_stamp_s"]
    quat = np.stack([c["qx"], c["qy"], c["qz"], c["qw"]], 1)
    qn = np.linalg.norm(quat, axis=1)
    if not np.all(qn > 1e-6):
        raise SynthError(f"{cp}: quaternion qx,qy,qz,qw has zero length on line {int(np.argmin(qn)) + 2}")
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(quat / qn[:, None]).as_matrix()
    T[:, :3, 3] = np.stack([c["x_m"], c["y_m"], c["z_m"]], 1)
    jo = np.argsort(j["header_stamp_s"], kind="stable")
    tj = j["header_stamp_s"][jo]
    if tj[-1] < t[0] or tj[0] > t[-1]:
        raise SynthError(f"{js}: joint-state time stamps do not overlap those of {cp.name}")
    pitch = np.interp(t, tj, j["pos_outer_wrist_pitch"][jo])
    yaw = np.interp(t, tj, j["pos_outer_wrist_yaw"][jo])
    return {"t": t - t[0], "T_ecm_tooltip": T, "pitch": pitch, "yaw": yaw, "source": str(cp), "js_source": str(js)}


def _resample_poses(t_src, T_src, t_new):
    from scipy.spatial.transform import Rotation, Slerp

    p = np.stack([np.interp(t_new, t_src, T_src[:, i, 3]) for i in range(3)], 1)
    R = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))(np.clip(t_new, t_src[0], t_src[-1])).as_matrix()
    T = np.tile(np.eye(4), (len(t_new), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    return T


def synth_jaw(n: int, fps: float, rng: np.random.Generator, limits) -> np.ndarray:
    """Smooth open/close cycles (2-4 s period, 0..0.6-1.0 rad), starting closed, inside the jaw limits."""
    t = np.arange(n) / fps
    out = np.zeros(n)
    t0 = 0.0
    t_end = t[-1] if n else -1.0
    while t0 <= t_end:
        period = rng.uniform(2.0, 4.0)
        amp = rng.uniform(0.6, 1.0)
        closed = rng.uniform(-0.02, 0.08)
        m = (t >= t0) & (t < t0 + period)
        ph = (t[m] - t0) / period
        out[m] = closed + (amp - closed) * 0.5 * (1 - np.cos(2 * np.pi * ph))
        t0 += period
    return np.clip(out, limits.jaw[0], limits.jaw[1])


def replay(model, camera: Camera, csv_path, n_frames: int | None = None, fps: float = 30.0, seed: int = 0,
           js_csv=None, start_s: float = 0.0, depth: float = 0.10, motion_scale: float | None = None) -> Trajectory:
    """Replay a recorded dVRK motion (tool-tip pose ``measured_cp`` + wrist pitch/yaw ``measured_js``).

    Mapping into view (the recording's ECM frame is not our endoscope, and the tool was ~60 deg off its
    axis): one rigid change of viewing frame ``A`` is applied to the whole recording, i.e. the motion is
    kept exactly as it happened, only seen from a different place:

    1. resample at ``fps`` from ``start_s`` (linear positions, slerp rotations; ``n_frames`` frames, or
       all that the recording has);
    2. shaft pose in the recording: ``T_ecm_shaft = T_ecm_tooltip . inv(T_shaft_tooltip(q))`` with the
       recorded wrist pitch/yaw and the synthesised jaw (smooth seeded open/close cycles);
    3. ``A``'s rotation is the minimal rotation taking the *first* frame's shaft direction onto a visible
       one (shaft from the top of the image, inclined 50 deg, turned by a seeded angle);
    4. ``A``'s translation puts the mean tool-tip position of the window at ``depth`` on the optical axis;
    5. if the tip would then leave the image or the 55-155 mm depth band, tip positions are scaled about
       their mean by the largest factor <= 1 that keeps them in (``motion_scale`` forces a factor).
       Rotations, wrist joints and timing are never changed; the factor used is in ``info``.
    """
    rec = load_dvrk_recording(csv_path, js_csv)
    t_src = rec["t"]
    dur = t_src[-1] - start_s
    if dur <= 0:
        raise SynthError(f"{csv_path}: start {start_s} s is past the end of the recording ({t_src[-1]:.2f} s)")
    avail = int(math.floor(dur * fps + 1e-9)) + 1
    n = avail if not n_frames else min(int(n_frames), avail)
    t_new = start_s + np.arange(n) / fps
    T_ecm_tip = _resample_poses(t_src, rec["T_ecm_tooltip"], t_new)
    lim = model.spec.limits
    pitch = np.clip(np.interp(t_new, t_src, rec["pitch"]), *lim.pitch)
    yaw = np.clip(np.interp(t_new, t_src, rec["yaw"]), *lim.yaw)
    rng = np.random.default_rng([int(seed), 9])
    jaw = synth_jaw(n, fps, rng, lim)
    q = lim.project(q_dvrk_to_model(np.stack([pitch, yaw, jaw], 1)))
    T_st = model.fk_numpy(q)["tooltip"].reshape(-1, 4, 4)
    T_ecm_shaft = T_ecm_tip @ np_invert(T_st)
    d_target = shaft_direction(270.0 + rng.uniform(-35, 35), 50.0)
    R_A = _rot_between(T_ecm_shaft[0, :3, 2], d_target)
    tips = np.einsum("ij,nj->ni", R_A, T_ecm_tip[:, :3, 3])
    mean = tips.mean(0)
    target = np.array([0.0, 0.0, depth])
    R_cam_tip = np.einsum("ij,njk->nik", R_A, T_ecm_tip[:, :3, :3])

    def build(scale):
        T_ct = np.tile(np.eye(4), (n, 1, 1))
        T_ct[:, :3, :3] = R_cam_tip
        T_ct[:, :3, 3] = target + scale * (tips - mean)
        return Trajectory(T_ct @ np_invert(T_st), q, fps, "replay")

    if motion_scale is not None:
        scale = float(motion_scale)
    else:
        scale = 1.0
        if not _visible(model, camera, build(1.0), margin=0.05):
            lo_s, hi_s = 0.0, 1.0
            for _ in range(20):
                mid = 0.5 * (lo_s + hi_s)
                if _visible(model, camera, build(mid), margin=0.05):
                    lo_s = mid
                else:
                    hi_s = mid
            scale = lo_s
    tr = build(scale)
    tr.info.update(source=rec["source"], js_source=rec["js_source"], start_s=start_s, motion_scale=scale,
                   recording_s=float(t_src[-1]))
    return tr


def make_trajectory(name: str, model, camera: Camera, n_frames: int, fps: float = 30.0, seed: int = 0,
                    replay_csv=None, **kw) -> Trajectory:
    """Dispatch by name: ``tissue_lift``, ``needle_pickup``, ``random`` or ``replay`` (needs ``replay_csv``)."""
    if fps <= 0:
        raise SynthError(f"fps must be positive, got {fps}")
    if name == "replay":
        if replay_csv is None:
            raise SynthError("trajectory 'replay' needs a recorded motion CSV (--replay-csv)")
        return replay(model, camera, replay_csv, n_frames, fps, seed, **kw)
    if replay_csv is not None:
        raise SynthError(f"--replay-csv is only used with trajectory 'replay', not '{name}'")
    if n_frames is None or n_frames < 1:
        raise SynthError(f"number of frames must be >= 1, got {n_frames}")
    gens = {"tissue_lift": tissue_lift, "needle_pickup": needle_pickup, "random": random_motion}
    if name not in gens:
        raise SynthError(f"unknown trajectory '{name}' (choose from {', '.join(TRAJECTORIES)})")
    return gens[name](model, camera, int(n_frames), fps, seed, **kw)
