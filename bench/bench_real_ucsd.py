"""Real dVRK frames (../shared/bench-data/ucsd-bbox-dvrk-calibration, 'easy' level, 10 frames):
single-image estimate (coarse + refinement) on each frame, then

* silhouette IoU with the real mask (full image),
* wrist pitch / yaw / jaw against the encoder readings, and whether the 180-degree roll twin of the
  estimate (the same silhouette but for small asymmetries, see README "What a silhouette cannot tell";
  pitch and yaw mirrored) is nearer to them; the medians are also given up to that twin,
* the tracker's colour cue for the roll twin (:func:`surgipose.track.twin_colour_error`, on the
  frame's colour): the estimate and its twin, each refined, and which of the two the colour favours,
  against which is nearer the encoders,
* distance to the peer's estimate (optimized_ctr: frame-4 origin in mm, shaft axis in degrees),
* consistency spread: camera and robot base did not move, so T_camera_shaft . inv(T_base_shaft(q1..q4))
  should be the same for all 10; each frame's shaft pose is predicted from every other frame's
  camera-to-base transform (median / max position and shaft-axis differences), for our estimates and
  for the peer's (the README reports 4.4 mm / 2.1 deg for the peer).

Writes an overlay image (real mask red, our silhouette green) to --out.  Data is never copied.
Run: MUJOCO_GL=egl .venv/bin/python bench/bench_real_ucsd.py [--tool URDF] [--out /tmp/ucsd]
"""
import argparse
import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch

from surgipose.camera import Camera
from surgipose.coarse import CoarseConfig, coarse_estimate
from surgipose.crop import make_views
from surgipose.environment import versions_line
from surgipose.geometry import rotvec_to_matrix
from surgipose.joints import q_model_to_dvrk, roll_twin
from surgipose.refine import LMConfig, refine_lm
from surgipose.render.fit import get_primitives
from surgipose.render.mesh import MeshRenderer
from surgipose.render.primitives import PrimitiveRenderer
from surgipose.tool import load_tool
from surgipose.track import twin_colour_error, twin_colour_renderer

ROOT = Path(__file__).resolve().parents[2] / "shared/bench-data/ucsd-bbox-dvrk-calibration"
K_B = np.array([[882.99611514, 0, 445.06146749], [0, 882.99611514, 190.24049547], [0, 0, 1]])


def dh_modified(alpha, A, theta, D):
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    Rx = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
    Tx = np.eye(4)
    Tx[0, 3] = A
    Rz = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    Tz = np.eye(4)
    Tz[2, 3] = D
    return Rx @ Tx @ Rz @ Tz


def base_T_4(q, dh):
    T = np.eye(4)
    for j in range(4):
        p = dh[j]
        if p["type"] == "revolute":
            T = T @ dh_modified(p["alpha"], p["A"], p["theta"] + q[j] + p["offset"], p["D"])
        else:
            T = T @ dh_modified(p["alpha"], p["A"], p["theta"], p["D"] + q[j] + p["offset"])
    return T


