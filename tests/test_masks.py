"""Mask folders in the forms people have: PNG/JPG, 0/255, 0/1, instance ids, palette, frame-numbered names."""
import numpy as np
import pytest
from PIL import Image

from surgipose.masks import MaskError, MaskSource, frame_number, parse_mask_id


def _disk(h=40, w=60, cx=30, cy=20, r=10):
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


@pytest.mark.parametrize("name,idx", [("000123.png", 123), ("frame_123.png", 123), ("00123.jpg", 123),
                                      ("mask0001.png", 1), ("video3_frame12.png", 12), ("frame_12_v2.png", 2),
                                      ("none.png", None)])
def test_frame_number(name, idx):
    assert frame_number(name) == idx


@pytest.mark.parametrize("fmt", ["0_255", "0_1", "bool_1bit", "rgb_white", "rgba_alpha", "antialiased"])
def test_binary_forms(tmp_path, fmt):
    m = _disk()
    if fmt == "0_255":
        Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / "frame_0.png")
    elif fmt == "0_1":
        Image.fromarray(m.astype(np.uint8)).save(tmp_path / "frame_0.png")
    elif fmt == "bool_1bit":
        Image.fromarray(m).convert("1").save(tmp_path / "frame_0.png")
    elif fmt == "rgb_white":
        Image.fromarray(np.repeat(m[..., None], 3, 2).astype(np.uint8) * 255).save(tmp_path / "frame_0.png")
    elif fmt == "rgba_alpha":
        a = np.zeros(m.shape + (4,), np.uint8)
        a[..., 3] = m * 255
        Image.fromarray(a, "RGBA").save(tmp_path / "frame_0.png")
    else:
        g = m.astype(np.uint8) * 255
        g[20, 19] = 128          # a few soft edge pixels
        g[20, 41] = 100
        m = g > 127
        Image.fromarray(g).save(tmp_path / "frame_0.png")
    src = MaskSource(tmp_path)
    got, reason = src.mask(0)
    assert reason == "" and got.dtype == bool
    np.testing.assert_array_equal(got, m)


def test_jpeg_threshold_and_names(tmp_path):
    m = _disk()
    for i in (0, 1, 3):
        Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / f"{i:05d}.jpg", quality=70)
    src = MaskSource(tmp_path, size=(60, 40))
    assert src.frames == [0, 1, 3] and src.missing(5) == [2, 4]
    got = src.mask(3).mask
    assert np.mean(got != m) < 0.01          # lossy, thresholded at 127
    miss = src.mask(2)
    assert miss.mask is None and "no mask file for frame 2" in miss.reason
    with pytest.raises(MaskError, match="JPEG"):
        MaskSource(tmp_path, mask_id=1)


def test_instance_ids_and_palette(tmp_path):
    ids = np.zeros((40, 60), np.uint8)
    ids[5:15, 5:15] = 2
    ids[20:30, 30:50] = 7
    Image.fromarray(ids).save(tmp_path / "mask0000.png")
    with pytest.raises(MaskError, match=r"several instance ids \(2, 7\); choose one with --mask-id"):
        MaskSource(tmp_path).mask(0)
    np.testing.assert_array_equal(MaskSource(tmp_path, mask_id=7).mask(0).mask, ids == 7)
    # palette PNG: indices, not colours
    pal = tmp_path / "pal"
    pal.mkdir()
    im = Image.fromarray(ids, "P")
    im.putpalette([0, 0, 0] + [255, 0, 0] * 2 + [0, 255, 0] * 5 + [0] * (3 * 248))
    im.save(pal / "frame_000.png")
    np.testing.assert_array_equal(MaskSource(pal, mask_id="2").mask(0).mask, ids == 2)
    # 16-bit ids
    i16 = tmp_path / "i16"
    i16.mkdir()
    big = ids.astype(np.uint16) * 1000
    Image.fromarray(big).save(i16 / "0.png")
    np.testing.assert_array_equal(MaskSource(i16, mask_id=7000).mask(0).mask, ids == 7)
    # an id absent from a frame is a real empty mask
    assert not MaskSource(tmp_path, mask_id=3).mask(0).mask.any()


