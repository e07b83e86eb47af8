"""Why the failing frames of a tracked synthetic video fail: what the silhouette can tell, and what a
better search could fix.  Run (a video made by `surgipose synth video`, tracked by `surgipose track`):
    MUJOCO_GL=egl .venv/bin/python bench/bench_failures.py VIDEO_DIR OUT/kinematics.csv [--masks masks_noisy] [--tool URDF]

Every frame that is not within 5 mm / 5 deg of the truth is fitted to convergence (the exact mesh, 15
Levenberg-Marquardt iterations, no priors) on its mask, as the tracker prepares it, twice: from the truth
and from the estimate.  Their costs c_truth and c_est classify it:

* ``unobservable``: c_est <= c_truth, the estimate's basin explains the mask as well as the truth's
  (a jaw hidden behind the wrist, a noisy mask that lost a thin jaw): no search on this frame can fix it;
* ``near tie``: the truth's basin is under 10 % better (a noisy mask's near tie);
* ``search 10-30 %`` and ``search >= 30 %``: the truth's basin fits clearly better: the tracker missed it;
* ``no estimate``: the row is lost or has no usable mask.

Prints the counts and each class's median tip / rotation error and median reported yaw_sd / jaw_sd
(where the table has them)."""
import argparse
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from surgipose.camera_io import load_camera
from surgipose.crop import make_views
from surgipose.evaluate import WITHIN_DEG, WITHIN_MM, per_frame_errors, within_frames
from surgipose.masks import MaskSource
from surgipose.render.mesh import MeshRenderer
from surgipose.table import read_csv
from surgipose.tool import load_tool
from surgipose.track import TrackConfig, _converged, usable_mask

CLASSES = ("unobservable", "near tie", "search 10-30 %", "search >= 30 %", "no estimate")


def classify(ratio: float) -> str:
    """c_est / c_truth of a failing frame's two converged fits -> its class."""
    if not np.isfinite(ratio):
        return "no estimate"
    return ("unobservable" if ratio <= 1.0 else "near tie" if ratio < 1.1 else
            "search 10-30 %" if ratio < 1.3 else "search >= 30 %")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("video_dir", help="a `surgipose synth video` folder (gt.csv, camera.yaml, mask folders)")
    ap.add_argument("estimate", help="the tracker's kinematics.csv")
    ap.add_argument("--masks", default="masks_noisy", help="mask folder inside video_dir that was tracked")
    ap.add_argument("--tool", default="builtin")
    a = ap.parse_args()
    torch.set_num_threads(1)
    vd = Path(a.video_dir)
    model = load_tool(a.tool)
    fine = MeshRenderer(model)
    cam = load_camera(vd / "camera.yaml")
    gt, est = read_csv(vd / "gt.csv"), read_csv(a.estimate)
    ms = MaskSource(vd / a.masks)
    cfg = TrackConfig()
    lm = replace(cfg.exact_lm, max_iters=15, tol=1e-4, w_prior_rot=0.0, w_prior_q=0.0)
    pf = per_frame_errors(est, gt, model=model)
    row = {int(f): k for k, f in enumerate(est.frame)}
    gt_row = {int(f): k for k, f in enumerate(gt.frame)}
    has_sd = "yaw_sd" in est.extras
    within = within_frames(pf)
    out = {c: [] for c in CLASSES}
    n = 0
    for k, f in enumerate(pf["frame"]):
        f = int(f)
        n += 1
        if within[k]:
            continue
        m = usable_mask(ms[f], cfg)
        j = row.get(f)
        ratio = np.nan
        if m is not None and j is not None and pf["valid"][k]:
            views = make_views(cam, m, None, cfg.crop_size, cfg.full_size)
            c_truth = _converged(fine, model, views, (gt.T_camera_shaft[gt_row[f]], gt.q[gt_row[f]]), lm)[0]
            c_est = _converged(fine, model, views, (est.T_camera_shaft[j], est.q[j]), lm)[0]
            ratio = c_est / c_truth
        sd = ((np.degrees(float(est.extras["yaw_sd"][j])), np.degrees(float(est.extras["jaw_sd"][j])))
              if has_sd and j is not None else (np.nan, np.nan))
        out[classify(ratio)].append((f, pf["pos_err_mm"][k], pf["rot_err_deg"][k], *sd))
    failing = sum(len(v) for v in out.values())
    print(f"{vd.name} ({a.masks}): {n} frames, {failing} not within {WITHIN_MM:g} mm / {WITHIN_DEG:g} deg")
    print(f"{'class':>16} {'frames':>7} {'share':>6} {'tip_mm':>7} {'rot_deg':>8} {'yaw_sd':>7} {'jaw_sd':>7}  frames")
    for c in CLASSES:
        v = np.array([x[1:] for x in out[c]], dtype=float).reshape(-1, 4)
        med = [f"{np.nanmedian(v[:, i]):.1f}" if len(v) and np.isfinite(v[:, i]).any() else "-" for i in range(4)]
        frames = ",".join(str(x[0]) for x in out[c][:12]) + (" ..." if len(out[c]) > 12 else "")
        print(f"{c:>16} {len(v):>7d} {len(v) / max(failing, 1):>6.2f} {med[0]:>7} {med[1]:>8} {med[2]:>7} {med[3]:>7}  {frames}")


if __name__ == "__main__":
    main()
