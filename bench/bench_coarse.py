"""Coarse estimator on random synthetic first frames (MuJoCo, 640x480): right-basin rate (tool tip
< 5 mm and shaft axis < 5 deg after the coarse stage), whole-state rate (also the tool-tip frame and
the joints within 5 deg; and how many are the 180-degree roll twin instead), median errors and
seconds per frame.
Run: MUJOCO_GL=egl .venv/bin/python bench/bench_coarse.py [--frames 20] [--mode fast|paper] [--tool URDF]"""
import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_refine import errors, random_state, setup  # noqa: E402
from surgipose.coarse import CoarseConfig, coarse_estimate  # noqa: E402
from surgipose.environment import versions_line  # noqa: E402
from surgipose.geometry import rotation_angle  # noqa: E402
from surgipose.joints import q_model_to_dvrk, roll_twin  # noqa: E402
from surgipose.render.mesh import MeshRenderer  # noqa: E402
from surgipose.synth.scene import SynthScene  # noqa: E402


def _within(model, Te, qe, Tg, qg, mm=5.0, deg=5.0) -> bool:
    """The whole state is right: tool tip within ``mm``, tool-tip frame within ``deg`` and each dVRK
    joint within ``deg`` (the right basin only asks it of the tip and the shaft axis)."""
    Ae, Ag = Te @ model.fk_numpy(qe)["tooltip"], Tg @ model.fk_numpy(qg)["tooltip"]
    dj = np.degrees(np.abs(q_model_to_dvrk(qe) - q_model_to_dvrk(qg)))
    return bool(np.linalg.norm(Ae[:3, 3] - Ag[:3, 3]) * 1e3 < mm and np.degrees(rotation_angle(Ae[:3, :3], Ag[:3, :3])) < deg
                and dj.max() < deg)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", default="builtin")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--mode", default="fast", choices=["fast", "paper"])
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--verbose", action="store_true", help="one line per frame")
    ap.add_argument("--fine", default="mesh", choices=["mesh", "none"],
                    help="the exact-mesh renderer picks among the best distinct states (default) or not")
    a = ap.parse_args()
    model, r, cam = setup(a.tool)
    fine = MeshRenderer(model) if a.fine == "mesh" else None
    rng = np.random.default_rng(a.seed)
    rows, secs, full, twin = [], [], [], []
    with SynthScene(model, cam) as sc:
        for _ in range(a.frames):
            Tg, qg = random_state(model, cam, rng)
            fr = sc.render(Tg, qg)
            res = coarse_estimate(r, model, cam, fr.mask, fr.rgb, CoarseConfig(mode=a.mode), fine=fine)
            rows.append(errors(model, res.T_camera_shaft, res.q, Tg, qg))
            secs.append(res.seconds)
            full.append(_within(model, res.T_camera_shaft, res.q, Tg, qg))
            twin.append(not full[-1] and _within(model, res.T_camera_shaft, res.q, *roll_twin(Tg, qg)))
            if a.verbose:
                e = rows[-1]
                print(f"frame {len(rows) - 1}: " + ", ".join(f"{k} {v:.2f}" for k, v in e.items())
                      + f", loss {res.loss:.5f}, iou {res.iou:.3f}, {res.seconds:.1f} s"
                      + (", whole state right" if full[-1] else ", roll twin" if twin[-1] else ""), flush=True)
    ok = [e["tip_mm"] < 5 and e["shaft_deg"] < 5 for e in rows]
    med = {k: float(np.median([abs(e[k]) for e in rows])) for k in rows[0]}
    print(f"tool {model.name}, mode {a.mode}, fine {a.fine}, {a.frames} random first frames (640x480, clean mask + RGB)")
    print(f"software: {versions_line()}")
    print(f"right basin (tip < 5 mm and shaft < 5 deg): {sum(ok)}/{len(ok)} = {100 * np.mean(ok):.0f} %")
    print(f"whole state right (tool tip < 5 mm, tool-tip frame < 5 deg, dVRK joints < 5 deg): {sum(full)}/{len(full)}"
          f" = {100 * np.mean(full):.0f} %; the 180-degree roll twin instead: {sum(twin)}")
    print("median errors: " + ", ".join(f"{k} {v:.2f}" for k, v in med.items()))
    print(f"seconds per frame: median {np.median(secs):.1f}, max {np.max(secs):.1f}")


if __name__ == "__main__":
    main()