def test_colour_masks(tmp_path):
    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[5:15, 5:15] = (255, 0, 0)
    rgb[20:30, 30:50] = (0, 128, 255)
    Image.fromarray(rgb).save(tmp_path / "f1.png")
    with pytest.raises(MaskError, match="--mask-id R,G,B"):
        MaskSource(tmp_path).mask(1)
    got = MaskSource(tmp_path, mask_id="0,128,255").mask(1).mask
    assert got.sum() == 200 and got[25, 40]
    assert parse_mask_id("3") == 3 and parse_mask_id("1, 2,3") == (1, 2, 3)
    with pytest.raises(MaskError):
        parse_mask_id("red")


def test_size_mismatch_error_or_flag(tmp_path):
    Image.fromarray(_disk().astype(np.uint8) * 255).save(tmp_path / "000000.png")
    with pytest.raises(MaskError, match="mask is 60x40 but the video is 64x48"):
        MaskSource(tmp_path, size=(64, 48)).mask(0)
    got = MaskSource(tmp_path, size=(64, 48), on_size_mismatch="flag").mask(0)
    assert got.mask is None and "60x40" in got.reason


def test_folder_problems(tmp_path):
    with pytest.raises(MaskError, match="not found"):
        MaskSource(tmp_path / "nope")
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(MaskError, match="no numbered mask images"):
        MaskSource(tmp_path)
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "frame_1.png")
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "frame_001.png")
    with pytest.raises(MaskError, match="two files map to frame 1"):
        MaskSource(tmp_path)
    (tmp_path / "frame_001.png").unlink()
    (tmp_path / "cover.png").write_bytes(b"not a png")
    (tmp_path / "frame_2.png").write_bytes(b"broken")
    src = MaskSource(tmp_path, index_offset=1)
    assert src.frames == [0, 1] and src.ignored == ["cover.png"]
    assert src.mask(0).mask is not None
    bad = src.mask(1)
    assert bad.mask is None and "unreadable mask file" in bad.reason


def test_numbering_checked_against_the_video(tmp_path):
    def folder(name, numbers):
        d = tmp_path / name
        d.mkdir()
        for n in numbers:
            Image.fromarray(np.full((4, 4), 255, np.uint8)).save(d / f"{n:05d}.png")
        return d

    zero = folder("zero", range(5))
    assert MaskSource(zero).check_numbering(5) is None
    assert MaskSource(zero).check_numbering(None) is None and MaskSource(zero).check_numbering(-1) is None
    assert MaskSource(zero).check_numbering(8) is None            # masks missing at the end: no_mask frames
    # numbered from 1 (ffmpeg): every frame would take the next frame's mask
    one = folder("one", range(1, 6))
    with pytest.raises(MaskError, match=r"one: masks are numbered 1\.\.5 but the video's frames are 0\.\.4 .*"
                                        r"numbered from 1\? pass --mask-index-offset 1"):
        MaskSource(one).check_numbering(5)
    assert MaskSource(one, index_offset=1).check_numbering(5) is None
    # a gap at frame 0 with every mask inside the video is a real missing mask
    assert MaskSource(one).check_numbering(6) is None
    # frame 0 present, some masks past the end: used up to the last frame, and said
    extra = folder("extra", range(7))
    note = MaskSource(extra).check_numbering(5)
    assert "2 mask file(s) past the video's last frame 4 are not used (first: 00005.png)" in note
    # none on the video's frames
    far = folder("far", range(100, 103))
    with pytest.raises(MaskError, match=r"numbered 100\.\.102 .* no mask is used"):
        MaskSource(far).check_numbering(50)
    with pytest.raises(MaskError, match=r"frames 99\.\.101 after --mask-index-offset 1"):
        MaskSource(far, index_offset=1).check_numbering(50)


