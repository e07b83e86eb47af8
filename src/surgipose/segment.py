"""Tool masks for a whole video with SAM 2's video predictor (optional extra ``surgipose[sam2]``).

One prompt (a box, or positive/negative points) on one frame is propagated forward to the end and
backward to the start of the video.  The video is processed in **chunks** so that memory stays
bounded on long videos: each chunk is a small JPEG folder holding a *seed* frame (the prompt frame
for the first chunk, afterwards the last frame with a non-empty mask, given to SAM 2 as a mask
prompt) followed by the next ``chunk_size - 1`` frames; SAM 2's inference state is dropped after
every chunk.

Checkpoints are local files (``sam2.1_hiera_tiny.pt`` ...); nothing is downloaded.  The model size
is read from the checkpoint name or given with ``config`` (``sam2.1_hiera_t`` / ``_s`` / ``_b+`` /
``_l``, or the same for ``sam2_``).  Only SAM 2's video-predictor path is used: it does not need
torchvision (``sam2.sam2_image_predictor`` and ``sam2.automatic_mask_generator`` do).

Masks are written as ``MASKS_DIR/<frame:06d>.png`` (0/255) plus ``segment.json`` (prompt,
checkpoint, config, frame counts); :class:`surgipose.masks.MaskSource` reads them back.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import SurgiposeError
from .videoread import VideoError, iter_frames, probe

SIZES = {"tiny": "t", "small": "s", "base_plus": "b+", "base-plus": "b+", "baseplus": "b+", "large": "l",
         "t": "t", "s": "s", "b+": "b+", "l": "l"}


class SegmentError(SurgiposeError):
    pass


@dataclass
class Prompt:
    """Pixel coordinates in the video frame (pixel centres at integers)."""

    box: tuple[float, float, float, float] | None = None
    points: list[tuple[float, float]] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)     # 1 positive, 0 negative

    @classmethod
    def build(cls, box=None, points=(), negatives=()) -> "Prompt":
        b = parse_numbers(box, 4, "--box x0,y0,x1,y1") if box is not None else None
        pts = [parse_numbers(p, 2, "--point x,y") for p in points]
        neg = [parse_numbers(p, 2, "--negative x,y") for p in negatives]
        if b is None and not pts:
            raise SegmentError("give a prompt: --box x0,y0,x1,y1 or at least one --point x,y")
        if b is not None and not (b[2] > b[0] and b[3] > b[1]):
            raise SegmentError(f"--box {','.join(f'{v:g}' for v in b)}: need x1 > x0 and y1 > y0")
        return cls(b, pts + neg, [1] * len(pts) + [0] * len(neg))

    def check_inside(self, width: int, height: int) -> None:
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
                raise SegmentError(f"--box {x0:g},{y0:g},{x1:g},{y1:g} lies outside the {width}x{height} image "
                                   f"(x in [0, {width}], y in [0, {height}])")
        for (x, y), lab in zip(self.points, self.labels):
            if not (0 <= x <= width - 1 and 0 <= y <= height - 1):
                kind = "--point" if lab else "--negative"
                raise SegmentError(f"{kind} {x:g},{y:g} lies outside the {width}x{height} image")


def parse_numbers(text, n: int, what: str) -> tuple[float, ...]:
    if isinstance(text, (tuple, list)):
        vals = list(text)
    else:
        vals = [v for v in re.split(r"[,\s]+", str(text).strip()) if v]
    try:
        out = tuple(float(v) for v in vals)
    except ValueError:
        raise SegmentError(f"{what}: '{text}' is not {n} numbers") from None
    if len(out) != n or not all(np.isfinite(out)):
        raise SegmentError(f"{what}: '{text}' is not {n} numbers")
    return out


# ----------------------------------------------------------------------------- model


def require_sam2():
    try:
        import sam2  # noqa: F401  (initialises hydra's config module)
        from sam2.build_sam import build_sam2_video_predictor
    except ImportError as e:
        raise SegmentError("SAM 2 is not installed (pip install 'surgipose[sam2]'; CPU-only: "
                           "SAM2_BUILD_CUDA=0 pip install --no-deps --no-build-isolation sam2 hydra-core iopath; "
                           f"import failed: {e})") from None
    return build_sam2_video_predictor


def available_configs() -> list[str]:
    from importlib.resources import files

    root = files("sam2") / "configs"
    out = []
    for fam in ("sam2", "sam2.1"):
        d = root / fam
        if d.is_dir():
            out += sorted(f"configs/{fam}/{p.name}" for p in d.iterdir() if p.name.endswith(".yaml"))
    return out


def resolve_config(checkpoint: str | os.PathLike | None, config: str | None) -> str:
    """Hydra config name inside the ``sam2`` package for a checkpoint (or an explicit ``config``)."""
    if config:
        name = config.strip()
        if not name.endswith(".yaml"):
            name += ".yaml"
        if "/" not in name:
            fam = "sam2.1" if name.startswith("sam2.1") else "sam2"
            name = f"configs/{fam}/{name}"
    else:
        stem = Path(checkpoint).stem.lower() if checkpoint else ""
        m = re.match(r"(sam2(?:\.1)?)_hiera_(tiny|small|base_plus|base-plus|large|t|s|b\+|l)(?![a-z0-9+])", stem)
        if not m:
            raise SegmentError(f"cannot tell the SAM 2 model from the checkpoint name '{Path(checkpoint).name}'; "
                               "pass --config (e.g. sam2.1_hiera_t, sam2.1_hiera_s, sam2.1_hiera_b+, sam2.1_hiera_l)")
        name = f"configs/{m.group(1)}/{m.group(1)}_hiera_{SIZES[m.group(2)]}.yaml"
    avail = available_configs()
    if name not in avail:
        raise SegmentError(f"unknown SAM 2 config '{config or name}'; available: "
                           + ", ".join(Path(a).stem for a in avail))
    return name


def pick_device(device: str = "auto") -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SegmentError(f"--device {device}: CUDA is not available here")
    return device


def build_predictor(checkpoint: str | os.PathLike | None, config: str | None = None, device: str = "auto",
                    image_size: int | None = None, state_dict: dict | None = None):
    """SAM 2 video predictor with weights from a local checkpoint file.

    ``state_dict`` instead of ``checkpoint`` gives weights directly; ``checkpoint=None`` and
    ``state_dict=None`` keeps the random initialisation (tests only).  ``image_size`` overrides
    the model's input resolution (1024 in every released config; smaller is faster and worse).
    """
    import torch

    build = require_sam2()
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None:
        if not ckpt.is_file():
            raise SegmentError(f"{ckpt}: checkpoint file not found")
        try:
            sd = torch.load(str(ckpt), map_location="cpu", weights_only=True)
        except Exception as e:   # pickle / zip / EOF errors have no common base
            raise SegmentError(f"{ckpt}: unreadable SAM 2 checkpoint ({type(e).__name__})") from None
        if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
            sd = sd["model"]
        if not (isinstance(sd, dict) and sd and all(isinstance(v, torch.Tensor) for v in sd.values())):
            raise SegmentError(f"{ckpt}: not a SAM 2 checkpoint (expected a state dict under 'model')")
        state_dict = sd
    cfg = resolve_config(ckpt, config) if (config or ckpt) else resolve_config(None, "sam2.1_hiera_t")
    dev = pick_device(device)
    extra = []
    if image_size:
        if int(image_size) % 32:
            raise SegmentError(f"--image-size {image_size}: must be a multiple of 32")
        extra.append(f"++model.image_size={int(image_size)}")
    # SAM 2's own video post-processing overrides (build_sam2_video_predictor's apply_postprocessing),
    # with hole filling only where its CUDA connected-components kernel (sam2._C) is built
    extra += ["++model.sam_mask_decoder_extra_args.dynamic_multimask_via_stability=true",
              "++model.sam_mask_decoder_extra_args.dynamic_multimask_stability_delta=0.05",
              "++model.sam_mask_decoder_extra_args.dynamic_multimask_stability_thresh=0.98",
              "++model.binarize_mask_from_pts_for_mem_enc=true"]
    try:
        import sam2._C  # noqa: F401
        extra.append("++model.fill_hole_area=8")
    except ImportError:
        extra.append("++model.fill_hole_area=0")
    model = build(cfg, ckpt_path=None, device=dev, hydra_overrides_extra=extra, apply_postprocessing=False)
    if state_dict is not None:
        own = model.state_dict()
        missing = [k for k in own if k not in state_dict]
        unexpected = [k for k in state_dict if k not in own]
        unexpected += [k for k in state_dict if k in own and tuple(state_dict[k].shape) != tuple(own[k].shape)]
        if not (missing or unexpected):
            model.load_state_dict(state_dict, strict=True)
        else:
            where = ckpt if ckpt is not None else "state dict"
            raise SegmentError(f"{where}: weights do not match config {Path(cfg).stem} ({len(missing)} missing, "
                               f"{len(unexpected)} unexpected or differently shaped, e.g. {(missing or unexpected)[0]}); "
                               "pass the --config of this checkpoint")
    model.eval()
    model._surgipose_config = cfg
    return model


# ----------------------------------------------------------------------------- propagation


@dataclass
class SegmentResult:
    out_dir: str
    n_frames: int
    written: int
    empty_frames: list[int]
    prompt_frame: int
    prompt_area_px: int
    chunks: int
    seconds: float
    config: str = ""
    checkpoint: str = ""


def _mask_from_logits(logits) -> np.ndarray:
    return (logits[0, 0] > 0.0).cpu().numpy()


def _write_mask(out_dir: Path, frame: int, mask: np.ndarray) -> None:
    import cv2

    p = out_dir / f"{frame:06d}.png"
    tmp = out_dir / f".{frame:06d}.tmp.png"
    if not cv2.imwrite(str(tmp), mask.astype(np.uint8) * 255):
        raise SegmentError(f"{tmp}: cannot write mask")
    os.replace(tmp, p)


def segment_video(video: str | os.PathLike, predictor, prompt: Prompt, out_dir: str | os.PathLike,
                  frame: int = 0, chunk_size: int = 64, overwrite: bool = False, jpeg_quality: int = 95,
                  log=None, checkpoint: str = "", region: tuple[int, int, int, int] | None = None) -> SegmentResult:
    """Propagate ``prompt`` (on ``frame``) through ``video``; write one PNG mask per frame.
    ``region``: ``(x0, y0, w, h)``, segment only that part of each frame (e.g. one half of a side-by-side
    stereo video, :func:`~surgipose.videoread.stereo_half`); the prompt and the masks are in its pixels."""
    import torch
    from PIL import Image

    t0 = time.time()
    log = log or (lambda msg: None)
    info = probe(video)
    W, H = (int(region[2]), int(region[3])) if region is not None else (info.width, info.height)
    prompt.check_inside(W, H)
    if chunk_size < 2:
        raise SegmentError(f"--chunk {chunk_size}: must be at least 2")
    if frame < 0 or (info.n_frames > 0 and frame >= info.n_frames):
        raise SegmentError(f"--frame {frame}: the video has frames 0..{info.n_frames - 1}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SegmentError(f"{out}: exists and is not a folder")
    existing = [p for p in out.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")] if out.is_dir() else []
    if existing and not overwrite:
        raise SegmentError(f"{out}: already holds {len(existing)} mask images; pass --overwrite or another --out")

    on_cuda = str(predictor.device).startswith("cuda")

    def autocast():   # bf16 on CUDA as SAM 2 recommends; full precision on CPU
        return torch.autocast("cuda", dtype=torch.bfloat16) if on_cuda else torch.autocast("cpu", enabled=False)

    with tempfile.TemporaryDirectory(prefix="surgipose-sam2-") as td:
        cache = Path(td) / "frames"
        cache.mkdir()
        n = 0
        try:
            for i, rgb, _t in iter_frames(video, region=region):
                Image.fromarray(rgb).save(cache / f"{i}.jpg", quality=jpeg_quality)
                n = i + 1
        except VideoError:
            raise
        except Exception as e:
            raise SegmentError(f"{video}: decoding failed at frame {n} ({type(e).__name__})") from None
        if n == 0:
            raise SegmentError(f"{video}: no frames")
        if not 0 <= frame < n:
            raise SegmentError(f"--frame {frame}: the video has frames 0..{n - 1}")
        log(f"decoded {n} frames ({W}x{H}); prompt on frame {frame}")

        masks_area: dict[int, int] = {}
        chunks = 0
        prepared = False

        def prepare_out():
            """Only once the prompt gave a mask: create the folder, drop old masks (--overwrite)."""
            nonlocal prepared
            out.mkdir(parents=True, exist_ok=True)
            for p in existing:
                p.unlink()
            prepared = True

        def run_chunk(seq: list[int], seed_mask: np.ndarray | None):
            """seq[0] is the seed frame (prompt or mask); returns {frame: mask} for all of seq."""
            nonlocal chunks
            chunks += 1
            cdir = Path(td) / f"chunk{chunks}"
            cdir.mkdir()
            for pos, fi in enumerate(seq):
                os.symlink(cache / f"{fi}.jpg", cdir / f"{pos}.jpg")
            res = {}
            with torch.inference_mode(), autocast():
                state = predictor.init_state(str(cdir), offload_video_to_cpu=True, offload_state_to_cpu=False)
                if seed_mask is None:
                    kw = {}
                    if prompt.box is not None:
                        kw["box"] = np.asarray(prompt.box, dtype=np.float32)
                    if prompt.points:
                        kw["points"] = np.asarray(prompt.points, dtype=np.float32)
                        kw["labels"] = np.asarray(prompt.labels, dtype=np.int32)
                    _, _, logits = predictor.add_new_points_or_box(state, frame_idx=0, obj_id=1, **kw)
                    m0 = _mask_from_logits(logits)
                    if not m0.any():
                        raise SegmentError(f"SAM 2 found nothing at the prompt on frame {seq[0]} (empty mask); "
                                           "try another box/point or another --frame")
                else:
                    predictor.add_new_mask(state, frame_idx=0, obj_id=1, mask=torch.from_numpy(seed_mask))
                for pos, _ids, logits in predictor.propagate_in_video(state, start_frame_idx=0):
                    res[seq[pos]] = _mask_from_logits(logits)
                predictor.reset_state(state)
            del state
            shutil.rmtree(cdir)
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            return res

        def propagate(order: list[int], write_first: bool):
            """order[0] == frame (the prompt); propagate through the rest of order in chunks."""
            seed_f, seed_m = order[0], None          # None: use the user's prompt
            pos = 1
            while True:
                seq = [seed_f] + order[pos:pos + chunk_size - 1]
                pos += chunk_size - 1
                res = run_chunk(seq, seed_m)
                for k, fi in enumerate(seq):
                    if k == 0 and not (write_first and seed_m is None):
                        continue                     # seed frame: already written
                    if not prepared:
                        prepare_out()
                    _write_mask(out, fi, res[fi])
                    masks_area[fi] = int(res[fi].sum())
                nonempty = [fi for fi in seq[1:] if masks_area[fi] > 0]
                if nonempty:                          # next seed: the last frame where the tool was found
                    seed_f, seed_m = nonempty[-1], res[nonempty[-1]]
                elif seed_m is None:
                    seed_f, seed_m = seq[0], res[seq[0]]
                log(f"  frames {min(seq)}..{max(seq)} done ({len(masks_area)}/{n} written)")
                if pos >= len(order):
                    return

        propagate(list(range(frame, n)), write_first=True)
        if frame > 0:
            propagate(list(range(frame, -1, -1)), write_first=False)

    empty = sorted(f for f, a in masks_area.items() if a == 0)
    result = SegmentResult(str(out), n, len(masks_area), empty, frame, masks_area.get(frame, 0), chunks,
                           round(time.time() - t0, 3), getattr(predictor, "_surgipose_config", ""), str(checkpoint))
    meta = asdict(result)
    meta.update(prompt=asdict(prompt), video=str(video), region=list(region) if region is not None else None,
                chunk_size=chunk_size, image_size=int(predictor.image_size),
                mask_format="PNG 0/255, <frame:06d>.png, frame = 0-based video frame index")
    (out / "segment.json").write_text(json.dumps(meta, indent=2))
    return result
