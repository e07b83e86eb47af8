"""Synthetic ground-truth generator (surgipose.synth): exact masks, trajectories, video, dataset, CLI."""
from __future__ import annotations

import csv
import json
import math
import os

import cv2
import numpy as np
import pytest

from conftest import BENCH, LND_2026, need_shared
from surgipose.camera import Camera
from surgipose.geometry import np_transform

W, H = 160, 120
K_OFF = np.array([[212.0, 0.0, 71.3], [0.0, 188.0, 52.6], [0.0, 0.0, 1.0]])   # off-centre, fx != fy


@pytest.fixture(scope="module")
def cam():
    return Camera(K_OFF, W, H)


@pytest.fixture(scope="module")
def scene(builtin_tool, cam):
    from surgipose.synth import SynthScene

    with SynthScene(builtin_tool, cam) as sc:
        yield sc


def pose(incline, roll, pos, entry=280.0):
    from surgipose.synth.trajectories import shaft_direction, shaft_rotation

    d = shaft_direction(entry, incline)
    return np_transform(shaft_rotation(d, roll, d), pos)


POSES = [
    (pose(50, 0.7, [0.003, 0.0, 0.08]), [0.5, 0.6, -0.2]),
    (pose(78, 2.0, [-0.004, 0.002, 0.07]), [-0.9, 0.2, 0.9]),
    (pose(30, -1.0, [0.01, 0.01, 0.09]), [0.2, -0.3, -0.9]),
]


# ----------------------------------------------------------------------------- reference rasteriser


def raster_exact(tri, h, w, S=8):
    """(F,3,2) projected triangles -> (h,w) bool: pixels whose *centre* (integer coordinates) is inside."""
    tri = np.asarray(tri, float)
    tri = tri[np.isfinite(tri).all((1, 2))]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(area) > 1e-12
    tri, area = tri[keep], area[keep]
    lo = np.maximum(np.ceil(tri.min(1)).astype(np.int64), 0)
    hi = np.minimum(np.floor(tri.max(1)).astype(np.int64), [w - 1, h - 1])
    ok = (hi >= lo).all(1)
    tri, area, lo, hi = tri[ok], area[ok], lo[ok], hi[ok]
    out = np.zeros((h, w), bool)

    def inside(t, ar, px, py):
        s = np.sign(ar)[:, None]
        res = np.ones(px.shape, bool)
        for i, j in ((0, 1), (1, 2), (2, 0)):
            p, q = t[:, None, i], t[:, None, j]
            res &= ((q[..., 0] - p[..., 0]) * (py - p[..., 1]) - (q[..., 1] - p[..., 1]) * (px - p[..., 0])) * s >= 0
        return res

    small = (hi - lo + 1).max(1) <= S
    oy, ox = np.mgrid[0:S, 0:S]
    px = lo[small, 0:1] + ox.ravel()[None]
    py = lo[small, 1:2] + oy.ravel()[None]
    hit = inside(tri[small], area[small], px.astype(float), py.astype(float))
    hit &= (px <= hi[small, 0:1]) & (py <= hi[small, 1:2])
    out[py[hit], px[hit]] = True
    for i in np.flatnonzero(~small):
        yy, xx = np.mgrid[lo[i, 1]:hi[i, 1] + 1, lo[i, 0]:hi[i, 0] + 1]
        m = inside(tri[i:i + 1], area[i:i + 1], xx.ravel()[None].astype(float), yy.ravel()[None].astype(float))[0]
        out[yy.ravel()[m], xx.ravel()[m]] = True
    return out


def projected_mask(model, camera, T, q, links=None):
    """Rasterise Camera.project of every mesh vertex transformed by T_camera_shaft . T_shaft_link."""
    fk = model.fk_numpy(np.asarray(q, float))
    tris = []
    for ln in links or model.geometry_links:
        me = model.link_mesh(ln)
        V = (T @ fk[ln] @ np.c_[me.vertices, np.ones(len(me.vertices))].T).T[:, :3]
        assert V[:, 2].min() > 0.002 or ln == model.root, "test pose must keep the geometry in front of the camera"
        f = me.faces[(V[me.faces][:, :, 2] > 0.002).all(1)]
        tris.append(camera.project(V)[f])
    return raster_exact(np.concatenate(tris), camera.height, camera.width)


