"""Tracking benchmark on the project's synthetic videos: ADE / FDE / depth bias / joint errors /
within 5 mm & 5 deg and fps per configuration.  Run:
    MUJOCO_GL=egl .venv/bin/python bench/bench_track.py [--frames 60] [--tool URDF] [--init coarse|gt] [--size WxH --fx F]
        [--save DIR] [--config FILE]
``--config``: tracker options over the defaults, as ``surgipose track --config`` (``surgipose config`` lists them).
``twin_5``: frames not within 5 mm / 5 deg of the truth but of its 180-degree roll twin (the same
silhouette; see :func:`surgipose.joints.roll_twin`).  ``--init gt`` starts the first frame from the ground truth (an oracle, to measure the tracker alone);
the default starts from the coarse estimator, as `surgipose track` does."""
import argparse
import copy
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from surgipose.camera import Camera
from surgipose.evaluate import evaluate, per_frame_errors, within_frames
from surgipose.masks import MaskSource
from surgipose.render.fit import get_primitives
from surgipose.render.primitives import PrimitiveRenderer
from surgipose.synth.scene import Lighting, Material
from surgipose.synth.video import render_video
from surgipose.table import read_csv
from surgipose.tool import load_tool
from surgipose.render.mesh import MeshRenderer
from surgipose.smooth import smooth_table
from surgipose.commands.track import option_changes, smoother, track_options
from surgipose.environment import versions_line
from surgipose.errors import SurgiposeError
from surgipose.track import TrackConfig, second_pass, track_frames, tracked_information
from surgipose.videoread import iter_frames


REPLAY = (Path(__file__).resolve().parents[2] / "shared/bench-data/jhu-kinematiccalibdvrk/derived"
          / "pitch_exp_traj_01_test_cropped__PSM2_measured_cp.csv")


