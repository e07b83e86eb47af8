"""SAM 2 video segmentation end to end with a randomly initialised model (no checkpoint download).

Skipped when the optional extra is not installed (pip install 'surgipose[sam2]', see docs/segment.md).
The random model is built from SAM 2's own config; its object-score head is biased so that the
object is "present" (masks are then whatever the random decoder gives) or "absent" (every mask
empty: the empty-prompt error path).
"""
import json

import numpy as np
import pytest

pytest.importorskip("sam2.build_sam", reason="SAM 2 extra not installed")
import torch  # noqa: E402

from runs_helpers import write_video  # noqa: E402
from surgipose.cli import main  # noqa: E402
from surgipose.masks import MaskSource  # noqa: E402
from surgipose.segment import Prompt, SegmentError, build_predictor, resolve_config, segment_video  # noqa: E402

SIZE = 128          # model input size for speed (released configs use 1024)
OBJ_BIAS = "sam_mask_decoder.pred_obj_score_head.layers.2.bias"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sam2")
    torch.manual_seed(0)
    m = build_predictor(None, "sam2.1_hiera_t", device="cpu", image_size=SIZE)
    sd = {k: v.clone() for k, v in m.state_dict().items()}
    out = {}
    for name, bias in (("present", 10.0), ("absent", -10.0)):
        s = dict(sd)
        s[OBJ_BIAS] = torch.full_like(sd[OBJ_BIAS], bias)
        out[name] = d / f"sam2.1_hiera_tiny_{name}.pt"
        torch.save({"model": s}, out[name])
    out["garbage"] = d / "sam2.1_hiera_tiny_garbage.pt"
    out["garbage"].write_bytes(b"not a checkpoint at all")
    out["video"] = write_video(d / "clip.mp4", 8)        # frame i has blue level 23*i
    return out


def test_chunked_propagation_writes_every_frame(files, tmp_path):
    pred = build_predictor(files["present"], device="cpu", image_size=SIZE)
    assert pred._surgipose_config == "configs/sam2.1/sam2.1_hiera_t.yaml"
    seen = []
    real_init = pred.init_state

    def spy(path, **kw):        # which video frames each chunk holds, identified by their blue level
        from PIL import Image
        import os

        names = sorted(os.listdir(path), key=lambda n: int(n.split(".")[0]))
        seen.append([int(round(np.asarray(Image.open(os.path.join(path, n)))[..., 2].mean() / 23)) for n in names])
        return real_init(path, **kw)

    pred.init_state = spy
    res = segment_video(files["video"], pred, Prompt.build(box="8,6,40,30"), tmp_path / "masks", frame=3, chunk_size=3)
    # forward from the prompt, then backward; each later chunk starts from a seed frame with a mask
    assert seen[0] == [3, 4, 5] and seen[2] == [3, 2, 1]
    assert seen[1][1:] == [6, 7] and seen[1][0] in (3, 4, 5)
    assert seen[3][1:] == [0] and seen[3][0] in (1, 2, 3)
    assert res.chunks == 4 and res.n_frames == 8 and res.written == 8 and res.prompt_area_px > 0
    src = MaskSource(tmp_path / "masks", size=(64, 48))
    assert src.frames == list(range(8))
    masks = [src.mask(i).mask for i in range(8)]
    assert all(m is not None and m.shape == (48, 64) for m in masks)
    assert masks[3].sum() == res.prompt_area_px
    assert res.empty_frames == [i for i, m in enumerate(masks) if not m.any()]
    meta = json.loads((tmp_path / "masks" / "segment.json").read_text())
    assert meta["prompt"]["box"] == [8.0, 6.0, 40.0, 30.0] and meta["image_size"] == SIZE


