"""Throughput of `surgipose batch` on many short videos: serial against --jobs N, alternating runs.  Run:
    MUJOCO_GL=egl .venv/bin/python bench/bench_batch.py [--videos 6] [--frames 60] [--jobs 2] [--rounds 2]
        [--tool URDF] [--masks masks_noisy]

Renders the videos once (the project's synthetic tissue lift / needle pickup / random trajectories,
seeds 1.., 640x480), writes a manifest and runs the batch (`--force`, no overlay, the default smoothing)
with --jobs 1 and --jobs N in turn, each `--rounds` times (the machine's speed drifts: compare within a
round).  Prints per run the wall seconds, videos per minute and frames per second over the whole
batch (rendering excluded; a worker's start-up and each tool load included), and the ratio per round."""
import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from surgipose.camera import Camera
from surgipose.synth.video import render_video
from surgipose.tool import load_tool


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--videos", type=int, default=6)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--tool", default="builtin")
    ap.add_argument("--masks", default="masks_noisy", choices=["masks", "masks_noisy"])
    a = ap.parse_args()
    model = load_tool(a.tool)
    cam = Camera.pinhole(640, 480, 900.0, name="bench")
    trajs = ("tissue_lift", "needle_pickup", "random")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        lines = ["video,camera,masks,out"]
        for k in range(a.videos):
            d = tmp / f"v{k}"
            render_video(d, model, cam, trajs[k % len(trajs)], n_frames=a.frames, seed=1 + k // len(trajs))
            lines.append(f"{d}/video.mp4,{d}/camera.yaml,{d}/{a.masks},{tmp}/out/o{k}")
        (tmp / "m.csv").write_text("\n".join(lines) + "\n")
        print(f"{a.videos} videos x {a.frames} frames, tool {model.name}, {a.masks}, {os.cpu_count()} cores")
        print(f"{'round':>5} {'jobs':>4} {'seconds':>8} {'videos/min':>10} {'frames/s':>9}")
        for r in range(a.rounds):
            secs = {}
            for jobs in ((1, a.jobs) if r % 2 == 0 else (a.jobs, 1)):
                t0 = time.perf_counter()
                p = subprocess.run([sys.executable, "-m", "surgipose.cli", "batch", str(tmp / "m.csv"), "--force",
                                    "--jobs", str(jobs), "--", "--no-overlay", "--tool", a.tool],
                                   capture_output=True, text=True)
                secs[jobs] = time.perf_counter() - t0
                if p.returncode != 0:
                    sys.exit(f"batch failed (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
                n = a.videos * a.frames
                print(f"{r:>5} {jobs:>4} {secs[jobs]:>8.1f} {60 * a.videos / secs[jobs]:>10.2f} {n / secs[jobs]:>9.1f}")
            print(f"round {r}: --jobs {a.jobs} is {secs[1] / secs[a.jobs]:.2f}x the serial throughput")


if __name__ == "__main__":
    main()
