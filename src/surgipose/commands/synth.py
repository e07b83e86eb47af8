"""``surgipose synth video`` and ``surgipose synth dataset``: synthetic ground truth with MuJoCo."""
from __future__ import annotations

from ..synth._names import TRAJECTORIES


def _camera_args(p):
    g = p.add_argument_group("camera (default: 640x480, fx = fy = 900, principal point at the image centre)")
    g.add_argument("--camera", metavar="YAML", help="intrinsics from a camera file (ROS camera_info); overrides the flags below")
    g.add_argument("--width", type=int, default=640)
    g.add_argument("--height", type=int, default=480)
    g.add_argument("--fx", type=float, default=900.0)
    g.add_argument("--fy", type=float, default=None, help="default: fx")
    g.add_argument("--cx", type=float, default=None, help="default: (width - 1) / 2")
    g.add_argument("--cy", type=float, default=None, help="default: (height - 1) / 2")


def _camera(args):
    from ..camera import Camera

    if args.camera:
        from ..camera_io import load_camera

        return load_camera(args.camera)
    return Camera.pinhole(args.width, args.height, args.fx, args.fy, args.cx, args.cy, "synth_endoscope")


def register(sub):
    p = sub.add_parser("synth", help="synthetic ground truth (MuJoCo): test videos and the multi-view training set",
                       description="Synthetic ground truth rendered with MuJoCo (offscreen; set MUJOCO_GL=egl without a display).")
    ss = p.add_subparsers(dest="synth_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    v = ss.add_parser("video", help="render a video of a tool moving in front of a fixed endoscope, with exact ground truth",
                      description="Writes video.mp4 (H.264), masks/, masks_noisy/, parts/, camera.yaml, gt.csv, "
                                  "masks_noisy.csv and meta.json into --out.")
    v.add_argument("--out", required=True, metavar="DIR", help="output folder")
    v.add_argument("--tool", default=None, help="tool URDF (default: the built-in Large Needle Driver)")
    v.add_argument("--shaft-length", default="spec", metavar="M|spec|mesh",
                   help="metres of shaft behind the wrist-pitch axis (URDF tools): spec (default: the tool spec's, "
                        "0.30 m for the dvrk_model presets), mesh (the URDF's meshes as shipped: dvrk_model's 40 mm "
                        "piece), or a length")
    v.add_argument("--trajectory", choices=TRAJECTORIES, default="tissue_lift", help="motion (default %(default)s)")
    v.add_argument("--frames", type=int, default=150, help="number of frames (default %(default)s; replay: 0 = the whole recording)")
    v.add_argument("--fps", type=float, default=30.0, help="frame rate (default %(default)s)")
    v.add_argument("--seed", type=int, default=0, help="seed for motion, tissue and noise (default %(default)s)")
    v.add_argument("--replay-csv", metavar="CSV", help="recorded dVRK measured_cp CSV (for --trajectory replay)")
    v.add_argument("--replay-js", metavar="CSV", help="its measured_js CSV (default: the sibling file named *measured_js*)")
    v.add_argument("--replay-start", type=float, default=0.0, metavar="S", help="start time in the recording (s)")
    v.add_argument("--no-tissue", action="store_true", help="black background instead of procedural tissue")
    v.add_argument("--no-noise", action="store_true", help="no sensor noise on the video frames")
    v.add_argument("--light", type=float, default=1.0, help="endoscope light intensity (default %(default)s)")
    v.add_argument("--crf", type=int, default=18, help="H.264 quality, lower = better (default %(default)s)")
    _camera_args(v)
    v.set_defaults(func=run_video)

    d = ss.add_parser("dataset", help="render the multi-view training set (canonical + pose-conditioned samples)",
                      description="Resumable: rerun the same command to finish an interrupted set.")
    d.add_argument("--out", required=True, metavar="DIR", help="output folder")
    d.add_argument("--tool", default=None, help="tool URDF (default: the built-in Large Needle Driver)")
    d.add_argument("--canonical", type=int, default=500, help="views of the tool at neutral joints (default %(default)s)")
    d.add_argument("--configs", type=int, default=10000, help="pose-conditioned joint configurations (default %(default)s)")
    d.add_argument("--views", type=int, default=12, help="views per configuration (default %(default)s)")
    d.add_argument("--seed", type=int, default=0, help="(default %(default)s)")
    d.add_argument("--workers", type=int, default=2, help="rendering processes, each with its own MuJoCo renderer (default %(default)s)")
    d.add_argument("--max-points", type=int, default=4096, help="points kept per sample's depth point cloud, 0 = all (default %(default)s)")
    d.add_argument("--min-jaw", type=float, default=0.0, help="smallest jaw opening sampled in rad; < 0 lets the jaws interpenetrate (default %(default)s)")
    d.add_argument("--distance", type=float, nargs=2, default=(0.06, 0.15), metavar=("MIN", "MAX"), help="camera distance in m (default 0.06 0.15)")
    d.add_argument("--elevation", type=float, nargs=2, default=(-45.0, 75.0), metavar=("MIN", "MAX"), help="elevation from the plane normal to the shaft, deg (default -45 75)")
    d.add_argument("--no-progress", action="store_true")
    _camera_args(d)
    d.set_defaults(func=run_dataset)


