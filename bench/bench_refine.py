"""Single-image recovery: MuJoCo renders of a tool at random realistic poses, start perturbed by
5 mm / 10 deg / 10 deg joints, refine, report median errors and ms per iteration.

Conditions: clean mask + RGB, SAM2-like noisy mask, and rendering differences (other lighting and
tool colours than the renderer's model).  Run:
    MUJOCO_GL=egl .venv/bin/python bench/bench_refine.py [--tool URDF] [--trials 20]
"""
import argparse
import math
import os
import sys
import time

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from surgipose.camera import Camera
from surgipose.crop import make_views
from surgipose.geometry import rotvec_to_matrix
from surgipose.joints import q_dvrk_to_model
from surgipose.refine import LMConfig, RefineConfig, refine, refine_lm
from surgipose.render.fit import get_primitives
from surgipose.render.mesh import MeshRenderer
from surgipose.render.primitives import PrimitiveRenderer
from surgipose.tool import load_tool


def random_state(model, camera, rng):
    """A realistic view: tool tip 60-120 mm away near the image centre, shaft entering from a side."""
    for _ in range(100):
        ang = rng.uniform(0, 2 * math.pi)
        inc = rng.uniform(math.radians(15), math.radians(60))
        d = np.array([math.cos(ang) * math.cos(inc), math.sin(ang) * math.cos(inc), math.sin(inc)])
        ref = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0, 0])
        x = np.cross(ref, d)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(d, x), d], 1) @ rotvec_to_matrix([0, 0, rng.uniform(-math.pi, math.pi)])
        z = rng.uniform(0.06, 0.12)
        uv = np.array([rng.uniform(0.3, 0.7) * camera.width, rng.uniform(0.3, 0.7) * camera.height])
        tip = np.linalg.inv(camera.K) @ np.array([uv[0], uv[1], 1.0]) * z
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tip - d * 0.015
        lim = model.spec.limits
        q = q_dvrk_to_model(np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(0.0, 0.9)]))
        if lim.contains(q) and T[2, 3] > 0.04:
            return T, q
    raise RuntimeError("no state")


def perturb(T, q, rng, mm=5.0, deg=10.0, jdeg=10.0):
    d = rng.normal(size=3)
    d *= mm * 1e-3 / np.linalg.norm(d)
    w = rng.normal(size=3)
    w *= math.radians(deg) / np.linalg.norm(w)
    T0 = T.copy()
    T0[:3, :3] = rotvec_to_matrix(w) @ T[:3, :3]
    T0[:3, 3] += d
    q0 = q + math.radians(jdeg) * np.sign(rng.normal(size=3))
    return T0, q0


def errors(model, Te, qe, Tg, qg):
    tip_e = (Te @ model.fk_numpy(qe)["tooltip"])[:3, 3]
    tip_g = (Tg @ model.fk_numpy(qg)["tooltip"])[:3, 3]
    shaft = math.degrees(math.acos(np.clip(Te[:3, 2] @ Tg[:3, 2], -1, 1)))
    # roll: angle between the shaft x axes after aligning the shaft directions
    Rrel = Tg[:3, :3].T @ Te[:3, :3]
    roll = abs(math.degrees(math.atan2(Rrel[1, 0] - Rrel[0, 1], Rrel[0, 0] + Rrel[1, 1])))
    from surgipose.joints import q_model_to_dvrk

    dj = np.degrees(np.abs(q_model_to_dvrk(qe) - q_model_to_dvrk(qg)))
    return dict(tip_mm=np.linalg.norm(tip_e - tip_g) * 1e3, origin_mm=np.linalg.norm(Te[:3, 3] - Tg[:3, 3]) * 1e3,
                depth_mm=(Te[2, 3] - Tg[2, 3]) * 1e3, shaft_deg=shaft, roll_deg=roll, pitch_deg=dj[0], yaw_deg=dj[1],
                jaw_deg=dj[2])


def parts_stack(parts_img):
    return np.stack([(parts_img == k) for k in (1, 2, 3, 4)]).astype(np.float32)