# render_video's appearance options by name (bench --appearance)
APPEARANCES = {
    "default": dict,
    "other": lambda: dict(lighting=Lighting(position=(0.004, 0.003, 0.0), specular=1.0),
                          material=Material(specular=1.0, shininess=0.9), colors={"shaft": (0.08, 0.08, 0.08)}),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", default="builtin")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--trajectories", default="tissue_lift,needle_pickup,random,replay")
    ap.add_argument("--masks", default="masks,masks_noisy")
    ap.add_argument("--init", default="coarse", choices=["coarse", "gt"])
    ap.add_argument("--method", default="lm", choices=["lm", "adam", "paper"],
                    help="paper: the seed's configuration (3x3x36 coarse, SSIM+MSE Adam, <= 10 iterations per frame)")
    ap.add_argument("--config", type=Path, default=None, metavar="FILE",
                    help="tracker options over the defaults, as `surgipose track --config FILE` (the lm method's rows)")
    ap.add_argument("--two-pass", action="store_true",
                    help="also track each video backward and merge (TrackConfig.backward_pass, `surgipose track --two-pass`)")
    ap.add_argument("--joint-prior", type=float, default=None,
                    help="LM joint prior weight (TrackConfig default when omitted; 0 turns it off)")
    ap.add_argument("--smooth", type=int, default=None,
                    help="also report the smoothed trajectory (smooth.SmoothConfig, this window; default 5 or the "
                         "options file's smooth: window; 0: off)")
    ap.add_argument("--smooth-method", default=None, choices=["information", "median", "local"],
                    help="smoothing method (smooth.SmoothConfig.method): rows '+infN' (median then information-"
                         "weighted, surgipose track's default), '+medN' (running median) or '+smN' (local fit)")
    ap.add_argument("--fine", default="mesh", choices=["mesh", "none"],
                    help="renderer of the refinements: the exact mesh (default) or the search renderer's cones")
    ap.add_argument("--size", default="640x480", help="video size WxH (another camera: a check that nothing is tuned "
                    "to the default one)")
    ap.add_argument("--fx", type=float, default=900.0, help="focal length in pixels (fy = fx, principal point at the centre)")
    ap.add_argument("--save", type=Path, default=None,
                    help="keep each row's tables here: TRAJ_MASKS.csv (raw; with --two-pass the merge, and each pass's rows in "
                         "TRAJ_MASKS_forward.csv, TRAJ_MASKS_backward.csv), TRAJ_gt.csv and, with the information "
                         "smoother, TRAJ_MASKS_information.npz (H, cost), to re-smooth or inspect without re-tracking")
    ap.add_argument("--appearance", default="default", choices=sorted(APPEARANCES),
                    help="how the videos look (the masks are the same): default, or 'other': a black shaft, the light "
                         "5 mm off the lens, shinier metal (a check that the roll twin's colour cue is not tuned to "
                         "the renderer's own colours)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the synthetic videos (their motion noise, masks, "
                    "scene): other seeds are other videos of the same trajectories")
    a = ap.parse_args()
    if a.two_pass and a.method != "lm":        # the backward pass fits silhouettes with the LM (TrackConfig.check)
        ap.error(f"--two-pass needs --method lm (the backward pass fits the masks alone), not --method {a.method}")
    torch.set_num_threads(1)
    model = load_tool(a.tool)
    renderer = PrimitiveRenderer(model, get_primitives(model))
    fine = MeshRenderer(model) if a.fine == "mesh" else None
    w, h = (int(x) for x in a.size.lower().split("x"))
    cam = Camera.pinhole(w, h, a.fx, name="bench")
    hdr = ["trajectory", "masks", "ADE_mm", "FDE_mm", "z_mean_mm", "pitch_deg", "yaw_deg", "jaw_deg", "within_5", "twin_5", "reinit", "lost",
           "fps_total", "fps_median"]
    try:
        # the defaults, or a file's options over them (checked before any row), and the smoother as `surgipose
        # track` makes it (the file's smooth: section, --smooth / --smooth-method where given)
        base, smooth_file = track_options(a.config)
        smooth_cfg = smoother(smooth_file, a.smooth, a.smooth_method)
    except SurgiposeError as e:
        raise SystemExit(f"bench_track: error: {e}") from None
    if a.two_pass:
        base.backward_pass = True
    if a.config is not None:
        print(f"tracker options {a.config}: {json.dumps(option_changes(base, smooth_file))} over the defaults")
    print(f"tool {model.name}, {a.frames} frames {w}x{h} (fx {a.fx:g} px), seed {a.seed}, init={a.init}, per-frame method={a.method}, "
          f"fine={a.fine}")
    print(f"software: {versions_line()}")
    print(" ".join(f"{h:>12}" for h in hdr))
    pooled = {}          # masks -> per-frame (failing, roll twin, yaw_sd, jaw_sd) of the raw tables
    with tempfile.TemporaryDirectory() as tmp:
        for traj in a.trajectories.split(","):
            rep = None
            if traj == "replay":
                rep = REPLAY
                if not rep.is_file():
                    print(f"{traj:>12} skipped: {rep} not available")
                    continue
            paths = render_video(Path(tmp) / traj, model, cam, traj, n_frames=a.frames, seed=a.seed, replay_csv=rep,
                                 **APPEARANCES[a.appearance]())
            gt = read_csv(paths["gt"])
            for mk in a.masks.split(","):
                ms = MaskSource(Path(paths["video"]).parent / mk)
                out = Path(tmp) / f"{traj}_{mk}.csv"
                if a.method == "paper":
                    from surgipose.coarse import CoarseConfig
                    from surgipose.refine import RefineConfig

                    rc = RefineConfig.preset("paper")
                    rc.max_iters = 10
                    cfg = TrackConfig(method="adam", refine=rc, coarse=CoarseConfig(mode="paper"))
                else:
                    cfg = copy.deepcopy(base)
                    cfg.method = a.method
                    if a.joint_prior is not None:
                        cfg.lm.w_prior_q = a.joint_prior
                prev = None
                frames = list(iter_frames(paths["video"]))
                if a.init == "gt":
                    prev = (gt.T_camera_shaft[0], gt.q[0])
                t0 = time.perf_counter()
                # the smoother's information from the tracker, as `surgipose track` makes it
                smoothing = smooth_cfg is not None and smooth_cfg.window > 1
                made = {} if smoothing and smooth_cfg.method == "information" else None
                summ = track_frames(renderer, model, cam, frames, lambda i: ms[i], out, cfg, initial=prev,
                                    fine=fine, information=made)
                est = read_csv(out)
                if cfg.backward_pass and est.valid.any():
                    if a.save is not None:            # each pass's own rows beside the merge
                        a.save.mkdir(parents=True, exist_ok=True)
                        shutil.copyfile(out, a.save / f"{traj}_{mk}_forward.csv")
                    # the second pass, as `surgipose track --two-pass` runs it
                    est, sb, made = second_pass(renderer, model, cam, est, lambda i: ms[i],
                                                Path(tmp) / f"{traj}_{mk}_bw.csv", cfg, fine=fine, information=made)
                    summ["seconds_per_stage"]["information"] = (summ["seconds_per_stage"].get("information", 0.0)
                                                                + sb["seconds_per_stage"].get("information", 0.0))
                    est.write_csv(out)
                    if a.save is not None:
                        shutil.copyfile(Path(tmp) / f"{traj}_{mk}_bw.csv", a.save / f"{traj}_{mk}_backward.csv")
                dt = time.perf_counter() - t0 - summ["seconds_per_stage"].get("information", 0.0)
                sc = summ["status_counts"]
                ms_frame = summ["ms_per_frame_median"]
                runs, info = [(mk, est)], None
                if smoothing:
                    tag = {"local": "sm", "median": "med", "information": "inf"}[smooth_cfg.method]
                    info = (tracked_information(fine or renderer, est, cam, lambda i: ms[i], cfg, known=made)
                            if made is not None else None)
                    runs.append((f"{mk}+{tag}{smooth_cfg.window}", smooth_table(est, model, smooth_cfg, info)))
                if a.save is not None:
                    a.save.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(out, a.save / f"{traj}_{mk}.csv")
                    shutil.copyfile(paths["gt"], a.save / f"{traj}_gt.csv")
                    if info is not None:
                        np.savez(a.save / f"{traj}_{mk}_information.npz", H=info[0], cost=info[1])
                pooled.setdefault(mk, []).extend(_sd_frames(est, gt, model))
                for label, tab in runs:
                    r = evaluate(tab, gt, model=model)
                    row = [traj, label, r["ade_mm"], r["fde_mm"], r["error_z_mean_mm"], r["wrist_pitch_mae_deg"],
                           r["wrist_yaw_mae_deg"], r["jaw_mae_deg"], r["within_5mm_5deg_fraction"],
                           r["twin_5mm_5deg_fraction"], sc["reinitialised"], sc["lost"], len(frames) / dt, 1e3 / ms_frame]
                    print(" ".join(f"{v:>12.2f}" if isinstance(v, float) else f"{v!s:>12}" for v in row), flush=True)
    for mk, fr in pooled.items():
        _print_sd(mk, np.array(fr, dtype=float).reshape(-1, 4))