def _load_tool(path, shaft_length: str = "spec"):
    from ..tool import load_tool, parse_shaft_length

    return load_tool(path, parse_shaft_length(shaft_length))


def run_video(args) -> int:
    from ..synth.noise import SensorNoise
    from ..synth.scene import Lighting, SynthError
    from ..synth.video import render_video

    if args.frames < 0 or (args.frames == 0 and args.trajectory != "replay"):
        raise SynthError(f"--frames must be >= 1 (0 only for replay), got {args.frames}")
    model = _load_tool(args.tool, getattr(args, "shaft_length", "spec"))
    cam = _camera(args)
    kw = {}
    if args.trajectory == "replay":
        kw = {"js_csv": args.replay_js, "start_s": args.replay_start}
    try:
        res = render_video(args.out, model, cam, args.trajectory, args.frames or None, args.fps, args.seed,
                           replay_csv=args.replay_csv, tissue=not args.no_tissue,
                           lighting=Lighting(intensity=args.light),
                           sensor_noise=None if args.no_noise else SensorNoise(), crf=args.crf, progress=True, trajectory_kw=kw)
    except OSError as e:
        raise SynthError(f"{e.filename or args.out}: {e.strerror or e}") from None
    n = len(res["trajectory"])
    print(f"wrote {n} frames of '{res['trajectory'].name}' to {args.out} "
          f"({res['seconds_per_frame']:.3f} s/frame): video.mp4, masks/, masks_noisy/, parts/, camera.yaml, gt.csv")
    return 0


def run_dataset(args) -> int:
    from ..synth.dataset import DatasetConfig, generate_dataset
    from ..synth.scene import SynthError

    model = _load_tool(args.tool)
    cam = _camera(args)
    cfg = DatasetConfig(n_canonical=args.canonical, n_configs=args.configs, views=args.views, seed=args.seed,
                        max_points=args.max_points, min_jaw=args.min_jaw, distance_m=tuple(args.distance),
                        elevation_deg=tuple(args.elevation))
    try:
        res = generate_dataset(args.out, model, cam, cfg, workers=args.workers, progress=not args.no_progress)
    except OSError as e:
        raise SynthError(f"{e.filename or args.out}: {e.strerror or e}") from None
    sps = res["seconds_per_sample"]
    print(f"{res['total']} samples in {args.out} ({res['rendered']} rendered now"
          + (f", {sps:.3f} s/sample wall time with {args.workers} workers" if sps else "") + ")")
    return 0