def run(model, renderer, camera, trials, cfg, condition, seed=0, size=128, use_parts=True, lm=None, mesh=None,
        mesh_lm=None):
    from surgipose.synth.noise import noisy_mask
    from surgipose.synth.scene import Lighting, SynthScene

    rng = np.random.default_rng(seed)
    light = Lighting(intensity=0.7, color=(1.0, 0.85, 0.75), specular=1.0) if condition == "render_diff" else None
    rows, ms = [], []
    with SynthScene(model, camera, lighting=light) as sc:
        if condition == "render_diff":
            sc.set_colors({ln: (0.85, 0.8, 0.7) for ln in model.geometry_links})
        for k in range(trials):
            Tg, qg = random_state(model, camera, rng)
            fr = sc.render(Tg, qg)
            mask = fr.mask
            if mask.sum() < 200:
                continue
            if condition == "noisy_mask":
                mask = noisy_mask(mask, np.random.default_rng(k))[0] > 127
                if mask.sum() < 50:
                    continue
            parts = parts_stack(fr.parts) if (use_parts and condition != "noisy_mask") else None
            Ks, obs, _ = make_views(camera, mask, fr.rgb, size, 96, parts)
            T0, q0 = perturb(Tg, qg, rng)
            t = time.perf_counter()
            if cfg.max_iters > 0:
                res = refine(renderer, model, Ks, obs, torch.tensor(T0, dtype=torch.float32)[None],
                             torch.tensor(q0, dtype=torch.float32)[None], cfg)
                T0, q0 = res.T_camera_shaft[0], res.q[0]
            if lm is not None:      # Levenberg-Marquardt (after Adam, or alone with --iters 0)
                res = refine_lm(renderer, model, Ks, obs, torch.as_tensor(T0), torch.as_tensor(q0), lm)
            if mesh is not None:    # exact-mesh Levenberg-Marquardt polish (silhouettes)
                res = refine_lm(mesh, model, Ks, obs, res.T_camera_shaft[0], res.q[0], mesh_lm)
            ms.append(1e3 * (time.perf_counter() - t))
            rows.append(errors(model, res.T_camera_shaft[0].double().numpy(), res.q[0].double().numpy(), Tg, qg))
    if os.environ.get("BENCH_VERBOSE"):
        for r in rows:
            print("   ", " ".join(f"{k}={v:.2f}" for k, v in r.items()))
    keys = rows[0].keys()
    med = {k: float(np.median([abs(r[k]) if k != "depth_mm" else r[k] for r in rows])) for k in keys}
    med["ms_total"] = float(np.median(ms))
    med["n"] = len(rows)
    return med


def setup(tool: str):
    """One torch thread, the tool model, its default renderer and the default 640x480 camera."""
    torch.set_num_threads(1)
    model = load_tool(tool)
    return model, PrimitiveRenderer(model, get_primitives(model)), Camera.default()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", default="builtin")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--iters", type=int, default=30, help="Adam iterations (0: Levenberg-Marquardt alone)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--conditions", default="clean,noisy_mask,render_diff")
    ap.add_argument("--lm-iters", type=int, default=8, help="Levenberg-Marquardt polish iterations (0: Adam only)")
    ap.add_argument("--no-parts", action="store_true", help="do not use the per-part masks")
    ap.add_argument("--mesh-iters", type=int, default=0, help="then LM iterations with the exact-mesh renderer")
    a = ap.parse_args()
    model, renderer, cam = setup(a.tool)
    mesh = MeshRenderer(model) if a.mesh_iters > 0 else None
    cfg = RefineConfig(max_iters=a.iters)
    cfg.weights.parts = 1.0
    lm = LMConfig(max_iters=a.lm_iters) if a.lm_iters > 0 else None
    print(f"tool {model.name}, {a.trials} trials, start 5 mm / 10 deg / 10 deg joints, crop {a.size}^2, "
          f"Adam {a.iters} its + LM {a.lm_iters} its + mesh LM {a.mesh_iters} its; medians (ms_total per image)")
    hdr = ["condition", "tip_mm", "origin_mm", "depth_mm", "shaft_deg", "roll_deg", "pitch_deg", "yaw_deg", "jaw_deg",
           "ms_total", "n"]
    print(" ".join(f"{h:>11}" for h in hdr))
    for cond in a.conditions.split(","):
        m = run(model, renderer, cam, a.trials, cfg, cond, size=a.size, lm=lm, use_parts=not a.no_parts, mesh=mesh,
                mesh_lm=LMConfig(max_iters=a.mesh_iters))
        print(" ".join([f"{cond:>11}"] + [f"{m[h]:>11.2f}" if h != "n" else f"{m[h]:>11d}" for h in hdr[1:]]))
        sys.stdout.flush()


if __name__ == "__main__":
    main()
