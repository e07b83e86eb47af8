"""Compare an estimated kinematics table with ground truth: SurgiPose / SurgRIPE-style metrics.

Both inputs are kinematics tables (:mod:`surgipose.table`); frames are matched by the ``frame`` column.
Every ground-truth frame (with a valid ground-truth row) is one evaluated frame.  An evaluated frame whose
estimate is *missing* (no row with that frame index) or *invalid* (NaN pose / joints, or status ``lost`` /
``no_mask``) is a **failure**: it is counted (``n_missing``, ``n_invalid``, ``failed_fraction``) and it
counts as *not* within the thresholds and *not* an ADD pass.  Distance and angle statistics are computed
over the valid frames only; ``n_valid`` says how many.

Metrics (all errors are estimate - truth; positions in the OpenCV camera frame):

* tool-tip position (origin of ``T_camera_tooltip``): ADE (mean Euclidean error), FDE (error at the last
  valid frame, ``fde_frame``), median, 95th percentile, RMSE and maximum; per-axis signed error x, y, z:
  mean and standard deviation (population, ddof = 0) as in the SurgiPose paper, plus the mean absolute error;
* rotation: geodesic angle between the tool-tip frames; angle between the shaft directions (+z of
  ``T_camera_shaft``);
* joints: wrist pitch, wrist yaw and jaw (dVRK values) absolute error, mean (MAE) and median;
* ``within_5mm_5deg_fraction``: evaluated frames with tip error <= 5 mm and tool-tip rotation error <= 5 deg;
  ``twin_5mm_5deg_fraction``: frames that are not, but are that close to the truth's roll twin
  (:func:`surgipose.joints.roll_twin`: rolled 180 deg about the shaft, pitch and yaw negated -- the
  same silhouette for a near-symmetric tool), i.e. the failures a silhouette cannot decide;
* ADD (SurgRIPE): mean distance between the tool-model surface points (:func:`add_model_points`: surface
  samples of :meth:`ToolModel.model_points`, the shaft cut to its distal 10 mm so that the arbitrary
  length of a shaft mesh does not dominate) placed by the full articulated FK from ``T_camera_shaft`` and
  the joints of estimate and truth; a frame passes when ADD < 10 % of the tool diameter
  (``2 * model.shaft_radius``);
* 2-D reprojection error of the tool tip in pixels (only with a camera; lens distortion applied);
* trajectory shape: both trajectories expressed relative to their own pose at the first valid evaluated
  frame (``T_0^-1 T_t``), then ADE / FDE of those relative tool-tip positions (insensitive to a constant
  offset of the whole trajectory).

Units are part of every key (``_mm``, ``_deg``, ``_px``, ``_fraction``).  When the tables lack
``T_camera_shaft`` it is derived from the tool tip and the joints with the model's FK.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .errors import SurgiposeError
from .geometry import np_invert, rotation_angle
from .joints import DVRK_NAMES, roll_twin
from .table import KinematicsTable

WITHIN_MM = 5.0
WITHIN_DEG = 5.0
ADD_DIAMETER_FRACTION = 0.10
ADD_POINTS = 500
ADD_SHAFT_LENGTH = 0.010     # m of shaft behind the wrist-pitch axis that ADD samples (~ the 2024 dVRK shaft stub)
AXES = ("x", "y", "z")


class EvaluationError(SurgiposeError):
    """Tables that cannot be compared (message names the file and the problem)."""


# ----------------------------------------------------------------------------- per-frame errors


def _unique_frames(t: KinematicsTable, what: str) -> dict[int, int]:
    idx: dict[int, int] = {}
    for i, f in enumerate(t.frame.tolist()):
        if f in idx:
            raise EvaluationError(f"{t.source or what}: frame {f} appears more than once")
        idx[f] = i
    return idx


def _shaft_poses(t: KinematicsTable, model) -> np.ndarray:
    """T_camera_shaft per row; derived from the tool tip and the joints (FK) where the table lacks it."""
    T = np.array(t.T_camera_shaft, dtype=float, copy=True)
    miss = ~np.isfinite(T[:, :3, :4]).all((1, 2))
    can = miss & np.isfinite(t.T_camera_tooltip[:, :3, :4]).all((1, 2)) & np.isfinite(t.q).all(1)
    if can.any():
        T_st = model.fk_numpy(t.q[can])["tooltip"].reshape(-1, 4, 4)
        T[can] = t.T_camera_tooltip[can] @ np_invert(T_st)
    return T


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between direction vectors (...,3); exact 0 for identical inputs."""
    c = np.einsum("...i,...i->...", a, b)
    s = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.arctan2(s, c)