def spread(T_cam_4, T_base_4):
    """Predict frame i's shaft pose from frame j's camera-to-base transform, all pairs i != j."""
    pos, ang = [], []
    cTb = [Tc @ np.linalg.inv(Tb) for Tc, Tb in zip(T_cam_4, T_base_4)]
    for i in range(len(T_cam_4)):
        for j in range(len(T_cam_4)):
            if i == j:
                continue
            pred = cTb[j] @ T_base_4[i]
            pos.append(np.linalg.norm(pred[:3, 3] - T_cam_4[i][:3, 3]) * 1e3)
            ang.append(math.degrees(math.acos(np.clip(pred[:3, 2] @ T_cam_4[i][:3, 2], -1, 1))))
    return float(np.median(pos)), float(np.max(pos)), float(np.median(ang)), float(np.max(ang))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", default=str(ROOT.parents[1] / "tool_models/dvrk_lnd/main2026_tip006/lnd_006_ee.urdf"))
    ap.add_argument("--out", default="/tmp/surgipose_ucsd")
    ap.add_argument("--fine", default="mesh", choices=["mesh", "none"],
                    help="final refinement and silhouette through the exact meshes (default) or the round cones")
    ap.add_argument("--offset-prior", type=float, default=None,
                    help="the final refinement's mask-offset nuisance (LMConfig.offset_prior; default: off)")
    a = ap.parse_args()
    if not ROOT.is_dir():
        raise SystemExit(f"{ROOT}: not available")
    torch.set_num_threads(1)
    model = load_tool(a.tool)
    renderer = PrimitiveRenderer(model, get_primitives(model))
    fine = MeshRenderer(model) if a.fine == "mesh" else None
    final = fine or renderer
    dh = json.loads((ROOT / "LND.json").read_text())["DH_params"]
    cam = Camera(K_B, 640, 480)
    rows = list(csv.DictReader(open(ROOT / "derived/index_consistency_evaluation.csv")))
    rows = [r for r in rows if r["sequence"] == "easy"]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    ours, peers, bases, tiles = [], [], [], []
    print(f"tool {model.name}; intrinsics B; {len(rows)} real frames; final refinement: {a.fine}")
    print(f"software: {versions_line()}")
    lm = LMConfig(max_iters=10, offset_prior=a.offset_prior)     # the final refinement of each frame and its twin
    colour_ren = twin_colour_renderer(final, model)          # as the tracker draws the colour
    print(f"{'sample':>6} {'IoU':>6} {'pitch_err':>9} {'yaw_err':>8} {'jaw_err':>8} {'twin':>5} {'col_lr':>7} {'sil_lr':>7} {'peer_mm':>8} "
          f"{'peer_deg':>8} {'s':>5}")
    colour = []       # (log colour error ratio twin / estimate, the twin is nearer the encoders, decisive)
    stats = []
    for r in rows:
        rgb = cv2.imread(str(ROOT / r["rgb_file"]))[..., ::-1].copy()
        mask = cv2.imread(str(ROOT / r["mask_file"]), cv2.IMREAD_GRAYSCALE) > 127
        import time

        t0 = time.perf_counter()
        c = coarse_estimate(renderer, model, cam, mask, rgb, CoarseConfig(), fine=fine)
        Ks, obs, _ = make_views(cam, mask, rgb, 128, 96)
        res = refine_lm(final, model, Ks, obs, torch.tensor(c.T_camera_shaft), torch.tensor(c.q), lm)
        dt = time.perf_counter() - t0
        T = res.T_camera_shaft[0].numpy()
        q = res.q[0].numpy()
        with torch.no_grad():
            al = final.render(torch.tensor(T)[None], torch.tensor(q)[None], torch.tensor(K_B), (480, 640)).alpha[0].numpy()
        sil = al > 0.5
        iou = (sil & mask).sum() / max(1, (sil | mask).sum())
        d = q_model_to_dvrk(q)
        qj = [float(r[f"q{k}"]) for k in range(1, 7)]
        enc = np.array([qj[4], qj[5], float(r["jaw"])])
        err = np.degrees(d - enc)
        err_twin = np.degrees(q_model_to_dvrk(roll_twin(T, q)[1]) - enc)
        twin = float(np.abs(err_twin[:2]).sum()) < float(np.abs(err[:2]).sum())    # nearer in pitch + yaw
        # the colour cue the tracker weighs against the silhouette (the twin refined as the estimate was)
        rt = refine_lm(final, model, Ks, obs, *map(torch.tensor, roll_twin(T, q)), lm)
        ce = [twin_colour_error(colour_ren, model, cam, mask, rgb, S, qq)
              for S, qq in ((T, q), (rt.T_camera_shaft[0].numpy(), rt.q[0].numpy()))]
        lr = math.log(ce[1] / ce[0]) if min(ce) > 0 and np.isfinite(ce).all() else float("nan")
        sl = math.log(float(rt.loss[0]) / float(res.loss[0]))
        decisive = abs(float(np.abs(err_twin[:2]).sum()) - float(np.abs(err[:2]).sum())) > 10.0
        colour.append((lr, twin, decisive))
        Tp = np.eye(4)
        Tp[:3, :3] = rotvec_to_matrix([float(r["ctr_rx"]), float(r["ctr_ry"]), float(r["ctr_rz"])])
        Tp[:3, 3] = [float(r["ctr_tx_m"]), float(r["ctr_ty_m"]), float(r["ctr_tz_m"])]
        pm = np.linalg.norm(T[:3, 3] - Tp[:3, 3]) * 1e3
        pd = math.degrees(math.acos(np.clip(T[:3, 2] @ Tp[:3, 2], -1, 1)))
        print(f"{r['sample']:>6} {iou:>6.3f} {err[0]:>9.1f} {err[1]:>8.1f} {err[2]:>8.1f} {'yes' if twin else 'no':>5} "
              f"{lr:>+7.3f} {sl:>+7.3f} {pm:>8.1f} {pd:>8.1f} {dt:>5.1f}")
        stats.append((iou, *np.abs(err), pm, pd, *np.abs(err_twin if twin else err), twin))
        ours.append(T)
        peers.append(Tp)
        bases.append(base_T_4(qj, dh))
        ov = rgb.copy()
        for m, col in ((mask, (255, 0, 0)), (sil, (0, 255, 0))):
            cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(ov, cs, -1, col, 2)
        tiles.append(cv2.resize(ov, (320, 240)))
    s = np.array(stats)
    print(f"median: IoU {np.median(s[:, 0]):.3f}, |pitch| {np.median(s[:, 1]):.1f} deg, |yaw| {np.median(s[:, 2]):.1f} deg, "
          f"|jaw| {np.median(s[:, 3]):.1f} deg, to peer {np.median(s[:, 4]):.1f} mm / {np.median(s[:, 5]):.1f} deg")
    print(f"up to the roll twin ({int(s[:, 9].sum())} of {len(s)} nearer as the twin): |pitch| {np.median(s[:, 6]):.1f} deg, "
          f"|yaw| {np.median(s[:, 7]):.1f} deg, |jaw| {np.median(s[:, 8]):.1f} deg")
    dec = [(lr < 0) == tw for lr, tw, d in colour if d and np.isfinite(lr)]
    print(f"roll-twin colour cue (log error ratio twin / estimate, median {np.nanmedian([c[0] for c in colour]):+.3f}): "
          f"favours the state nearer the encoders on {sum(dec)} of {len(dec)} frames where pitch + yaw decide (> 10 deg apart)")
    so, sp = spread(ours, bases), spread(peers, bases)
    print(f"consistency spread (median / max): ours {so[0]:.1f} / {so[1]:.1f} mm, {so[2]:.1f} / {so[3]:.1f} deg; "
          f"peer {sp[0]:.1f} / {sp[1]:.1f} mm, {sp[2]:.1f} / {sp[3]:.1f} deg")
    grid = np.concatenate([np.concatenate(tiles[i:i + 5], 1) for i in range(0, len(tiles), 5)], 0)
    cv2.imwrite(str(out / "overlay_ucsd_easy.png"), grid[..., ::-1])
    print(f"overlay: {out / 'overlay_ucsd_easy.png'}")


if __name__ == "__main__":
    main()
