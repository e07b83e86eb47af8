"""``surgipose evaluate``: compare an estimated kinematics table with ground truth (:mod:`surgipose.evaluate`)."""
from __future__ import annotations

import os


def register(sub):
    p = sub.add_parser(
        "evaluate", help="compare an estimated kinematics table with ground truth (ADE/FDE, ADD, joints, ...)",
        description="Compare PRED.csv (estimate) with GT.csv (ground truth), both kinematics tables, frame by "
                    "frame (matched by the 'frame' column). Missing or invalid/lost estimates count as failures. "
                    "Prints a table; optionally writes JSON, a per-frame CSV and PNG plots.")
    p.add_argument("pred", help="estimated kinematics table (CSV)")
    p.add_argument("gt", help="ground-truth kinematics table (CSV)")
    p.add_argument("--tool", default="builtin", help="tool model for ADD: URDF path or 'builtin' (default)")
    p.add_argument("--camera", help="camera file (ROS camera_info YAML, ...) for the 2-D tip reprojection error")
    p.add_argument("--out", help="directory for metrics.json, per_frame.csv and plots/ (unless --json/--plots say otherwise)")
    p.add_argument("--json", help="write the metrics as JSON to this file")
    p.add_argument("--plots", help="write PNG plots into this directory")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..camera_io import load_camera
    from ..evaluate import (EvaluationError, format_report, per_frame_errors, summarize, write_json,
                            write_per_frame_csv, write_plots)
    from ..table import read_csv
    from ..tool import load_tool

    pred = read_csv(args.pred)
    gt = read_csv(args.gt)
    model = load_tool(args.tool)
    camera = load_camera(args.camera) if args.camera else None
    pf = per_frame_errors(pred, gt, model, camera)
    r = summarize(pf)
    r["pred"], r["gt"] = pred.source, gt.source
    r["camera"] = camera.name if camera is not None else None
    print(format_report(r))
    json_path = args.json or (os.path.join(args.out, "metrics.json") if args.out else None)
    plot_dir = args.plots or (os.path.join(args.out, "plots") if args.out else None)
    try:
        written = []
        if json_path:
            written.append(write_json(r, json_path))
        if args.out:
            written.append(write_per_frame_csv(pf, os.path.join(args.out, "per_frame.csv")))
        if plot_dir:
            written += write_plots(pf, plot_dir)
    except OSError as e:
        raise EvaluationError(f"{e.filename or args.out}: cannot write results ({e.strerror or e})") from None
    for w in written:
        print(f"wrote {w}")
    return 0
