"""``surgipose track`` (video + masks + camera -> kinematics.csv) and ``surgipose demo``."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


SMOOTH_FRAMES = 5       # default window of kinematics_smoothed.csv (smooth.SmoothConfig)
SMOOTH_METHODS = ["information", "median", "local"]
SMOOTH_METHOD = "information"
SMOOTH_HELP = ("information (default): the running median of --smooth N frames, then the whole trajectory at once, "
               "each frame held where its mask shows the tool and filled in from its neighbours where it does not "
               "(a constant-velocity prior; the jaw keeps the median); median: the running median of every "
               "coordinate alone; local: robust quadratic fit of the pose and wrist over the N frames, the jaw a "
               "5-frame median (rounds fast turns; e.g. --smooth 11 --smooth-method local)")


TWO_PASS_HELP = ("track the video a second time, from its last frame back to its first, and keep each frame's "
                 "better-fitting estimate (TrackConfig.backward_pass; twice the fits): kinematics_forward.csv and "
                 "kinematics_backward.csv hold each pass's rows, kinematics.csv the merge")


def register(sub):
    p = sub.add_parser("track", help="track a tool through a video: VIDEO --camera CAM.yaml --masks DIR --out DIR")
    p.add_argument("video")
    p.add_argument("--camera", required=True, help="ROS camera_info / OpenCV / plain YAML or JSON intrinsics")
    p.add_argument("--masks", required=True, help="folder of per-frame tool masks (frame-numbered names)")
    p.add_argument("--mask-id", metavar="ID",
                   help="the tool's instance id in the mask files (multi-object id or palette PNGs, e.g. SAM 2's: "
                        "1, 2, ...), or its colour R,G,B in colour masks; default: any non-zero pixel")
    p.add_argument("--mask-index-offset", type=int, default=0, metavar="N",
                   help="subtract N from each mask file's frame number (1: masks numbered from 1, as ffmpeg "
                        "writes them); video frames count from 0")
    p.add_argument("--stereo", choices=["left", "right"],
                   help="VIDEO is side-by-side stereo (the left and right images side by side in each frame, as "
                        "da Vinci recorders write them): track this half; a stereo calibration file (M1/M2, "
                        "K1/K2) gives this side's camera; masks are the half's size")
    p.add_argument("--rectified", action="store_true",
                   help="the video is rectified: the camera file's projection matrix P is the camera (no distortion)")
    p.add_argument("--resize-camera", action="store_true",
                   help="the video is the calibrated stream resized (same view, fewer or more pixels): scale the "
                        "camera file's intrinsics to the video's size")
    p.add_argument("--tool", default="builtin", help="URDF path or 'builtin'")
    p.add_argument("--shaft-length", default="auto", metavar="M|auto|spec|mesh",
                   help="metres of shaft modelled behind the wrist-pitch axis (URDF tools; a shorter shaft mesh is "
                        "extended by a tube). spec: the tool spec's (0.30 m for the dvrk_model presets, whose files "
                        "ship a 40 mm piece); mesh: the meshes as they are; auto (default): spec, unless most "
                        "masks reach no image border (the shaft's end is in view, as in renders of the URDF as "
                        "shipped): then whichever of spec and mesh fits the first such mask better")
    p.add_argument("--out", required=True)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--resume", action="store_true", help="continue after the last complete row of OUT/kinematics.csv")
    p.add_argument("--no-overlay", action="store_true", help="skip overlay.mp4 (rendered contour, tool-tip axes, status)")
    p.add_argument("--refine-renderer", choices=["mesh", "cones"], default="mesh",
                   help="renderer of the final refinement of every frame: the tool's exact meshes (default) or "
                        "the round cones fitted to them, which the search always uses (faster, less exact)")
    p.add_argument("--smooth", type=int, default=None, metavar="N",
                   help="also write kinematics_smoothed.csv: each frame's state smoothed over the N frames around it "
                        "(odd; default 5, or the options file's smooth: window; 0: off). kinematics.csv keeps the "
                        "per-frame estimates")
    p.add_argument("--smooth-method", choices=SMOOTH_METHODS, default=None, help=SMOOTH_HELP)
    p.add_argument("--two-pass", action="store_true", help=TWO_PASS_HELP)
    p.add_argument("--config", metavar="FILE",
                   help="YAML or JSON file of tracker options (surgipose.track.TrackConfig fields; nested ones such "
                        "as lm: {max_iters: 4} as nested mappings; the smoother's surgipose.smooth.SmoothConfig "
                        "fields under smooth:, e.g. smooth: {information_scale: 0.5}) over the defaults; "
                        "`surgipose config` prints them all. The options that differ from the defaults go into "
                        "summary.json")
    p.set_defaults(func=run_track)
    c = sub.add_parser("config", help="print the tracker's options (TrackConfig, and the smoother's under smooth:) "
                                      "with their defaults, as the YAML `surgipose track --config FILE` reads")
    c.add_argument("--config", metavar="FILE", help="print these options over the defaults instead (checks the file)")
    c.add_argument("--changed", action="store_true", help="only the options that differ from the defaults")
    c.set_defaults(func=run_config)
    d = sub.add_parser("demo", help="render a short synthetic video with the built-in tool, track it, print errors")
    d.add_argument("--out", default="surgipose_demo")
    d.add_argument("--frames", type=int, default=30)
    d.add_argument("--trajectory", default="tissue_lift")
    d.add_argument("--smooth-method", choices=SMOOTH_METHODS, default=None, help=SMOOTH_HELP)
    d.add_argument("--two-pass", action="store_true", help=TWO_PASS_HELP)
    d.add_argument("--config", metavar="FILE", help="tracker options, as `surgipose track --config`")
    d.set_defaults(func=run_demo)


_TRACKERS: dict = {}      # the last few tools loaded in this process (surgipose batch: one load per tool)
KEEP_TRACKERS = 4


def _tracker(tool, refine_renderer: str = "mesh", shaft_length="spec"):
    """-> (model, search renderer (round cones), fine renderer (exact meshes) or None).  ``shaft_length``:
    as :func:`surgipose.tool.load_tool`'s.  Kept for the next call with the same arguments (and the same
    file on disk): loading a URDF's meshes and fitting its cones takes a second or two, which a batch of
    short videos would pay per video (the renderers' caches are keyed by state and crop, not by video)."""
    from ..render.fit import get_primitives
    from ..render.mesh import MeshRenderer
    from ..render.primitives import PrimitiveRenderer
    from ..tool import load_tool

    try:
        stamp = os.stat(tool).st_mtime_ns
    except (OSError, TypeError, ValueError):
        stamp = None                     # "builtin" (or a name load_tool resolves itself)
    key = (str(tool), stamp, refine_renderer, shaft_length)
    if key not in _TRACKERS:
        model = load_tool(tool, shaft_length)
        fine = MeshRenderer(model) if refine_renderer == "mesh" else None
        if len(_TRACKERS) >= KEEP_TRACKERS:
            _TRACKERS.pop(next(iter(_TRACKERS)))
        _TRACKERS[key] = (model, PrimitiveRenderer(model, get_primitives(model)), fine)
    return _TRACKERS[key]


def _shaft_tracker(args, masks, cam, n_frames: int, cfg):
    """``--shaft-length`` -> (model, search renderer, fine renderer, a note for the user or None).

    ``auto``: the spec's shaft, unless most of 15 masks spread over the video reach no image border
    (:func:`surgipose.masks.shaft_end_in_view`) and the spec extends the URDF's shaft: then the first
    of those that reaches no border is searched (:func:`surgipose.coarse.coarse_estimate`) with the spec's shaft and with
    the meshes' as they are, and the lower cost picks (a render of the URDF as shipped shows its short
    shaft piece ending in the image; a real shaft seen toward its vanishing point tapers off inside
    the image too, and keeps its length)."""
    from ..masks import shaft_end_in_view
    from ..tool import is_builtin, parse_shaft_length

    length = parse_shaft_length(getattr(args, "shaft_length", "auto"), auto=True)
    if length != "auto":
        return (*_tracker(args.tool, args.refine_renderer, length), None)
    spec = _tracker(args.tool, args.refine_renderer, "spec")
    if is_builtin(args.tool) or spec[0].spec.shaft_length is None:
        return (*spec, None)
    frames = [f for f in masks.frames if n_frames <= 0 or f < n_frames]
    shows_end = []          # the masks looked at that show the shaft's end (one that reaches a border fits either)
    inside, k, seen = shaft_end_in_view(lambda i: masks[i], frames, min_mask_px=cfg.min_mask_px,
                                        inside_frames=shows_end)
    if not inside:
        return (*spec, None)
    from ..coarse import coarse_estimate
    from ..track import usable_mask

    first = shows_end[0]
    m = usable_mask(_undistorted_mask(cam, masks[first]), cfg)
    if m is None:
        return (*spec, None)
    mesh = _tracker(args.tool, args.refine_renderer, None)
    cost = [coarse_estimate(t[1], t[0], cam.undistorted(), m, None, cfg.coarse, fine=t[2]).loss for t in (spec, mesh)]
    pick = mesh if cost[1] < cost[0] else spec
    return (*pick, f"{args.masks}: {k} of {seen} masks looked at reach no image border; on frame {first} the shaft "
                   f"of {Path(args.tool).name}'s meshes as they are fits at cost {cost[1]:.2e}, the "
                   f"{spec[0].spec.shaft_length:g} m shaft at {cost[0]:.2e}: the shaft is modelled "
                   + ("as the meshes have it" if pick is mesh else f"{spec[0].spec.shaft_length:g} m long")
                   + " (--shaft-length M|spec|mesh sets it)")


def _undistorted_image(cam, f):
    """A frame item's image undistorted (a lazy one stays lazy; None stays None)."""
    from ..videoread import LazyImage

    if isinstance(f, LazyImage):
        return LazyImage(lambda: cam.undistort_image(f()))
    return None if f is None else cam.undistort_image(f)


def _undistorted_mask(cam, m):
    return None if m is None else cam.undistort_image(m.astype("uint8"), "nearest") > 0


def run_track(args):
    from functools import partial

    from tqdm import tqdm

    # (args.progress False: no progress bars -- surgipose batch --jobs, whose videos run side by side)
    tqdm = partial(tqdm, disable=True) if getattr(args, "progress", True) is False else tqdm

    from ..camera_io import is_stereo, load_camera
    from ..errors import SurgiposeError
    from ..fileio import write_json
    from ..masks import MaskSource
    from ..table import read_csv
    from ..track import track_frames
    from ..videoread import iter_frames, probe, stereo_half

    # a bad options file or smoothing window stops before anything is read or written
    cfg, smooth_file = run_options(args)
    smooth_cfg = smoother(smooth_file, getattr(args, "smooth", None), getattr(args, "smooth_method", None))
    side = getattr(args, "stereo", None)
    cam = load_camera(args.camera, camera=side if side and is_stereo(args.camera) else None,
                      rectified=getattr(args, "rectified", False))
    info = probe(args.video)
    region = stereo_half(info, side) if side else None      # the part of each frame that is tracked
    vw, vh = (region[2], region[3]) if region else (info.width, info.height)
    same_aspect = abs(vw * cam.height - vh * cam.width) <= max(vw, vh, cam.width, cam.height) // 100
    if (vw, vh) != (cam.width, cam.height) and getattr(args, "resize_camera", False):
        if not same_aspect:
            raise SurgiposeError(f"{args.camera}: --resize-camera: camera is {cam.width}x{cam.height}, video "
                                 f"{vw}x{vh}: another aspect ratio (cropped, not resized?)")
        cam = cam.resized(vw, vh)
    if (vw, vh) != (cam.width, cam.height):
        what = f"the {side} half of {args.video}" if side else args.video
        hint = (" (side-by-side stereo? pass --stereo left or --stereo right)"
                if not side and (info.width, info.height) == (2 * cam.width, cam.height) else
                " (the calibrated stream resized? pass --resize-camera)" if same_aspect else "")
        raise SurgiposeError(f"{args.camera}: camera is {cam.width}x{cam.height} but {what} is {vw}x{vh}{hint}")
    masks = MaskSource(args.masks, getattr(args, "mask_id", None), size=(cam.width, cam.height),
                       index_offset=getattr(args, "mask_index_offset", 0))
    note = masks.check_numbering(info.n_frames)
    if note:
        print(f"warning: {note}", file=sys.stderr)
    # the first mask read now: a folder that needs --mask-id (several ids) stops before any output is written
    masks.mask(next(i for i in masks.frames if info.n_frames <= 0 or i < info.n_frames))
    model, renderer, fine, shaft_note = _shaft_tracker(args, masks, cam, info.n_frames, cfg)
    if shaft_note:
        print(f"warning: {shaft_note}", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    changes = option_changes(cfg, smooth_file)
    if getattr(args, "resume", False):
        _warn_other_options(out / "options.json", changes)
    # a summary of an earlier run no longer describes the folder once this one starts (it is written again at
    # the end): without it an interrupted run is not taken for a finished one (surgipose batch skips those);
    # the options are written now, so that a resume after an interruption can compare its own with them
    (out / "summary.json").unlink(missing_ok=True)
    write_json(out / "options.json", {"config_file": getattr(args, "config", None), "config_changes": changes},
               indent=2)
    n = info.n_frames if info.n_frames > 0 else None
    t0 = time.perf_counter()
    bar = tqdm(total=args.max_frames or n, unit="frame", desc="track")
    # the default fits silhouettes: a frame is converted (and undistorted) only where the roll twin's
    # colour check asks for it (TrackConfig.twin_rgb)
    rgb = True if cfg.needs_rgb else ("lazy" if cfg.twin_rgb else False)
    # the information smoother's input, made by the tracker from its own crops as it writes each row
    info = {} if smooth_cfg is not None and smooth_cfg.window > 1 and smooth_cfg.method == "information" else None
    # two passes: each pass's rows in its own file as they are made (a resume continues either), the merge in
    # kinematics.csv at the end
    first = out / ("kinematics_forward.csv" if cfg.backward_pass else "kinematics.csv")
    if cfg.backward_pass and not args.resume:
        # an earlier run's table is not this run's until the merge replaces it (an interruption leaves none)
        (out / "kinematics.csv").unlink(missing_ok=True)
    summary = track_frames(renderer, model, cam.undistorted(),
                           ((i, _undistorted_image(cam, f), t) for i, f, t in iter_frames(args.video, 0, args.max_frames, rgb=rgb, region=region)),
                           lambda i: _undistorted_mask(cam, masks[i]),
                           first, cfg, resume=args.resume, progress=bar, fine=fine,
                           information=info)
    bar.close()
    if cfg.backward_pass:
        info = _backward_pass(args, out, first, renderer, model, fine, cam, masks, cfg, info, summary, tqdm)
    # the tracking stages (decode ... write); the smoother's information is timed on its own
    t_info = summary["seconds_per_stage"].get("information", 0.0)
    summary.update(video=str(Path(args.video).resolve()), camera=str(args.camera), tool=model.name,
                   refine_renderer=args.refine_renderer, stereo=side,
                   region=list(region) if region else None, shaft_length_m=model.spec.shaft_length,
                   shaft_length_note=shaft_note, config_file=getattr(args, "config", None),
                   config_changes=changes,
                   seconds_tracking=time.perf_counter() - t0 - t_info)
    expected = min(n, args.max_frames) if n and args.max_frames else n
    done = len(read_csv(first)) if first.is_file() else 0
    if expected and done < expected:
        print(f"warning: {args.video}: the video ended after {done} of {expected} frames (truncated?); "
              f"the frames read are in {out / 'kinematics.csv'}")
        summary["truncated"] = True
    sc = summary["status_counts"]
    fitted = sum(sc.get(k, 0) for k in ("tracked", "reinitialised", "lost"))
    if fitted and 2 * sc.get("lost", 0) > fitted:
        print(f"warning: {sc['lost']} of {fitted} frames with a mask are lost (no fit): is {args.tool} the instrument "
              f"in {args.video}, and {args.masks} its masks?", file=sys.stderr)
    summary["fps"] = summary["frames"] / summary["seconds_tracking"] if summary["seconds_tracking"] > 0 else None
    # the coarse search (first frame, re-initialisations, re-checks) is a few seconds each time: without it
    rest = summary["seconds_tracking"] - summary["seconds_per_stage"].get("coarse", 0.0)
    summary["fps_excluding_coarse"] = summary["frames"] / rest if rest > 0 else None
    from ..render import kernels_compiled

    summary["kernels_compiled"] = kernels_compiled()
    from ..environment import versions

    summary["versions"] = versions()         # what produced these numbers (surgipose.environment)
    if summary["kernels_compiled"]:
        print(f"note: this run compiled {summary['kernels_compiled']} numba kernels (a fresh install's first run; "
              f"they are cached now): its timings include that compilation", file=sys.stderr)
    from ..overlay import write_overlay, write_trajectory_plot

    table = read_csv(out / "kinematics.csv")
    if smooth_cfg is not None and smooth_cfg.window > 1:
        from ..smooth import smooth_table

        information = None
        if smooth_cfg.method == "information":
            from ..track import tracked_information

            t1 = time.perf_counter()
            # rows the tracker did not fit in this run (an earlier run's, resumed) are read and cropped again
            bar = tqdm(total=len(table), unit="frame", desc="information",
                       **({"disable": True} if all(int(f) in info for f in table.frame[table.valid]) else {}))
            information = tracked_information(fine or renderer, table, cam.undistorted(),
                                              lambda i: _undistorted_mask(cam, masks[i]), cfg, progress=bar,
                                              known=info)
            bar.close()
            summary["seconds_information"] = t_info + time.perf_counter() - t1
        smooth_table(table, model, smooth_cfg, information).write_csv(out / "kinematics_smoothed.csv")
        summary["smoothed"] = {"file": str(out / "kinematics_smoothed.csv"), "window_frames": smooth_cfg.window,
                               "method": smooth_cfg.method, "jaw_window_frames": smooth_cfg.jaw_window}
    write_trajectory_plot(table, out / "trajectory.png")
    if not getattr(args, "no_overlay", False):
        t1 = time.perf_counter()
        bar = tqdm(total=len(table), unit="frame", desc="overlay")
        write_overlay(args.video, table, model, fine or renderer, cam, out / "overlay.mp4", progress=bar, region=region)
        bar.close()
        summary["seconds_overlay"] = time.perf_counter() - t1
    write_json(out / "summary.json", summary, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


def _backward_pass(args, out: Path, first: Path, renderer, model, fine, cam, masks, cfg, info, summary, tqdm):
    """``TrackConfig.backward_pass``: the forward pass's table (``first``) tracked again backward into
    kinematics_backward.csv, both merged into kinematics.csv (atomically).  Adds ``summary["backward"]``
    and the backward pass's seconds to ``summary["seconds_per_stage"]`` ("backward_*"); -> the merged
    table's information for the smoother (None where ``info`` is None)."""
    import numpy as np

    from ..table import read_csv
    from ..track import second_pass

    t0 = time.perf_counter()
    forward = read_csv(first)
    if not forward.valid.any():
        forward.write_csv(out / "kinematics.csv")
        summary["backward"] = {"frames": 0, "rows_taken": 0, "note": "no estimate to track backward from"}
        return info
    path = out / "kinematics_backward.csv"
    last = int(np.flatnonzero(forward.valid)[-1])        # the backward pass starts at the frame before it
    resume = bool(getattr(args, "resume", False)) and path.is_file() and last > 0
    if resume:
        # a backward pass of an earlier run that started elsewhere (the forward pass went on since) starts over
        old = read_csv(path) if path.stat().st_size else None
        resume = old is not None and len(old) > 0 and int(old.frame[0]) == int(forward.frame[last - 1])
    bar = tqdm(total=last, unit="frame", desc="backward")
    table, sb, info = second_pass(renderer, model, cam.undistorted(), forward,
                                  lambda i: _undistorted_mask(cam, masks[i]), path, cfg, resume=resume, progress=bar,
                                  fine=fine, information=info)
    bar.close()
    table.write_csv(out / "kinematics.csv")
    for k, v in sb["seconds_per_stage"].items():
        summary["seconds_per_stage"][f"backward_{k}"] = v
    summary["backward"] = {"frames": sb["frames"], "status_counts": sb["status_counts"],
                           "rows_taken": sb["rows_taken"], "tie": cfg.backward_tie,
                           "rows_midpoint": sb["rows_midpoint"], "midpoint_tie": cfg.backward_midpoint,
                           "seconds": round(time.perf_counter() - t0, 3),
                           "files": [str(first), str(path)]}
    return info


def _warn_other_options(options_path: Path, changes: dict):
    """A resumed run whose tracker options differ from the run before it (its ``options.json``, written
    when that run started): a warning (the rows already written keep the earlier options)."""
    try:
        before = json.loads(options_path.read_text()).get("config_changes")
    except (OSError, ValueError, AttributeError):
        return                           # a folder of an older version, or not ours
    if before is not None and before != json.loads(json.dumps(changes)):
        print(f"warning: {options_path}: the run before used other tracker options ({json.dumps(before)} over the "
              f"defaults, now {json.dumps(changes)}): the rows it wrote keep them", file=sys.stderr)


def default_smoother():
    """The smoother of kinematics_smoothed.csv when nothing sets it: :class:`surgipose.smooth.SmoothConfig`
    over SMOOTH_FRAMES frames by the SMOOTH_METHOD method."""
    from ..smooth import SmoothConfig

    return SmoothConfig(SMOOTH_FRAMES, method=SMOOTH_METHOD)


def track_options(path):
    """The tracker's options and the smoother's: :class:`surgipose.track.TrackConfig` read from the file
    ``path`` over its defaults, and the :class:`surgipose.smooth.SmoothConfig` of its ``smooth:`` section
    over :func:`default_smoother` (:func:`surgipose.config.load_options`, which runs ``TrackConfig.check``),
    or the defaults (``path`` None) -> (TrackConfig, SmoothConfig); a bad file: a one-line error naming it."""
    from ..config import load_options
    from ..track import TrackConfig

    if path is None:
        return TrackConfig(), default_smoother()
    cfg, sections = load_options(path, TrackConfig(), {"smooth": default_smoother()})
    return cfg, sections["smooth"]


def run_options(args):
    """A ``surgipose track`` run's tracker options: its options file's (:func:`track_options`) with
    ``--two-pass`` over them -> (TrackConfig, the file's smooth section or None)."""
    cfg, smooth_file = track_options(getattr(args, "config", None))
    if getattr(args, "two_pass", False):
        cfg.backward_pass = True
    return cfg, smooth_file


def option_changes(cfg, smooth) -> dict:
    """What an options file changes (:func:`track_options`' pair): the TrackConfig fields that differ from
    the defaults and, under "smooth", the smoother's (summary.json's ``config_changes``)."""
    from ..config import differences
    from ..track import TrackConfig

    changes = differences(cfg, TrackConfig())
    ds = differences(smooth, default_smoother())
    if ds:
        changes["smooth"] = ds
    return changes


def smoother(base, window: int | None, method: str | None):
    """The smoother of kinematics_smoothed.csv: ``base`` (an options file's, :func:`track_options`) with
    the command line's ``--smooth`` window and ``--smooth-method`` where given (None: the file's), or None
    where the window is 0 (off); a bad window: a one-line error naming --smooth."""
    from dataclasses import replace

    from ..errors import SurgiposeError

    if window == 0:
        return None
    try:
        return replace(base, **({"window": window} if window is not None else {}),
                       **({"method": method} if method is not None else {}))
    except ValueError as e:
        raise SurgiposeError(f"--smooth {window}: {e} (0: off)") from None


def run_config(args):
    from ..config import dump_yaml

    cfg, smooth = track_options(args.config)
    if args.changed:
        import yaml

        d = option_changes(cfg, smooth)
        sys.stdout.write(yaml.safe_dump(d, sort_keys=False, default_flow_style=None) if d else "{}\n")
    else:
        sys.stdout.write(dump_yaml(cfg, comments=True, sections={"smooth": smooth}))
    return 0


def run_demo(args):
    from ..camera import Camera
    from ..synth.video import render_video
    from ..tool import builtin_lnd

    track_options(getattr(args, "config", None))     # a bad options file stops before the video is rendered
    out = Path(args.out)
    model = builtin_lnd()
    print(f"rendering {args.frames} synthetic frames ({args.trajectory}, built-in LND, 640x480, fx=900) ...")
    paths = render_video(out / "synth", model, Camera.default(), args.trajectory, n_frames=args.frames, progress=True)
    run_track(argparse.Namespace(video=str(paths["video"]), camera=str(paths["camera"]), masks=str(paths["masks"]),
                                 tool="builtin", out=str(out / "track"), max_frames=None, resume=False,
                                 no_overlay=False, refine_renderer="mesh", smooth=None,
                                 smooth_method=getattr(args, "smooth_method", None),
                                 config=getattr(args, "config", None), two_pass=getattr(args, "two_pass", False)))
    try:
        from ..evaluate import evaluate
        from ..table import read_csv

        gt = read_csv(paths["gt"])
        for name in ("kinematics.csv", "kinematics_smoothed.csv"):
            res = evaluate(read_csv(out / "track" / name), gt, model=model)
            keys = [k for k in res if any(s in k for s in ("ade", "fde", "within", "pitch", "jaw", "failed"))]
            print(f"errors of {name} vs ground truth:", json.dumps({k: res[k] for k in keys}, indent=2, default=str))
    except ImportError:
        print("(surgipose.evaluate not installed: skipping errors)")
    print(f"ground truth: {paths['gt']}\nestimate: {out / 'track' / 'kinematics.csv'}\n"
          f"overlay video: {out / 'track' / 'overlay.mp4'}\nplots: {out / 'track' / 'trajectory.png'}")
    return 0
