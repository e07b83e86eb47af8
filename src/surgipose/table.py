"""The kinematics table (docs/conventions.md): one CSV row per video frame.

Columns: ``frame, time_s, tx, ty, tz, qx, qy, qz, qw`` (T_camera_tooltip), ``wrist_pitch, wrist_yaw,
jaw`` (dVRK), ``jaw_1, jaw_2`` (model), ``shaft_tx .. shaft_qw`` (T_camera_shaft), then optional
per-frame quality columns (``status``, ``loss``, ``iou``, ``iterations``, ...).

:class:`KinematicsTable` holds the numbers as numpy arrays; :class:`TableWriter` appends rows to a
CSV incrementally (flushed per row, so an interrupted run can resume from the last complete row).
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SurgiposeError
from .geometry import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from .joints import model_to_dvrk

POSE_COLS = ["tx", "ty", "tz", "qx", "qy", "qz", "qw"]
SHAFT_COLS = ["shaft_" + c for c in POSE_COLS]
JOINT_COLS = ["wrist_pitch", "wrist_yaw", "jaw", "jaw_1", "jaw_2"]
CORE_COLS = ["frame", "time_s", *POSE_COLS, *JOINT_COLS, *SHAFT_COLS]
STATUSES = ("tracked", "reinitialised", "lost", "no_mask", "gt")


class TableError(SurgiposeError):
    """Malformed kinematics CSV (message names the file and the problem)."""


def pose_to_row(T: np.ndarray) -> list[float]:
    if not np.isfinite(T[:3, :4]).all():             # no estimate (lost frame): a row of NaN
        return [math.nan] * 7
    q = quat_xyzw_from_matrix(T[:3, :3])
    return [*map(float, T[:3, 3]), *map(float, q)]


def row_to_pose(vals) -> np.ndarray:
    T = np.eye(4)
    v = np.asarray(vals, dtype=float)
    T[:3, 3] = v[:3]
    T[:3, :3] = matrix_from_quat_xyzw(v[3:7])
    return T


@dataclass
class KinematicsTable:
    """Per-frame state: frame index, time, T_camera_shaft, model joints and optional extras."""

    frame: np.ndarray                    # (N,) int
    time_s: np.ndarray                   # (N,)
    T_camera_shaft: np.ndarray           # (N, 4, 4); NaN rows = no estimate
    q: np.ndarray                        # (N, 3) model joints (wrist_pitch, jaw_1, jaw_2)
    T_camera_tooltip: np.ndarray         # (N, 4, 4)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""

    def __len__(self):
        return len(self.frame)

    @property
    def dvrk(self) -> np.ndarray:
        return np.stack(model_to_dvrk(self.q[:, 0], self.q[:, 1], self.q[:, 2]), axis=-1)

    @property
    def valid(self) -> np.ndarray:
        ok = np.isfinite(self.T_camera_tooltip[:, :3, 3]).all(1) & np.isfinite(self.q).all(1)
        if "status" in self.extras:
            ok &= np.array([s not in ("lost", "no_mask") for s in self.extras["status"]])
        return ok

    @classmethod
    def from_states(cls, model, frames, times, T_camera_shaft, q, extras=None):
        """Build from estimates; the tool tip is computed with the model's FK."""
        T_cs = np.asarray(T_camera_shaft, dtype=float).reshape(-1, 4, 4)
        q = np.asarray(q, dtype=float).reshape(-1, 3)
        T_st = model.tooltip_numpy(np.nan_to_num(q)).reshape(-1, 4, 4)
        T_ct = T_cs @ T_st
        T_ct[~np.isfinite(q).all(1)] = np.nan
        return cls(np.asarray(frames, dtype=int), np.asarray(times, dtype=float), T_cs, q, T_ct, dict(extras or {}))

    def row(self, i: int) -> dict:
        d = {"frame": int(self.frame[i]), "time_s": float(self.time_s[i])}
        d.update(zip(POSE_COLS, pose_to_row(self.T_camera_tooltip[i])))
        p, y, j = model_to_dvrk(*self.q[i])
        d.update(wrist_pitch=p, wrist_yaw=y, jaw=j, jaw_1=self.q[i, 1], jaw_2=self.q[i, 2])
        d.update(zip(SHAFT_COLS, pose_to_row(self.T_camera_shaft[i])))
        for k, v in self.extras.items():
            d[k] = v[i]
        return d

    def write_csv(self, path: str | os.PathLike) -> None:
        """Atomic write (temp file + rename): never leaves a half-written table."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with TableWriter(tmp, extra_columns=list(self.extras)) as w:
            for i in range(len(self)):
                w.write_row(self.row(i))
        os.replace(tmp, path)


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "nan" if not math.isfinite(v) else repr(float(v))
    return str(v)


class TableWriter:
    """Append rows to a kinematics CSV, flushing each; reopening in append mode resumes a run."""

    def __init__(self, path, extra_columns=(), append: bool = False):
        self.path = Path(path)
        self.columns = CORE_COLS + [c for c in extra_columns if c not in CORE_COLS]
        exists = append and self.path.is_file() and self.path.stat().st_size > 0
        if exists:
            header = self.path.read_text().splitlines()[0].split(",")
            if header != self.columns:
                raise TableError(f"{self.path}: existing table has other columns; cannot resume into it")
        self._f = open(self.path, "a" if exists else "w", newline="")
        self._w = csv.writer(self._f)
        if not exists:
            self._w.writerow(self.columns)
            self._f.flush()

    def write_row(self, row: dict) -> None:
        self._w.writerow([_fmt(row.get(c, "")) for c in self.columns])
        self._f.flush()

    def close(self):
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


def truncate_incomplete(path) -> int:
    """Drop a trailing partial line (an interrupted write); return the number of complete data rows."""
    path = Path(path)
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
        path.write_bytes(data)
    return max(0, data.count(b"\n") - 1)


def read_csv(path: str | os.PathLike) -> KinematicsTable:
    path = Path(path)
    if not path.is_file():
        raise TableError(f"{path}: file not found")
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise TableError(f"{path}: unreadable ({e})") from None
    if not rows:
        raise TableError(f"{path}: empty file (expected a header row: {','.join(CORE_COLS[:4])},...)")
    header = [h.strip() for h in rows[0]]
    need = ["frame", *POSE_COLS, "jaw_1", "jaw_2", "wrist_pitch"]
    missing = [c for c in need if c not in header]
    if missing:
        raise TableError(f"{path}: missing columns {', '.join(missing)} (not a surgipose kinematics table)")
    idx = {h: i for i, h in enumerate(header)}
    n = len(rows) - 1
    num = {}
    numeric = [c for c in header if c in CORE_COLS or c not in ("status",)]
    for c in header:
        col = []
        for r_i, r in enumerate(rows[1:], start=2):
            if len(r) != len(header):
                raise TableError(f"{path}: line {r_i} has {len(r)} fields, header has {len(header)}")
            col.append(r[idx[c]])
        if c in numeric:
            try:
                num[c] = np.array([float(x) if x not in ("",) else np.nan for x in col])
            except ValueError:
                if c in CORE_COLS:
                    r_i, bad = next((i, x) for i, x in enumerate(col, start=2) if x != "" and not _isfloat(x))
                    raise TableError(f"{path}: line {r_i}: column '{c}' has a non-numeric value '{bad}'") from None
                num[c] = np.array(col, dtype=object)
        else:
            num[c] = np.array(col, dtype=object)
    frame = num["frame"]
    if np.isnan(frame).any():
        raise TableError(f"{path}: column 'frame' has empty values")
    if n and not np.all(np.isfinite(frame) & (frame == np.round(frame))):
        bad = next(x for x in frame if not (np.isfinite(x) and x == round(x)))
        raise TableError(f"{path}: column 'frame' has a non-integer value {bad!r}")
    for cols in (POSE_COLS, SHAFT_COLS):
        if all(c in num for c in cols) and n:
            qn = np.linalg.norm(np.stack([num[c] for c in cols[3:]], 1), axis=1)
            bad = np.flatnonzero(~(qn > 1e-6) & np.isfinite(qn))
            if len(bad):
                raise TableError(f"{path}: line {bad[0] + 2}: quaternion {','.join(cols[3:])} has zero length")
    T_ct = np.stack([row_to_pose(v) if np.isfinite(v).all() else np.full((4, 4), np.nan)
                     for v in np.stack([num[c] for c in POSE_COLS], 1)]) if n else np.zeros((0, 4, 4))
    if all(c in num for c in SHAFT_COLS) and n:
        T_cs = np.stack([row_to_pose(v) if np.isfinite(v).all() else np.full((4, 4), np.nan)
                         for v in np.stack([num[c] for c in SHAFT_COLS], 1)])
    else:
        T_cs = np.full((n, 4, 4), np.nan)
    q = np.stack([num["wrist_pitch"], num["jaw_1"], num["jaw_2"]], 1) if n else np.zeros((0, 3))
    extras = {c: num[c] for c in header if c not in CORE_COLS}
    t = num.get("time_s", np.full(n, np.nan))
    return KinematicsTable(frame.astype(int), t, T_cs, q, T_ct, extras, source=str(path))


def _isfloat(x) -> bool:
    try:
        float(x)
        return True
    except ValueError:
        return False