def add_model_points(model, n: int = ADD_POINTS, shaft_length: float = ADD_SHAFT_LENGTH, seed: int = 0) -> dict:
    """About ``n`` area-uniform surface points per geometry link (link frame) for ADD; shaft-part points
    farther than ``shaft_length`` behind the wrist-pitch axis are dropped.  Deterministic."""
    T0 = model.fk_numpy(np.zeros(3))
    n_req = 4 * n
    while True:
        kept = {}
        for ln, p in model.model_points(n_req, seed=seed).items():
            if model.link_parts[ln] == "shaft":
                z = p @ T0[ln][2, :3] + T0[ln][2, 3]
                p = p[z >= -shaft_length]
            if len(p):
                kept[ln] = p
        total = sum(len(p) for p in kept.values())
        if total >= n or n_req >= 1024 * n:
            break
        n_req *= 4
    rng = np.random.default_rng(seed)
    keep = rng.permutation(total)[: min(n, total)]
    mask = np.zeros(total, bool)
    mask[keep] = True
    out, i = {}, 0
    for ln, p in kept.items():
        m = mask[i:i + len(p)]
        i += len(p)
        if m.any():
            out[ln] = p[m]
    return out


def _model_points_camera(model, pts: dict, T_cs: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, P, 3) camera-frame model points for N states (full articulated FK)."""
    T = model.fk_numpy(q)
    out = []
    for ln, p in pts.items():
        T_cl = T_cs @ T[ln].reshape(-1, 4, 4)                          # (N, 4, 4)
        out.append(np.einsum("nij,pj->npi", T_cl[:, :3, :3], p) + T_cl[:, None, :3, 3])
    return np.concatenate(out, axis=1)


def per_frame_errors(pred: KinematicsTable, gt: KinematicsTable, model=None, camera=None,
                     add_points: int = ADD_POINTS) -> dict:
    """Errors for every evaluated ground-truth frame (arrays aligned with ``frame``; NaN where not valid).

    Keys: ``frame``, ``time_s``, ``state`` ("valid" / "missing" / "invalid"), ``valid``, ``pos_err_mm``,
    ``axis_err_mm`` (N,3), ``rot_err_deg``, ``shaft_err_deg``, ``joint_err_deg`` (N,3: pitch, yaw, jaw),
    ``add_mm``, ``reproj_px``, ``shape_err_mm``, ``shape_rot_err_deg``, ``p_pred_mm``, ``p_gt_mm``,
    ``dvrk_pred_deg``, ``dvrk_gt_deg`` and scalars ``shape_reference_frame``, ``add_threshold_mm``,
    ``n_gt_rows``, ``gt_invalid_frames``, ``extra_pred_frames``."""
    if model is None:
        from .tool import builtin_lnd

        model = builtin_lnd()
    gi = _unique_frames(gt, "ground truth")
    pi = _unique_frames(pred, "estimate")
    gt_ok = gt.valid
    g_rows = np.array([i for f, i in sorted(gi.items()) if gt_ok[i]], dtype=int)
    gt_invalid = sorted(int(gt.frame[i]) for i in range(len(gt)) if not gt_ok[i])
    frames = gt.frame[g_rows] if len(g_rows) else np.zeros(0, dtype=int)
    n = len(frames)
    p_rows = np.array([pi.get(int(f), -1) for f in frames], dtype=int)
    present = p_rows >= 0
    pred_ok = pred.valid
    valid = np.array([r >= 0 and bool(pred_ok[r]) for r in p_rows], dtype=bool)
    state = np.where(valid, "valid", np.where(present, "invalid", "missing")).astype(object)
    extra = sorted(set(pi) - set(gi))

    nanv = lambda *s: np.full((n,) + s, np.nan)
    out = {
        "frame": frames.astype(int), "time_s": gt.time_s[g_rows] if n else np.zeros(0), "state": state,
        "valid": valid, "pos_err_mm": nanv(), "axis_err_mm": nanv(3), "rot_err_deg": nanv(),
        "shaft_err_deg": nanv(), "twin_pos_err_mm": nanv(), "twin_rot_err_deg": nanv(), "joint_err_deg": nanv(3), "add_mm": nanv(), "reproj_px": nanv(),
        "shape_err_mm": nanv(), "shape_rot_err_deg": nanv(), "p_pred_mm": nanv(3),
        "p_gt_mm": gt.T_camera_tooltip[g_rows, :3, 3] * 1e3 if n else nanv(3),
        "dvrk_pred_deg": nanv(3), "dvrk_gt_deg": np.degrees(gt.dvrk[g_rows]) if n else nanv(3),
        "shape_reference_frame": None, "add_threshold_mm": ADD_DIAMETER_FRACTION * 2 * model.shaft_radius * 1e3,
        "n_gt_rows": len(gt), "gt_invalid_frames": gt_invalid, "extra_pred_frames": [int(f) for f in extra],
        "tool": model.name,
    }
    v = np.flatnonzero(valid)
    if len(v) == 0:
        return out
    g, p = g_rows[v], p_rows[v]
    Tg, Tp = gt.T_camera_tooltip[g], pred.T_camera_tooltip[p]
    d = (Tp[:, :3, 3] - Tg[:, :3, 3]) * 1e3
    out["p_pred_mm"][v] = Tp[:, :3, 3] * 1e3
    out["axis_err_mm"][v] = d
    out["pos_err_mm"][v] = np.linalg.norm(d, axis=1)
    out["rot_err_deg"][v] = np.degrees(rotation_angle(Tg[:, :3, :3], Tp[:, :3, :3]))
    out["dvrk_pred_deg"][v] = np.degrees(pred.dvrk[p])
    out["joint_err_deg"][v] = out["dvrk_pred_deg"][v] - out["dvrk_gt_deg"][v]

    Sg, Sp = _shaft_poses(gt, model)[g], _shaft_poses(pred, model)[p]
    out["shaft_err_deg"][v] = np.degrees(_angle_between(Sp[:, :3, 2], Sg[:, :3, 2]))
    ok_s = np.isfinite(Sg[:, :3, :4]).all((1, 2)) & np.isfinite(Sp[:, :3, :4]).all((1, 2))
    if ok_s.any():
        Sw, qw = roll_twin(Sg[ok_s], gt.q[g][ok_s])
        Tw = Sw @ model.fk_numpy(qw)["tooltip"].reshape(-1, 4, 4)
        out["twin_pos_err_mm"][v[ok_s]] = np.linalg.norm(Tp[ok_s, :3, 3] - Tw[:, :3, 3], axis=1) * 1e3
        out["twin_rot_err_deg"][v[ok_s]] = np.degrees(rotation_angle(Tw[:, :3, :3], Tp[ok_s, :3, :3]))
        pts = add_model_points(model, add_points)
        Pg = _model_points_camera(model, pts, Sg[ok_s], gt.q[g][ok_s])
        Pp = _model_points_camera(model, pts, Sp[ok_s], pred.q[p][ok_s])
        out["add_mm"][v[ok_s]] = np.linalg.norm(Pp - Pg, axis=2).mean(1) * 1e3

    if camera is not None:
        ug, up = camera.project(Tg[:, :3, 3]), camera.project(Tp[:, :3, 3])
        out["reproj_px"][v] = np.linalg.norm(up - ug, axis=1)        # NaN where a tip is behind the camera

    # trajectory shape: relative to each trajectory's own pose at the first valid evaluated frame
    Rg, Rp = np_invert(Tg[0]) @ Tg, np_invert(Tp[0]) @ Tp
    out["shape_err_mm"][v] = np.linalg.norm((Rp[:, :3, 3] - Rg[:, :3, 3]) * 1e3, axis=1)
    out["shape_rot_err_deg"][v] = np.degrees(rotation_angle(Rg[:, :3, :3], Rp[:, :3, :3]))
    out["shape_reference_frame"] = int(frames[v[0]])
    return out


# ----------------------------------------------------------------------------- summary


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _stats(x: np.ndarray, prefix: str, unit: str, which=("mean", "median", "p95", "max")) -> dict:
    x = x[np.isfinite(x)]
    out = {}
    for w in which:
        key = f"{prefix}_{w}_{unit}"
        if len(x) == 0:
            out[key] = None
        elif w == "mean":
            out[key] = _f(x.mean())
        elif w == "median":
            out[key] = _f(np.median(x))
        elif w == "p95":
            out[key] = _f(np.percentile(x, 95))
        elif w == "max":
            out[key] = _f(x.max())
        elif w == "rmse":
            out[key] = _f(np.sqrt(np.mean(x ** 2)))
    return out


def within_frames(pf: dict, twin: bool = False) -> np.ndarray:
    """Per frame of :func:`per_frame_errors`' ``pf``: a valid estimate within ``WITHIN_MM`` of the tool tip
    and ``WITHIN_DEG`` of the tool-tip frame (``twin``: of the truth's 180-degree roll twin instead)."""
    p, r = ("twin_pos_err_mm", "twin_rot_err_deg") if twin else ("pos_err_mm", "rot_err_deg")
    return (pf["valid"] & (np.nan_to_num(pf[p], nan=np.inf) <= WITHIN_MM)
            & (np.nan_to_num(pf[r], nan=np.inf) <= WITHIN_DEG))


def summarize(pf: dict) -> dict:
    """Aggregate :func:`per_frame_errors` into the metrics dictionary (JSON-ready, units in the keys)."""
    n = len(pf["frame"])
    valid = pf["valid"]
    nv = int(valid.sum())
    missing = [int(f) for f, s in zip(pf["frame"], pf["state"]) if s == "missing"]
    invalid = [int(f) for f, s in zip(pf["frame"], pf["state"]) if s == "invalid"]
    frac = lambda k: (k / n) if n else None
    r = {
        "tool": pf["tool"],
        "n_gt_rows": pf["n_gt_rows"], "n_gt_invalid": len(pf["gt_invalid_frames"]),
        "n_frames": n, "n_valid": nv,
        "n_missing": len(missing), "missing_fraction": frac(len(missing)),
        "n_invalid": len(invalid), "invalid_fraction": frac(len(invalid)),
        "n_failed": len(missing) + len(invalid), "failed_fraction": frac(len(missing) + len(invalid)),
        "n_extra_pred_frames": len(pf["extra_pred_frames"]),
    }
    e = pf["pos_err_mm"]
    last = np.flatnonzero(valid)
    r["ade_mm"] = _f(np.mean(e[valid])) if nv else None
    r["fde_mm"] = _f(e[last[-1]]) if nv else None
    r["fde_frame"] = int(pf["frame"][last[-1]]) if nv else None
    r.update(_stats(e, "position_error", "mm", ("median", "p95", "rmse", "max")))
    for k, ax in enumerate(AXES):
        a = pf["axis_err_mm"][valid, k]
        r[f"error_{ax}_mean_mm"] = _f(a.mean()) if nv else None
        r[f"error_{ax}_std_mm"] = _f(a.std()) if nv else None
        r[f"error_{ax}_mae_mm"] = _f(np.abs(a).mean()) if nv else None
    r.update(_stats(pf["rot_err_deg"], "rotation_error", "deg", ("mean", "median", "p95", "max")))
    r.update(_stats(pf["shaft_err_deg"], "shaft_direction_error", "deg", ("mean", "median", "p95", "max")))
    for k, name in enumerate(DVRK_NAMES):
        a = np.abs(pf["joint_err_deg"][valid, k])
        r[f"{name}_mae_deg"] = _f(a.mean()) if nv else None
        r[f"{name}_median_deg"] = _f(np.median(a)) if nv else None
        r[f"{name}_mean_signed_deg"] = _f(pf["joint_err_deg"][valid, k].mean()) if nv else None
    within = within_frames(pf)
    r["within_5mm_5deg_count"] = int(within.sum())
    r["within_5mm_5deg_fraction"] = frac(int(within.sum()))
    twin = ~within & within_frames(pf, twin=True)
    r["twin_5mm_5deg_count"] = int(twin.sum())
    r["twin_5mm_5deg_fraction"] = frac(int(twin.sum()))
    add = pf["add_mm"]
    r["add_threshold_mm"] = _f(pf["add_threshold_mm"])
    r["add_n"] = int(np.isfinite(add).sum())
    r.update(_stats(add, "add", "mm", ("mean", "median")))
    passed = np.nan_to_num(add, nan=np.inf) < pf["add_threshold_mm"]
    r["add_pass_count"] = int(passed.sum())
    r["add_pass_rate"] = frac(int(passed.sum()))
    rp = pf["reproj_px"]
    r["reprojection_n"] = int(np.isfinite(rp).sum())
    r.update(_stats(rp, "reprojection_error", "px", ("mean", "median", "p95")))
    s = pf["shape_err_mm"]
    r["shape_reference_frame"] = pf["shape_reference_frame"]
    r["shape_ade_mm"] = _f(np.mean(s[valid])) if nv else None
    r["shape_fde_mm"] = _f(s[last[-1]]) if nv else None
    r.update(_stats(pf["shape_rot_err_deg"], "shape_rotation_error", "deg", ("mean",)))
    r["thresholds"] = {"within_mm": WITHIN_MM, "within_deg": WITHIN_DEG,
                       "add_fraction_of_tool_diameter": ADD_DIAMETER_FRACTION}
    r["missing_frames"] = missing
    r["invalid_frames"] = invalid
    r["gt_invalid_frames"] = list(pf["gt_invalid_frames"])
    r["extra_pred_frames"] = list(pf["extra_pred_frames"])
    return r


def evaluate(pred: KinematicsTable, gt: KinematicsTable, model=None, camera=None) -> dict:
    """Metrics of estimate ``pred`` against ground truth ``gt`` (see the module docstring).

    ``model``: the :class:`~surgipose.tool.ToolModel` for ADD (and to derive missing shaft poses);
    ``None`` = the built-in LND.  ``camera``: a :class:`~surgipose.camera.Camera` for the 2-D
    reprojection error (skipped when ``None``)."""
    r = summarize(per_frame_errors(pred, gt, model, camera))
    r["pred"], r["gt"] = pred.source, gt.source
    r["camera"] = camera.name if camera is not None else None
    return r


# ----------------------------------------------------------------------------- report, files, plots


def _fmt(x, nd=3, sign=False):
    if x is None:
        return "n/a"
    return f"{x:+.{nd}f}" if sign else f"{x:.{nd}f}"


def _pct(x):
    return "n/a" if x is None else f"{100 * x:.1f} %"


def format_report(r: dict) -> str:
    """Human-readable table of :func:`evaluate`'s result."""
    L = []
    add = lambda k, v: L.append(f"  {k:<50} {v}")
    L.append(f"estimate  {r.get('pred') or '-'}")
    L.append(f"truth     {r.get('gt') or '-'}   (tool model {r['tool']})")
    add("frames evaluated (valid GT rows)", f"{r['n_frames']}  (GT rows {r['n_gt_rows']}, "
        f"{r['n_gt_invalid']} without ground truth; {r['n_extra_pred_frames']} estimate rows not in GT)")
    add("valid estimates (distance metrics use these)", f"{r['n_valid']}")
    add("failed: missing / invalid or lost", f"{r['n_missing']} / {r['n_invalid']}  "
        f"({_pct(r['failed_fraction'])} of frames)")
    add("tool-tip ADE / FDE (mm)", f"{_fmt(r['ade_mm'])} / {_fmt(r['fde_mm'])}"
        + (f"  (FDE at frame {r['fde_frame']})" if r["fde_frame"] is not None else ""))
    add("position error median / p95 / max (mm)", f"{_fmt(r['position_error_median_mm'])} / "
        f"{_fmt(r['position_error_p95_mm'])} / {_fmt(r['position_error_max_mm'])}")
    add("per-axis error mean x y z (mm, est - GT)", "  ".join(_fmt(r[f"error_{a}_mean_mm"], sign=True) for a in AXES))
    add("per-axis error std  x y z (mm)", "  ".join(_fmt(r[f"error_{a}_std_mm"]) for a in AXES))
    add("tool-tip rotation error mean / median (deg)", f"{_fmt(r['rotation_error_mean_deg'])} / "
        f"{_fmt(r['rotation_error_median_deg'])}")
    add("shaft direction error mean / median (deg)", f"{_fmt(r['shaft_direction_error_mean_deg'])} / "
        f"{_fmt(r['shaft_direction_error_median_deg'])}")
    for name in DVRK_NAMES:
        add(f"{name} error MAE / median (deg)", f"{_fmt(r[f'{name}_mae_deg'])} / {_fmt(r[f'{name}_median_deg'])}")
    add(f"within {WITHIN_MM:g} mm and {WITHIN_DEG:g} deg", f"{_pct(r['within_5mm_5deg_fraction'])}  "
        f"({r['within_5mm_5deg_count']}/{r['n_frames']})")
    add("ADD mean / median (mm)", f"{_fmt(r['add_mean_mm'])} / {_fmt(r['add_median_mm'])}")
    add(f"ADD pass rate (< {_fmt(r['add_threshold_mm'])} mm = 10 % diameter)",
        f"{_pct(r['add_pass_rate'])}  ({r['add_pass_count']}/{r['n_frames']})")
    if r.get("camera") is not None:
        add("tip reprojection error mean / median / p95 (px)", f"{_fmt(r['reprojection_error_mean_px'], 2)} / "
            f"{_fmt(r['reprojection_error_median_px'], 2)} / {_fmt(r['reprojection_error_p95_px'], 2)}"
            f"  (n = {r['reprojection_n']})")
    add("trajectory shape ADE / FDE (mm, rel. to first)", f"{_fmt(r['shape_ade_mm'])} / {_fmt(r['shape_fde_mm'])}"
        + (f"  (reference frame {r['shape_reference_frame']})" if r["shape_reference_frame"] is not None else ""))
    return "\n".join(L)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def write_json(r: dict, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(r), indent=2, allow_nan=False) + "\n")
    return path