def band(mask):
    """Pixels within 1 px (8-neighbourhood) of the mask boundary."""
    k = np.ones((3, 3), np.uint8)
    m = mask.astype(np.uint8)
    return cv2.dilate(m, k).astype(bool) & ~cv2.erode(m, k).astype(bool)


def iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def assert_aligned(mask, ref, min_iou=0.98):
    assert ref.sum() > 300, "pose must show a sizeable tool"
    assert iou(mask, ref) > min_iou, f"IoU {iou(mask, ref):.4f}"
    off = (mask ^ ref) & ~band(ref)
    assert off.sum() == 0, f"{off.sum()} pixels differ by more than 1 px from the projected silhouette"


# ----------------------------------------------------------------------------- geometry / projection


def test_frustum_reproduces_K():
    from surgipose.synth import frustum_from_K

    f = frustum_from_K(K_OFF, W, H, 0.01)
    fx, cx = K_OFF[0, 0], K_OFF[0, 2]
    # the frustum's left/right edges are the image edges u = -0.5 and u = W - 0.5
    assert math.isclose((f["frustum_center"] - f["frustum_width"]) / 0.01 * fx + cx, -0.5, abs_tol=1e-9)
    assert math.isclose((f["frustum_center"] + f["frustum_width"]) / 0.01 * fx + cx, W - 0.5, abs_tol=1e-9)


@pytest.mark.parametrize("i", range(len(POSES)))
def test_mask_matches_project_to_the_pixel(builtin_tool, cam, scene, i):
    T, q = POSES[i]
    fr = scene.render(T, q)
    assert_aligned(fr.mask, projected_mask(builtin_tool, cam, T, q), min_iou=0.995)


def test_mask_matches_project_centred_default_camera(builtin_tool):
    from surgipose.synth import SynthScene

    cam = Camera(np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]]), W, H)
    T, q = POSES[0]
    with SynthScene(builtin_tool, cam) as sc:
        fr = sc.render(T, q)
    assert_aligned(fr.mask, projected_mask(builtin_tool, cam, T, q), min_iou=0.995)


def test_part_ids_match_links(builtin_tool, cam, scene):
    from surgipose.synth import PART_IDS

    T, q = POSES[0]
    fr = scene.render(T, q)
    assert set(np.unique(fr.parts)) == {0, 1, 2, 3, 4}
    assert np.array_equal(fr.mask, fr.parts > 0)
    parts = builtin_tool.link_parts
    for part, pid in PART_IDS.items():
        links = [ln for ln in builtin_tool.geometry_links if parts[ln] == part]
        ref = projected_mask(builtin_tool, cam, T, q, links)
        lab = fr.parts == pid
        # visible part pixels lie on that part's own projection (occlusion only removes pixels)
        assert (lab & ~ref & ~band(ref)).sum() == 0, part


def test_urdf_mesh_mask_matches_project(cam):
    """Exact dvrk_model meshes, including an open (clipped) shaft tube seen from inside."""
    from surgipose.synth import SynthScene
    from surgipose.tool import load_urdf
    from surgipose.tool.presets import lnd_2026

    spec = lnd_2026()
    spec.shaft_length = None        # the meshes as shipped (the clipped shaft tube, no extension)
    model = load_urdf(need_shared(LND_2026), spec=spec)
    with SynthScene(model, cam) as sc:
        for T, q in POSES:
            fr = sc.render(T, q)
            assert_aligned(fr.mask, projected_mask(model, cam, T, q), min_iou=0.99)


def test_rgb_aligns_with_mask(builtin_tool, cam, scene):
    T, q = POSES[1]
    fr = scene.render(T, q)
    lit = fr.rgb.max(-1) > 0                     # black background, no noise
    assert iou(lit, fr.mask) > 0.9
    assert ((lit ^ fr.mask) & ~band(fr.mask)).sum() == 0