def test_one_half_of_a_side_by_side_video(files, tmp_path, capsys):
    """``--stereo right``: SAM 2 sees the right half only (32 of the clip's 64 columns), the prompt is in
    its pixels (x = 40 lies outside it) and the masks are its size."""
    out = tmp_path / "m"
    base = ["segment", str(files["video"]), "--checkpoint", str(files["present"]), "--stereo", "right",
            "--out", str(out), "--image-size", str(SIZE), "--device", "cpu"]
    rc, o, e = _cli(base + ["--box", "8,6,40,30"], capsys)
    assert rc == 2 and "lies outside the 32x48 image" in e.splitlines()[-1] and not out.exists()
    rc, o, e = _cli(base + ["--box", "4,6,20,30"], capsys)
    assert rc == 0, e
    src = MaskSource(out, size=(32, 48))
    assert src.frames == list(range(8)) and all(src.mask(i).mask.shape == (48, 32) for i in range(8))
    assert json.loads((out / "segment.json").read_text())["region"] == [32, 0, 32, 48]


def _cli(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err.strip()


def test_cli_segment(files, tmp_path, capsys):
    out = tmp_path / "m"
    rc, o, e = _cli(["segment", str(files["video"]), "--checkpoint", str(files["present"]), "--point", "20,20",
                     "--negative", "60,40", "--frame", "0", "--out", str(out), "--image-size", str(SIZE),
                     "--device", "cpu"], capsys)
    assert rc == 0, e
    assert "wrote 8 masks" in o and len(MaskSource(out)) == 8
    rc, o, e = _cli(["segment", str(files["video"]), "--checkpoint", str(files["present"]), "--box", "0,0,10,10",
                     "--out", str(out), "--image-size", str(SIZE)], capsys)
    assert rc == 2 and "already holds 8 mask images" in e and e.startswith("surgipose segment: error:")


@pytest.mark.parametrize("case,argv_extra,msg", [
    ("absent", ["--box", "8,6,40,30"], "SAM 2 found nothing at the prompt on frame 2 (empty mask)"),
    ("garbage", ["--box", "8,6,40,30"], "unreadable SAM 2 checkpoint"),
    ("present", ["--box", "8,6,70,30"], "lies outside the 64x48 image"),
    ("present", ["--point", "64,10"], "--point 64,10 lies outside"),
    ("present", ["--box", "30,6,10,30"], "need x1 > x0"),
    ("present", [], "give a prompt"),
    ("present", ["--box", "8,6,40,30", "--config", "sam2.1_hiera_s"], "weights do not match config sam2.1_hiera_s"),
    ("missing", ["--box", "8,6,40,30"], "checkpoint file not found"),
    ("present", ["--box", "8,6,40,30", "--frame", "8"], "--frame 8: the video has frames 0..7"),
])
def test_cli_bad_input_one_line(files, tmp_path, capsys, case, argv_extra, msg):
    ck = files.get(case, tmp_path / "sam2.1_hiera_tiny.pt")
    out = tmp_path / "m"
    rc, o, e = _cli(["segment", str(files["video"]), "--checkpoint", str(ck), "--frame", "2", "--out", str(out),
                     "--image-size", str(SIZE), *argv_extra], capsys)
    assert rc == 2
    last = e.splitlines()[-1]     # progress lines may come before; the error is one line
    assert last.startswith("surgipose segment: error: ") and msg in last
    assert not out.exists()          # nothing written on a failed prompt


def test_resolve_config():
    assert resolve_config("x/sam2.1_hiera_tiny.pt", None) == "configs/sam2.1/sam2.1_hiera_t.yaml"
    assert resolve_config("sam2_hiera_base_plus.pt", None) == "configs/sam2/sam2_hiera_b+.yaml"
    assert resolve_config("sam2.1_hiera_large.pt", None) == "configs/sam2.1/sam2.1_hiera_l.yaml"
    assert resolve_config("model.pt", "sam2.1_hiera_s") == "configs/sam2.1/sam2.1_hiera_s.yaml"
    with pytest.raises(SegmentError, match="pass --config"):
        resolve_config("my_model.pt", None)
    with pytest.raises(SegmentError, match="unknown SAM 2 config"):
        resolve_config("m.pt", "sam3_hiera_x")