def write_per_frame_csv(pf: dict, path) -> Path:
    import csv

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = ["frame", "state", "pos_err_mm", "err_x_mm", "err_y_mm", "err_z_mm", "rot_err_deg", "shaft_err_deg",
            "wrist_pitch_err_deg", "wrist_yaw_err_deg", "jaw_err_deg", "add_mm", "reproj_px", "shape_err_mm"]
    g = lambda a: "" if not np.isfinite(a) else repr(float(a))
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(len(pf["frame"])):
            w.writerow([int(pf["frame"][i]), pf["state"][i], g(pf["pos_err_mm"][i]), *map(g, pf["axis_err_mm"][i]),
                        g(pf["rot_err_deg"][i]), g(pf["shaft_err_deg"][i]), *map(g, pf["joint_err_deg"][i]),
                        g(pf["add_mm"][i]), g(pf["reproj_px"][i]), g(pf["shape_err_mm"][i])])
    return path


def write_plots(pf: dict, out_dir) -> list[Path]:
    """PNG plots: 3-D tip trajectory estimate vs truth, per-axis error over time, joints over time."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = pf["time_s"]
    use_t = len(t) > 0 and np.isfinite(t).all()
    x = t if use_t else pf["frame"]
    xlabel = "time (s)" if use_t else "frame"
    fail = ~pf["valid"]
    paths = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    g, p = pf["p_gt_mm"], pf["p_pred_mm"]
    ax.plot(g[:, 0], g[:, 1], g[:, 2], "k-", lw=1.5, label="ground truth")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], "-", color="tab:red", lw=1.0, label="estimate")
    if fail.any():
        ax.scatter(g[fail, 0], g[fail, 1], g[fail, 2], marker="x", color="tab:orange", label="failed frames")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title("tool-tip trajectory (camera frame)")
    ax.legend(loc="upper left")
    paths.append(out / "trajectory_3d.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for k, a in enumerate(AXES):
        axs[k].plot(x, pf["axis_err_mm"][:, k], color=("tab:red", "tab:green", "tab:blue")[k])
        axs[k].axhline(0, color="0.6", lw=0.8)
        axs[k].set_ylabel(f"{a} error (mm)")
    axs[3].plot(x, pf["pos_err_mm"], color="k")
    axs[3].axhline(WITHIN_MM, color="tab:orange", ls="--", lw=0.8, label=f"{WITHIN_MM:g} mm")
    axs[3].set_ylabel("|error| (mm)")
    for a in axs:
        for xf in np.asarray(x)[fail]:
            a.axvline(xf, color="tab:orange", alpha=0.25, lw=1)
    axs[3].set_xlabel(xlabel)
    axs[0].set_title("tool-tip position error, estimate - truth (camera frame); orange = failed frames")
    fig.tight_layout()
    paths.append(out / "axis_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for k, name in enumerate(DVRK_NAMES):
        axs[k].plot(x, pf["dvrk_gt_deg"][:, k], "k-", lw=1.5, label="ground truth")
        axs[k].plot(x, pf["dvrk_pred_deg"][:, k], "-", color="tab:red", lw=1.0, label="estimate")
        axs[k].set_ylabel(f"{name} (deg)")
    axs[0].legend(loc="best")
    axs[2].set_xlabel(xlabel)
    axs[0].set_title("joints (dVRK values)")
    fig.tight_layout()
    paths.append(out / "joints.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
