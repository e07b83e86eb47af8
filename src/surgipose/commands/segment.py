"""``surgipose segment VIDEO --checkpoint SAM2.pt (--box x0,y0,x1,y1 | --point x,y) --out MASKS_DIR``."""
from __future__ import annotations

import sys


def register(sub):
    p = sub.add_parser(
        "segment", help="tool masks for a whole video with SAM 2 (optional extra surgipose[sam2])",
        description="Propagates one prompt (a box, or positive/negative points, on --frame) forward and backward "
                    "through the video with SAM 2's video predictor, in chunks of --chunk frames so memory stays "
                    "bounded. Writes MASKS_DIR/<frame:06d>.png (0/255) and segment.json. The checkpoint is a local "
                    "file; nothing is downloaded.")
    p.add_argument("video")
    p.add_argument("--checkpoint", required=True, help="SAM 2 / 2.1 checkpoint (.pt), e.g. sam2.1_hiera_tiny.pt")
    p.add_argument("--config", help="model config, e.g. sam2.1_hiera_t (default: from the checkpoint name)")
    p.add_argument("--box", help="x0,y0,x1,y1 in pixels")
    p.add_argument("--point", action="append", default=[], help="x,y on the tool (repeatable)")
    p.add_argument("--negative", action="append", default=[], help="x,y not on the tool (repeatable)")
    p.add_argument("--frame", type=int, default=0, help="frame the prompt is on (default 0)")
    p.add_argument("--stereo", choices=["left", "right"],
                   help="VIDEO is side-by-side stereo: segment this half (prompt in the half's pixels; masks the "
                        "half's size, for track --stereo)")
    p.add_argument("--out", required=True, help="masks folder")
    p.add_argument("--overwrite", action="store_true", help="replace masks already in --out")
    p.add_argument("--chunk", type=int, default=64, help="frames per chunk (memory bound; default 64)")
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:1, ...")
    p.add_argument("--image-size", type=int, help="override the model input size (default 1024 from the config)")
    p.set_defaults(func=run)


def run(args):
    from ..segment import Prompt, build_predictor, segment_video

    prompt = Prompt.build(args.box, args.point, args.negative)   # bad prompt syntax fails before the model loads

    def log(msg):
        print(msg, file=sys.stderr)

    from ..videoread import probe, stereo_half

    info = probe(args.video)
    region = stereo_half(info, args.stereo) if getattr(args, "stereo", None) else None
    prompt.check_inside(*((region[2], region[3]) if region else (info.width, info.height)))
    predictor = build_predictor(args.checkpoint, args.config, device=args.device, image_size=args.image_size)
    res = segment_video(args.video, predictor, prompt, args.out, frame=args.frame, chunk_size=args.chunk,
                        overwrite=args.overwrite, log=log, checkpoint=args.checkpoint, region=region)
    print(f"wrote {res.written} masks to {res.out_dir} ({len(res.empty_frames)} empty, {res.chunks} chunks, "
          f"{res.seconds:.1f} s)")
    return 0