def test_shaft_end_in_view_when_most_masks_reach_no_border():
    from surgipose.masks import reaches_border, shaft_end_in_view

    inside = np.zeros((48, 64), bool)
    inside[10:30, 12:50] = True                  # a whole tool inside the image: its shaft ends in view
    entering = inside.copy()
    entering[15:25, :12] = True                  # its shaft enters from the left border
    assert not reaches_border(inside) and reaches_border(entering)
    assert reaches_border(np.pad(inside[10:30, 12:50], ((0, 28), (26, 0))))    # the bottom-right corner
    edge = np.zeros((48, 64), bool)
    edge[20, 1] = edge[21, 1] = True             # two stray pixels are not a shaft
    assert not reaches_border(edge)
    frames = list(range(15))                     # 15 masks: every one looked at
    got = shaft_end_in_view(lambda i: inside if i % 3 else entering, frames)
    assert got == (True, 10, 15)
    ends = []
    assert shaft_end_in_view(lambda i: inside if i % 3 else entering, frames, inside_frames=ends) == got
    assert ends == [i for i in frames if i % 3]
    assert shaft_end_in_view(lambda i: entering if i % 3 else inside, frames) == (False, 5, 15)
    seen = []
    shaft_end_in_view(lambda i: seen.append(i) or inside, list(range(100, 400)))
    assert len(seen) == 15 and seen[0] == 100 and seen[-1] == 399     # spread over the whole video
    tiny = np.zeros((48, 64), bool)
    tiny[5:8, 5:8] = True                        # too few pixels to tell (and no mask): not looked at
    assert shaft_end_in_view(lambda i: None if i % 2 else tiny, frames) == (False, 0, 0)
    assert shaft_end_in_view(lambda i: inside, []) == (False, 0, 0)


def test_fill_small_holes_fills_enclosed_specks_only():
    from surgipose.masks import fill_small_holes

    m = np.zeros((60, 80), bool)
    m[10:50, 10:70] = True                 # 2400 px
    m[20:23, 20:23] = False                # a 9 px speck: filled
    m[30:45, 30:45] = False                # a 225 px enclosed region (> 1 % of the mask): kept
    m[10:50, 60:62] = False                # a slot cut through to the outside: kept
    m[0:5, 0:80] = True                    # a strip along the image border ...
    m[2, 5:8] = False                      # ... with a gap on the border row itself: kept (touches the border)
    m[0, 5:8] = False
    out = fill_small_holes(m)
    assert out[20:23, 20:23].all()
    assert not out[30:45, 30:45].any() and not out[10:50, 60:62].any()
    assert not out[0, 5:8].any()
    assert (out | ~m).all() and (out & m).sum() == m.sum()      # only adds pixels
    assert not fill_small_holes(np.zeros((5, 5), bool)).any()
    big = fill_small_holes(m, max_fraction=0.2)
    assert big[30:45, 30:45].all()


def test_fill_small_holes_equals_its_definition_on_random_masks():
    """Filled: each 4-connected background region inside the mask's bounding box that does not touch
    the box's edge, with at most max(16 px, max_fraction x the mask's area) pixels."""
    from scipy import ndimage

    from surgipose.masks import fill_small_holes

    rng = np.random.default_rng(3)
    for k in range(40):
        h, w = rng.integers(8, 120, 2)
        m = ndimage.binary_dilation(rng.random((h, w)) < rng.uniform(0.02, 0.3), iterations=int(rng.integers(1, 4)))
        m &= rng.random((h, w)) > rng.uniform(0.0, 0.2)          # specks punched into it
        frac = float(rng.choice([0.0, 0.01, 0.1]))
        want = m.copy()
        ys, xs = np.nonzero(m)
        if len(ys):
            y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
            lab, n = ndimage.label(~m[y0:y1, x0:x1])              # 4-connected by default
            edge = set(np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]])))
            limit = max(16.0, frac * m.sum())
            for i in range(1, n + 1):
                if i not in edge and (lab == i).sum() <= limit:
                    want[y0:y1, x0:x1] |= lab == i
        assert np.array_equal(fill_small_holes(m, frac), want), k