def test_depth_points_lie_on_the_mesh(builtin_tool, cam, scene):
    import trimesh

    from surgipose.synth.dataset import depth_to_points

    T, q = POSES[0]
    fr = scene.render(T, q, depth=True)
    assert np.isinf(fr.depth[~fr.mask]).all()
    pts, uv = depth_to_points(fr.depth, fr.mask, cam.K)
    assert len(pts) == fr.mask.sum()
    fk = builtin_tool.fk_numpy(np.asarray(q))
    mesh = trimesh.util.concatenate([builtin_tool.link_mesh(ln).copy().apply_transform(T @ fk[ln])
                                     for ln in builtin_tool.geometry_links])
    sel = pts[:: max(1, len(pts) // 400)]
    _, dist, _ = trimesh.proximity.closest_point(mesh, sel)
    assert np.median(dist) < 5e-5 and np.percentile(dist, 95) < 2e-4
    assert np.allclose(cam.project(pts), uv, atol=1e-6)


def test_tissue_never_occludes_the_tool(builtin_tool, cam):
    from surgipose.synth import SynthScene, Tissue

    T, q = POSES[0]
    tis = Tissue.behind(builtin_tool, cam, T[None], np.asarray(q)[None], seed=3, grid=24, texture_size=128)
    with SynthScene(builtin_tool, cam, tissue=tis) as sc:
        fr = sc.render(T, q, depth=True)
    ref = projected_mask(builtin_tool, cam, T, q)
    assert_aligned(fr.mask, ref, min_iou=0.995)
    assert np.isfinite(fr.depth).all()               # the tissue fills the whole view
    assert (fr.rgb[~fr.mask].reshape(-1, 3)[:, 0] > fr.rgb[~fr.mask].reshape(-1, 3)[:, 2]).mean() > 0.9   # reddish


def test_render_frame_appearance_options(builtin_tool, cam):
    from surgipose.synth import Lighting, render_frame

    T, q = POSES[0]
    a = render_frame(builtin_tool, cam, T, q)
    b = render_frame(builtin_tool, cam, T, q, lighting=Lighting(intensity=0.3, ambient=0.02))
    c = render_frame(builtin_tool, cam, T, q, colors={"jaw_1": (1.0, 0.0, 0.0)})
    n1 = render_frame(builtin_tool, cam, T, q, noise=True, seed=1)
    n2 = render_frame(builtin_tool, cam, T, q, noise=True, seed=1)
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.mask, c.mask)
    assert b.rgb[a.mask].mean() < 0.7 * a.rgb[a.mask].mean()
    jaw = c.parts == 3
    assert c.rgb[jaw][:, 0].mean() > 2 * c.rgb[jaw][:, 1].mean()
    assert not np.array_equal(c.rgb[jaw], a.rgb[jaw])
    assert np.array_equal(n1.rgb, n2.rgb) and not np.array_equal(n1.rgb, a.rgb)


def test_camera_with_distortion_is_refused(builtin_tool):
    from surgipose.synth import SynthError, SynthScene

    with pytest.raises(SynthError, match="distortion"):
        SynthScene(builtin_tool, Camera(K_OFF, W, H, np.array([0.1, 0, 0, 0, 0])))


# ----------------------------------------------------------------------------- trajectories


@pytest.mark.parametrize("name", ["tissue_lift", "needle_pickup", "random"])
def test_trajectories_in_limits_in_view_deterministic(builtin_tool, name):
    from surgipose.synth import make_trajectory

    cam = Camera.default()
    a = make_trajectory(name, builtin_tool, cam, 60, 30.0, seed=4)
    b = make_trajectory(name, builtin_tool, cam, 60, 30.0, seed=4)
    c = make_trajectory(name, builtin_tool, cam, 60, 30.0, seed=5)
    assert len(a) == 60 and a.name == name
    assert np.array_equal(a.T_camera_shaft, b.T_camera_shaft) and np.array_equal(a.q, b.q)
    assert not np.allclose(a.T_camera_shaft, c.T_camera_shaft)
    assert a.in_limits(builtin_tool).all()
    assert np.allclose(a.T_camera_shaft[:, :3, :3] @ np.swapaxes(a.T_camera_shaft[:, :3, :3], 1, 2), np.eye(3), atol=1e-9)
    tip = a.T_camera_tooltip(builtin_tool)[:, :3, 3]
    uv = a.tooltip_pixels(builtin_tool, cam)
    assert (uv[:, 0] > 0).all() and (uv[:, 0] < cam.width).all() and (uv[:, 1] > 0).all() and (uv[:, 1] < cam.height).all()
    assert (tip[:, 2] > 0.06).all() and (tip[:, 2] < 0.15).all()
    assert np.linalg.norm(np.diff(tip, axis=0), axis=1).max() < 0.004     # smooth: < 4 mm per frame at 30 fps
    assert np.abs(np.diff(a.q, axis=0)).max() < 0.15


def test_grasp_trajectories_open_then_close(builtin_tool):
    from surgipose.joints import q_model_to_dvrk
    from surgipose.synth import make_trajectory

    cam = Camera.default()
    for name in ("tissue_lift", "needle_pickup"):
        tr = make_trajectory(name, builtin_tool, cam, 90, 30.0, seed=0)
        jaw = q_model_to_dvrk(tr.q)[:, 2]
        k = int(np.argmax(jaw))
        assert jaw[k] > 0.45 and jaw[-1] < 0.1 and 0 < k < 80, name
        tip = tr.T_camera_tooltip(builtin_tool)[:, :3, 3]
        assert tip[-1, 2] < tip[int(0.5 * 89), 2] - 0.004, f"{name}: no lift towards the camera"


def test_table_from_trajectory(builtin_tool):
    from surgipose.synth import make_trajectory

    tr = make_trajectory("random", builtin_tool, Camera.default(), 10, 25.0, seed=1)
    tab = tr.to_table(builtin_tool)
    assert np.allclose(tab.time_s, np.arange(10) / 25.0)
    assert np.allclose(tab.T_camera_shaft, tr.T_camera_shaft)


def _write_fake_recording(tmp_path, n=300, rate=100.0):
    """A recording in the jhu-kinematiccalibdvrk derived CSV format (far off-axis, like the real one)."""
    from scipy.spatial.transform import Rotation

    t = 1.6e9 + np.arange(n) / rate
    cp = tmp_path / "rec__PSM2_measured_cp.csv"
    js = tmp_path / "rec__PSM2_measured_js.csv"
    with open(cp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["bag_time_s", "header_stamp_s", "frame_id", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"])
        for k in range(n):
            s = k / rate
            r = Rotation.from_rotvec([0.3 + 0.2 * math.sin(s), -0.4, 1.0 + 0.1 * s]).as_quat()
            w.writerow([t[k], t[k], "ECM", 0.2 + 0.01 * math.sin(2 * s), -0.07 + 0.005 * s, 0.12, *r])
    with open(js, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["bag_time_s", "header_stamp_s", "pos_outer_yaw", "pos_outer_pitch", "pos_outer_insertion",
                    "pos_outer_roll", "pos_outer_wrist_pitch", "pos_outer_wrist_yaw"])
        for k in range(n):
            s = k / rate
            w.writerow([t[k], t[k], 0, 0, 0.15, 0, 0.3 * math.sin(s), -0.2 + 0.1 * s])
    return cp, js


def _check_replay(model, tr, rec):
    from surgipose.joints import q_model_to_dvrk

    t = tr.times + tr.info["start_s"]
    d = q_model_to_dvrk(tr.q)
    assert np.allclose(d[:, 0], np.clip(np.interp(t, rec["t"], rec["pitch"]), -1.39626, 1.39626), atol=1e-9)
    assert np.allclose(d[:, 1], np.clip(np.interp(t, rec["t"], rec["yaw"]), -1.39626, 1.39626), atol=1e-9)
    assert tr.in_limits(model).all()
    # the recorded motion is kept up to one rigid change of frame: relative rotations are identical,
    # tip displacements are the recorded ones times motion_scale
    from scipy.spatial.transform import Rotation, Slerp

    T_ct = tr.T_camera_tooltip(model)
    Trec = rec["T_ecm_tooltip"]
    Rrec = Slerp(rec["t"], Rotation.from_matrix(Trec[:, :3, :3]))(t).as_matrix()
    prec = np.stack([np.interp(t, rec["t"], Trec[:, i, 3]) for i in range(3)], 1)
    rel_cam = np.einsum("ji,njk->nik", T_ct[0, :3, :3], T_ct[:, :3, :3])
    rel_rec = np.einsum("ji,njk->nik", Rrec[0], Rrec)
    assert np.allclose(rel_cam, rel_rec, atol=1e-6)
    dcam = np.linalg.norm(T_ct[:, :3, 3] - T_ct[0, :3, 3], axis=1)
    drec = np.linalg.norm(prec - prec[0], axis=1)
    assert np.allclose(dcam, tr.info["motion_scale"] * drec, atol=1e-7)
    assert drec.max() > 0.002
    assert 0 < tr.info["motion_scale"] <= 1.0


def test_replay_fake_recording(builtin_tool, tmp_path):
    from surgipose.synth import SynthError, load_dvrk_recording, make_trajectory

    cp, js = _write_fake_recording(tmp_path)
    cam = Camera.default()
    tr = make_trajectory("replay", builtin_tool, cam, 60, 30.0, seed=0, replay_csv=cp)
    assert len(tr) == 60
    _check_replay(builtin_tool, tr, load_dvrk_recording(cp))
    uv = tr.tooltip_pixels(builtin_tool, cam)
    assert (uv >= 0).all() and (uv[:, 0] < cam.width).all() and (uv[:, 1] < cam.height).all()
    # 300 samples at 100 Hz = 2.99 s -> 90 frames at 30 fps when all are asked for
    assert len(make_trajectory("replay", builtin_tool, cam, None, 30.0, replay_csv=cp)) == 90
    os.remove(js)
    with pytest.raises(SynthError, match="measured_js"):
        make_trajectory("replay", builtin_tool, cam, 10, 30.0, replay_csv=cp)
    bad = tmp_path / "bad_measured_cp.csv"
    bad.write_text("a,b\n1,2\n3,4\n")
    with pytest.raises(SynthError, match="bad_measured_cp.csv"):
        make_trajectory("replay", builtin_tool, cam, 10, 30.0, replay_csv=bad)


def test_replay_real_dvrk_recording(builtin_tool):
    from surgipose.synth import load_dvrk_recording, make_trajectory

    cp = need_shared(BENCH / "jhu-kinematiccalibdvrk/derived/pitch_exp_traj_01_test_cropped__PSM2_measured_cp.csv")
    cam = Camera.default()
    tr = make_trajectory("replay", builtin_tool, cam, 90, 30.0, seed=2, replay_csv=cp, start_s=3.0)
    assert len(tr) == 90
    _check_replay(builtin_tool, tr, load_dvrk_recording(cp))


# ----------------------------------------------------------------------------- noise


def test_noisy_mask_seeded_and_plausible():
    from surgipose.synth import MaskNoise, noisy_mask

    m = np.zeros((120, 160), bool)
    cv2.ellipse(m.view(np.uint8), (80, 60), (40, 18), 30, 0, 360, 1, -1)
    outs = [noisy_mask(m, np.random.default_rng([0, k]))[0] for k in range(20)]
    again = [noisy_mask(m, np.random.default_rng([0, k]))[0] for k in range(20)]
    assert all(np.array_equal(a, b) for a, b in zip(outs, again))
    assert all(set(np.unique(o)) <= {0, 255} for o in outs)
    ious = [iou(o > 0, m) for o in outs]
    assert sum(i < 0.999 for i in ious) >= 18                      # nearly always imperfect
    assert np.median(ious) > 0.85
    bad = [noisy_mask(m, np.random.default_rng(k), cfg=MaskNoise(p_bad=1.0))[1] for k in range(8)]
    assert all(b.startswith("bad:") for b in bad)


# ----------------------------------------------------------------------------- video


def _small_cam():
    return Camera(np.array([[230.0, 0, 80.5], [0, 230.0, 58.0], [0, 0, 1]]), W, H)


def test_render_video_outputs(builtin_tool, tmp_path):
    import av

    from surgipose.camera_io import load_camera
    from surgipose.synth import SynthScene, render_video
    from surgipose.table import read_csv

    cam = _small_cam()
    res = render_video(tmp_path / "v", builtin_tool, cam, "needle_pickup", 8, 24.0, seed=3)
    out = tmp_path / "v"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["video.mp4", "masks", "masks_noisy", "parts", "camera.yaml", "gt.csv", "meta.json", "masks_noisy.csv"])
    with av.open(str(out / "video.mp4")) as c:
        st = c.streams.video[0]
        assert st.codec_context.name == "h264" and st.codec_context.pix_fmt == "yuv420p"
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 8 and frames[0].shape == (H, W, 3)
    tab = read_csv(out / "gt.csv")
    tr = res["trajectory"]
    assert np.allclose(tab.time_s, np.arange(8) / 24.0)
    assert np.allclose(tab.T_camera_shaft, tr.T_camera_shaft, atol=1e-9) and np.allclose(tab.q, tr.q)
    assert np.allclose(load_camera(out / "camera.yaml").K, cam.K)
    assert json.loads((out / "meta.json").read_text())["frames"] == 8
    with SynthScene(builtin_tool, cam) as sc:
        for k in (0, 7):
            m = cv2.imread(str(out / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert m.dtype == np.uint8 and set(np.unique(m)) <= {0, 255}
            fr = sc.render(tr.T_camera_shaft[k], tr.q[k])
            assert np.array_equal(m > 0, fr.mask)
            assert np.array_equal(cv2.imread(str(out / "parts" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED), fr.parts)
            # the video frame shows the tool where the mask says (metal / dark shaft vs reddish tissue)
            hsv_tool = frames[k][fr.mask].astype(float)
            hsv_bg = frames[k][~fr.mask].astype(float)
            assert (hsv_bg[:, 0] - hsv_bg[:, 2]).mean() > (hsv_tool[:, 0] - hsv_tool[:, 2]).mean() + 20
            nm = cv2.imread(str(out / "masks_noisy" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert set(np.unique(nm)) <= {0, 255}
    log = (out / "masks_noisy.csv").read_text().splitlines()
    assert log[0] == "frame,mask_noise" and len(log) == 9
    # deterministic: same seed -> same ground truth and masks
    render_video(tmp_path / "w", builtin_tool, cam, "needle_pickup", 8, 24.0, seed=3)
    assert (out / "gt.csv").read_bytes() == (tmp_path / "w" / "gt.csv").read_bytes()
    for k in range(8):
        for d in ("masks", "masks_noisy"):
            assert (out / d / f"{k:06d}.png").read_bytes() == (tmp_path / "w" / d / f"{k:06d}.png").read_bytes()


def test_render_video_interrupted_leaves_no_partial_output(builtin_tool, tmp_path, monkeypatch):
    from surgipose.synth import SynthScene, render_video

    cam = _small_cam()
    out = tmp_path / "v"
    orig = SynthScene.render
    calls = {"n": 0}

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return orig(self, *a, **k)

    monkeypatch.setattr(SynthScene, "render", failing)
    with pytest.raises(KeyboardInterrupt):
        render_video(out, builtin_tool, cam, "random", 6, 30.0, tissue=False)
    assert list(out.iterdir()) == []           # no video.mp4, no table, no staging folder
    # an interrupted re-run over a complete output leaves that output untouched
    monkeypatch.setattr(SynthScene, "render", orig)
    render_video(out, builtin_tool, cam, "random", 4, 30.0, seed=1, tissue=False)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    calls["n"] = 0
    monkeypatch.setattr(SynthScene, "render", failing)
    with pytest.raises(KeyboardInterrupt):
        render_video(out, builtin_tool, cam, "random", 6, 30.0, seed=2, tissue=False)
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert before == after and len(list((out / "masks").iterdir())) == 4


# ----------------------------------------------------------------------------- dataset


def _load(p):
    with np.load(p) as d:
        return {k: d[k] for k in d.files}


def test_dataset_small_resumable(builtin_tool, tmp_path):
    from surgipose.synth import DatasetConfig, SynthError, generate_dataset

    cam = Camera(np.array([[120.0, 0, 47.5], [0, 120.0, 35.5], [0, 0, 1]]), 96, 72)
    cfg = DatasetConfig(n_canonical=2, n_configs=2, views=2, seed=5, max_points=300)
    out = tmp_path / "ds"
    r = generate_dataset(out, builtin_tool, cam, cfg, workers=1, progress=False)
    assert r["rendered"] == r["total"] == 6
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["counts"]["samples"] == 6
    rows = (out / "samples.csv").read_text().splitlines()
    assert len(rows) == 7
    qs = []
    for row in rows[1:]:
        kind, c, v, npz, rgb, mask = row.split(",")
        d = _load(out / npz)
        assert np.allclose(d["T_camera_world"] @ d["T_world_camera"], np.eye(4), atol=1e-9)
        assert np.allclose(d["K"], cam.K)
        m = cv2.imread(str(out / mask), cv2.IMREAD_UNCHANGED) > 0
        assert cv2.imread(str(out / rgb)).shape == (72, 96, 3)
        assert np.array_equal(m, d["parts"] > 0) and m.sum() > 50
        assert 0 < len(d["points"]) <= 300
        uv = cam.project(d["points"].astype(float))
        assert np.allclose(uv, d["points_uv"], atol=2e-3) and m[d["points_uv"][:, 1], d["points_uv"][:, 0]].all()
        assert 0.06 - 0.02 < np.linalg.norm(d["T_world_camera"][:3, 3]) < 0.15 + 0.03
        q = d["q"]
        if kind == "canonical":
            assert np.all(q == 0)
        else:
            assert builtin_tool.spec.limits.contains(q) and q[1] - q[2] >= 0
            qs.append(tuple(q))
    assert len(set(qs)) == 2                     # two configurations, the same q in both of their views
    # resume: delete one sample, rerun -> only it is rendered, identical to before
    victim = out / "configs" / "000001" / "01.npz"
    before = _load(victim)
    os.remove(victim)
    (out / "configs" / "000001" / ".tmp-123-01.npz").write_bytes(b"partial")
    r2 = generate_dataset(out, builtin_tool, cam, cfg, workers=1, progress=False)
    assert r2["rendered"] == 1
    after = _load(victim)
    assert all(np.array_equal(before[k], after[k]) for k in before)
    assert not (out / "configs" / "000001" / ".tmp-123-01.npz").exists()
    with pytest.raises(SynthError, match="elevation"):
        DatasetConfig(elevation_deg=(-89.0, 30.0))
    with pytest.raises(SynthError, match="manifest.json"):
        generate_dataset(out, builtin_tool, cam, DatasetConfig(n_canonical=2, n_configs=2, views=2, seed=6),
                         workers=1, progress=False)


def test_dataset_two_workers_match_one(builtin_tool, tmp_path):
    from surgipose.synth import DatasetConfig, generate_dataset

    cam = Camera(np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), 64, 48)
    cfg = DatasetConfig(n_canonical=1, n_configs=3, views=1, seed=1, max_points=100)
    generate_dataset(tmp_path / "a", builtin_tool, cam, cfg, workers=1, progress=False)
    r = generate_dataset(tmp_path / "b", builtin_tool, cam, cfg, workers=2, progress=False)
    assert r["rendered"] == 4
    for row in (tmp_path / "a" / "samples.csv").read_text().splitlines()[1:]:
        npz = row.split(",")[3]
        a, b = _load(tmp_path / "a" / npz), _load(tmp_path / "b" / npz)
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_collision_checker(builtin_tool):
    from surgipose.synth import CollisionChecker, DatasetConfig
    from surgipose.synth.dataset import sample_config

    chk = CollisionChecker(builtin_tool)
    assert chk(np.array([0.0, -0.1, 0.1]))               # jaw < 0: the jaws interpenetrate
    assert not chk(np.array([0.0, 0.3, -0.3]))
    assert chk(np.array([-3.0, -2.8, -3.2]))             # wrist folded back: a jaw inside the shaft
    cfg = DatasetConfig(seed=2)
    for i in range(30):
        q = sample_config(builtin_tool, cfg, i, chk)
        assert builtin_tool.spec.limits.contains(q) and not chk(q)


# ----------------------------------------------------------------------------- CLI


def test_cli_video_and_errors(tmp_path, capsys):
    from surgipose.cli import main

    out = tmp_path / "cli"
    rc = main(["synth", "video", "--out", str(out), "--frames", "3", "--width", "96", "--height", "72",
               "--fx", "140", "--trajectory", "random", "--seed", "2"])
    assert rc == 0
    assert (out / "video.mp4").is_file() and len(list((out / "masks").iterdir())) == 3
    capsys.readouterr()
    assert main(["synth", "video", "--out", str(tmp_path / "x"), "--trajectory", "replay",
                 "--replay-csv", str(tmp_path / "missing_measured_cp.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing_measured_cp.csv" in err and "not found" in err and "\n" not in err
    assert main(["synth", "video", "--out", str(tmp_path / "y"), "--width", "95", "--height", "72", "--frames", "2"]) == 2
    assert "even" in capsys.readouterr().err
    assert main(["synth", "dataset", "--out", str(tmp_path / "z"), "--tool", str(tmp_path / "nope.urdf")]) == 2
    assert "nope.urdf" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() or not (tmp_path / "x" / "video.mp4").exists()