def _sd_frames(est, gt, model) -> list:
    """(failing, roll twin, yaw_sd deg, jaw_sd deg) of each valid frame of a raw table."""
    if "yaw_sd" not in est.extras:
        return []
    pf = per_frame_errors(est, gt, model=model)
    row = {int(f): k for k, f in enumerate(est.frame)}
    within, twins = within_frames(pf), within_frames(pf, twin=True)
    out = []
    for k, f in enumerate(pf["frame"]):
        if not pf["valid"][k]:
            continue
        fail = not within[k]
        twin = fail and bool(twins[k])
        j = row[int(f)]
        out.append((fail, twin, np.degrees(float(est.extras["yaw_sd"][j])), np.degrees(float(est.extras["jaw_sd"][j]))))
    return out


def _auc(a, b) -> float:
    """P(a sample of ``a`` > one of ``b``) + half the ties (the rank statistic's AUC)."""
    b = np.sort(b)
    return float(np.mean(np.searchsorted(b, a, "left") + 0.5 * (np.searchsorted(b, a, "right")
                                                                 - np.searchsorted(b, a, "left"))) / len(b))


def _print_sd(mk, fr):
    """How well the tables' yaw_sd / jaw_sd columns single out the failing frames (the roll twin's
    left out: a second basin that no local measure sees), pooled over the rows of one mask kind."""
    fail, twin = fr[:, 0] > 0, fr[:, 1] > 0
    keep = ~twin
    f, p = fail & keep, ~fail
    line = f"{mk}: {len(fr)} fitted frames, {int(f.sum())} failing (+{int(twin.sum())} roll twin, left out)"
    if f.any() and p.any():
        for c, name in ((2, "yaw_sd"), (3, "jaw_sd")):
            line += (f"; {name} median {np.median(fr[p, c]):.2f} deg within, {np.median(fr[f, c]):.2f} deg failing, "
                     f"AUC {_auc(fr[f, c], fr[p, c]):.2f}")
    print(line)


if __name__ == "__main__":
    main()
