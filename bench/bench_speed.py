"""End-to-end speed of `surgipose track` (decode, masks, crop, optimise, write) on a 640x480 video, per
tool and mask kind, alternating runs.  Run:
    MUJOCO_GL=egl .venv/bin/python bench/bench_speed.py [--tool builtin] [--tool URDF] [--frames 300]
        [--rounds 3] [--masks masks_noisy,masks] [--trajectory tissue_lift] [--seed 3] [--two-pass] [--smooth N]

Renders each tool's video once (the project's synthetic trajectory, 640x480, fx 900 px), then runs
`surgipose track VIDEO --camera --masks --tool --out --no-overlay [--two-pass] [--smooth N]` in a fresh
process for every (tool, masks) in turn, `--rounds` times: the machine's speed drifts, so compare within
a round.  A run that compiled numba kernels (`summary.json` `kernels_compiled` > 0: the first after an
install or a change of the kernels) is run again, as its timings include the compilation.  Prints per
run `fps` (frames over the tracking seconds: decode, masks, crop, fits, coarse searches, write),
`fps_excluding_coarse`, the median ms per frame and ms per frame of the main stages (decode, mask and
crop are the read-ahead thread's, beside the fits); then per configuration the median and best fps.
The smoothing is the tracker's default unless --smooth is given: its information, made beside the fits, is
not in `fps`, and with --two-pass it gives the midpoints their passes' costs (with --smooth 0 they are
computed again)."""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from surgipose.camera import Camera
from surgipose.environment import versions_line
from surgipose.synth.video import render_video
from surgipose.tool import load_tool

STAGES = ("decode", "mask", "crop", "optimise", "joint_check", "coarse", "write")


def track_once(video_dir: Path, masks: str, tool: str, out: Path, two_pass: bool, smooth: int | None) -> dict:
    """One `surgipose track` run in a fresh process -> its summary.json (SystemExit on a failed run)."""
    cmd = [sys.executable, "-m", "surgipose.cli", "track", str(video_dir / "video.mp4"), "--camera",
           str(video_dir / "camera.yaml"), "--masks", str(video_dir / masks), "--tool", tool, "--out", str(out),
           "--no-overlay"] + (["--two-pass"] if two_pass else []) + ([] if smooth is None else ["--smooth", str(smooth)])
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"bench_speed: track failed (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
    return json.loads((out / "summary.json").read_text())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", action="append", help="builtin or a URDF (repeatable; default builtin)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--masks", default="masks_noisy,masks", help="comma-separated: masks_noisy, masks")
    ap.add_argument("--trajectory", default="tissue_lift", choices=["tissue_lift", "needle_pickup", "random"])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--two-pass", action="store_true", help="track with --two-pass (the backward pass and the merge)")
    ap.add_argument("--smooth", type=int, default=None, help="surgipose track --smooth (default: its own)")
    a = ap.parse_args()
    tools = a.tool or ["builtin"]
    masks = [m for m in a.masks.split(",") if m]
    bad = [m for m in masks if m not in ("masks", "masks_noisy")]
    if bad or a.frames < 2 or a.rounds < 1:
        ap.error(f"--masks takes masks / masks_noisy (not {bad})" if bad else "--frames >= 2 and --rounds >= 1")
    cam = Camera.pinhole(640, 480, 900.0, name="bench")
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        videos = {}
        for k, tool in enumerate(tools):
            model = load_tool(tool)
            videos[tool] = (tmp / f"v{k}", model.name)
            render_video(videos[tool][0], model, cam, a.trajectory, n_frames=a.frames, seed=a.seed)
        print(f"{a.frames} frames 640x480 ({a.trajectory}, seed {a.seed}), {os.cpu_count()} cores, "
              f"{'two passes' if a.two_pass else 'one pass'}; ms per frame per stage")
        print(f"software: {versions_line()}")
        print(f"{'round':>5} {'tool':>21} {'masks':>11} {'fps':>6} {'no_coarse':>9} {'ms_med':>6} "
              + " ".join(f"{s:>11}" for s in STAGES))
        for r in range(a.rounds):
            order = [(t, m) for t in tools for m in masks]
            for tool, mk in (order if r % 2 == 0 else order[::-1]):
                d, name = videos[tool]
                s = track_once(d, mk, tool, tmp / "out", a.two_pass, a.smooth)
                if s.get("kernels_compiled", 0) > 0:          # its timings include the compilation
                    s = track_once(d, mk, tool, tmp / "out", a.two_pass, a.smooth)
                st, n = s["seconds_per_stage"], s["frames"]
                runs.setdefault((name, mk), []).append(s["fps"])
                print(f"{r:>5} {name:>21} {mk:>11} {s['fps']:>6.1f} {s['fps_excluding_coarse']:>9.1f} "
                      f"{s['ms_per_frame_median']:>6.1f} " + " ".join(f"{1e3 * st.get(k, 0.0) / n:>11.2f}" for k in STAGES))
    print("fps over the rounds (median / best):")
    for (name, mk), f in runs.items():
        print(f"  {name:>21} {mk:>11}: {statistics.median(f):.1f} / {max(f):.1f}")


if __name__ == "__main__":
    main()
