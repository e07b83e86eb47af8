"""Coarse estimator on MuJoCo renders of the built-in tool (random realistic first frames)."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


@pytest.fixture(scope="module")
def setup(builtin_tool):
    from surgipose.camera import Camera
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer

    return builtin_tool, PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool)), Camera.default()


def _frames(model, cam, n, seed):
    from bench_refine import random_state
    from surgipose.synth.scene import SynthScene

    rng = np.random.default_rng(seed)
    out = []
    with SynthScene(model, cam) as sc:
        for _ in range(n):
            Tg, qg = random_state(model, cam, rng)
            out.append((Tg, qg, sc.render(Tg, qg)))
    return out


def test_mask_line_of_a_border_clipped_band():
    """A straight band entering through the bottom border at 45 deg: the principal axis of its
    pixels leans toward the border (the clipped wedge); the edge line must not."""
    import cv2
    from surgipose.coarse import mask_geometry

    H, W = 480, 640
    m = np.zeros((H, W), np.uint8)
    d = np.array([1.0, -1.0]) / math.sqrt(2)          # toward the tip (up and right)
    n = np.array([-d[1], d[0]])
    p0, p1 = np.array([100.0, 560.0]), np.array([330.0, 330.0])
    poly = np.array([p0 + 45 * n, p1 + 45 * n, p1 - 45 * n, p0 - 45 * n]).round().astype(np.int32)
    cv2.fillPoly(m, [poly], 1)
    far, ax, width, c = mask_geometry(m > 0)
    assert math.degrees(math.acos(np.clip(ax @ d, -1, 1))) < 0.5
    assert abs((c - p1) @ n) < 1.5                    # on the centre line
    assert abs(width - 90) < 3                        # measured across the band, not along the border
    assert np.linalg.norm(far - p1) < 70


def test_line_hypotheses_lie_on_the_shaft_line_and_cover_the_truth(setup):
    from surgipose.coarse import CoarseConfig, line_hypotheses, mask_geometry

    model, _, cam = setup
    cfg = CoarseConfig()
    near = []
    for Tg, qg, fr in _frames(model, cam, 6, seed=3):
        Ts, qs = line_hypotheses(model, cam, fr.mask, cfg)
        assert len(Ts) > 1000 and model.spec.limits.contains(qs).all()
        # every shaft axis lies in the plane back-projected from the mask's shaft line
        _, ax, _, c = mask_geometry(fr.mask)
        Kinv = np.linalg.inv(cam.K)
        nrm = np.cross(Kinv @ np.r_[c, 1.0], Kinv @ np.r_[c + 50 * ax, 1.0])
        nrm /= np.linalg.norm(nrm)
        assert np.abs(Ts[:, :3, 2] @ nrm).max() < 1e-9
        assert np.abs(Ts[:, :3, 3] @ nrm).max() < 1e-9
        assert (Ts[:, 2, 3] > 0).all()
        tips = np.einsum("bij,bj->bi", Ts[:, :3, :3], model.fk_numpy(qs)["tooltip"][:, :3, 3]) + Ts[:, :3, 3]
        tip_g = (Tg @ model.fk_numpy(qg)["tooltip"])[:3, 3]
        shaft = np.degrees(np.arccos(np.clip(Ts[:, :3, 2] @ Tg[:3, 2], -1, 1)))
        near.append(float(np.min(np.linalg.norm(tips - tip_g, axis=1) * 1e3 + shaft)))
    # measured: 2.7-9.2 (mm + deg) but for a steep, short shaft stub whose straightest edges are the wrist's
    assert sum(x < 10 for x in near) >= 5, near


def test_turned_line_hypotheses_lie_on_the_turned_line(setup):
    """The coarse retry's hypotheses (``turn_deg``): every shaft axis in the plane back-projected from
    the mask's shaft line turned by that angle about its point, none in the untouched line's."""
    from surgipose.coarse import CoarseConfig, line_hypotheses, mask_geometry

    model, _, cam = setup
    _, _, fr = _frames(model, cam, 1, seed=3)[0]
    _, ax, _, c = mask_geometry(fr.mask)
    Kinv = np.linalg.inv(cam.K)

    def normal(a):
        n = np.cross(Kinv @ np.r_[c, 1.0], Kinv @ np.r_[c + 50 * a, 1.0])
        return n / np.linalg.norm(n)

    t = math.radians(30.0)
    turned = np.array([math.cos(t) * ax[0] - math.sin(t) * ax[1], math.sin(t) * ax[0] + math.cos(t) * ax[1]])
    Ts, _ = line_hypotheses(model, cam, fr.mask, CoarseConfig(), turn_deg=30.0)
    assert len(Ts) > 1000
    assert np.abs(Ts[:, :3, 2] @ normal(turned)).max() < 1e-9 and np.abs(Ts[:, :3, 3] @ normal(turned)).max() < 1e-9
    assert np.abs(Ts[:, :3, 2] @ normal(ax)).max() > 0.1


def test_coarse_retries_a_poor_winner_with_turned_lines(setup, monkeypatch):
    """A winner costing more than retry_cost is searched again with the line turned by each of
    retry_turns_deg in order, until one costs under good_cost; the lowest cost wins, the hypotheses
    are counted over all searches. A good first winner, the paper mode or no turns: one search."""
    import surgipose.coarse as co

    model, r, cam = setup
    mask = np.zeros((cam.height, cam.width), bool)
    mask[200:260, 300:400] = True
    calls = []

    def once(renderer, model_, camera, m, image, cfg, fine, turn):
        calls.append(turn)
        loss = {0.0: first, 30.0: 0.009, -30.0: 0.002, 90.0: 0.001}[turn]
        return co.CoarseResult(np.eye(4) * (1 + turn), np.zeros(3), loss, 0.9, 100, 0.0, None)

    monkeypatch.setattr(co, "_coarse_once", once)
    for first, cfg, want, win in [
            (0.02, co.CoarseConfig(), [0.0, 30.0, -30.0], -30.0),             # stops at the first good one
            (0.007, co.CoarseConfig(), [0.0, 30.0, -30.0], -30.0),
            (0.008, co.CoarseConfig(retry_turns_deg=(30.0,)), [0.0, 30.0], 0.0),   # the first stays: lower
            (0.005, co.CoarseConfig(), [0.0], 0.0),                            # good enough: no retry
            (0.02, co.CoarseConfig(mode="paper"), [0.0], 0.0),
            (0.02, co.CoarseConfig(retry_turns_deg=()), [0.0], 0.0)]:
        calls.clear()
        res = co.coarse_estimate(r, model, cam, mask, None, cfg)
        assert calls == want and res.n_hypotheses == 100 * len(want)
        assert res.T_camera_shaft[0, 0] - 1 == win          # the search it came from
        assert res.loss == (first if win == 0.0 else 0.002)


def test_coarse_single_frame(setup):
    from surgipose.coarse import CoarseConfig, coarse_estimate

    model, r, cam = setup
    Tg, qg, fr = _frames(model, cam, 1, seed=11)[0]
    res = coarse_estimate(r, model, cam, fr.mask, fr.rgb, CoarseConfig())
    assert res.iou > 0.8                          # silhouette explained (accuracy: the slow basin test)
    assert res.n_hypotheses > 300 and np.isfinite(res.T_camera_shaft).all()
    assert model.spec.limits.contains(res.q)
    with pytest.raises(ValueError):
        coarse_estimate(r, model, cam, np.zeros_like(fr.mask), None)


@pytest.mark.slow
def test_coarse_basin_rate(setup):
    """Right basin (tool tip < 5 mm and shaft axis < 5 deg) on most random first frames."""
    from bench_refine import errors
    from surgipose.coarse import CoarseConfig, coarse_estimate

    model, r, cam = setup
    ok = 0
    frames = _frames(model, cam, 12, seed=5)
    for Tg, qg, fr in frames:
        res = coarse_estimate(r, model, cam, fr.mask, fr.rgb, CoarseConfig())
        e = errors(model, res.T_camera_shaft, res.q, Tg, qg)
        ok += e["tip_mm"] < 5 and e["shaft_deg"] < 5
    assert ok >= 0.75 * len(frames), ok          # measured: 19/20 on the bench (seed 100)


def _open_jaw_frame(setup):
    """A random-video frame's shaft pose with an open jaw_2 (dVRK (-36.5, -36.1, 42.1) deg), its cone
    silhouette as the mask, the default CoarseConfig and the crop windows -> (model, renderer, camera,
    T, q, mask, cfg, windows)."""
    from surgipose.coarse import CoarseConfig
    from surgipose.crop import make_views
    from surgipose.joints import q_dvrk_to_model
    from surgipose.render.base import RenderSettings

    model, r, cam = setup
    Tg, _, _ = _frames(model, cam, 1, seed=11)[0]
    qg = q_dvrk_to_model(np.radians([-36.5, -36.1, 42.1]))
    mask = r.render(torch_t(Tg), torch_t(qg), torch_t(cam.K), (cam.height, cam.width),
                    RenderSettings(want_rgb=False, want_parts=False, want_depth=False)).alpha[0].numpy() > 0.5
    cfg = CoarseConfig()
    _, _, wins = make_views(cam, mask, None, cfg.refine_size, cfg.full_size)
    return model, r, cam, Tg, qg, mask, cfg, wins


def test_joint_scan_finds_a_jaw_between_the_grid_points(setup):
    """At the true shaft pose, a jaw the 25-degree grid misses (the open jaw_2 of a random-video frame,
    dVRK (-36.5, -36.1, 42.1) deg, whose nearest grid point ranked 7th-11th) is found by scanning each
    joint alone from a start with that jaw closed; from the truth itself the scan moves at most a step."""
    from dataclasses import replace

    from surgipose.coarse import _joint_scan, score
    from surgipose.crop import make_observation

    model, r, cam, Tg, qg, mask, cfg, wins = _open_jaw_frame(setup)
    w = replace(cfg.weights, rgb=0.0)
    obs, K, _ = make_observation(cam, mask, None, wins[-1], cfg.joint_size, torch_t(Tg).dtype)
    start = qg.copy()
    start[2] = qg[1]                                    # jaw_2 closed onto jaw_1: 42 deg off
    c0 = float(score(r, obs, K, torch_t(Tg)[None], torch_t(start)[None], w)[0])
    q = _joint_scan(r, model, K, obs, Tg, start, c0, cfg, w)
    assert q is not None and model.spec.limits.contains(q)
    assert np.degrees(np.abs(q - qg)).max() <= cfg.scan_step_deg / 2 + 1e-6
    ct = float(score(r, obs, K, torch_t(Tg)[None], torch_t(qg)[None], w)[0])
    q2 = _joint_scan(r, model, K, obs, Tg, qg, ct, cfg, w)     # from the truth: at most a step's rounding
    assert q2 is None or np.degrees(np.abs(q2 - qg)).max() <= cfg.scan_step_deg
    assert _joint_scan(r, model, K, obs, Tg, start, c0, replace(cfg, scan_rounds=0), w) is None


def test_jaw_scan_frees_a_stuck_jaw_and_leaves_the_truth(setup):
    """jaw_scan (the tracker's search for a jaw stuck on its own local minimum): from a start with one
    jaw 30 deg off and the others right, it returns that jaw within half a scan step of the truth and
    the others as they were; from the truth it returns None (nothing scores 2 % better)."""
    from surgipose.coarse import jaw_scan

    model, r, cam, Tg, qg, mask, cfg, wins = _open_jaw_frame(setup)
    for j in (1, 2):
        start = qg.copy()
        start[j] += np.radians(30.0) if j == 1 else np.radians(-30.0)
        assert model.spec.limits.contains(start)
        qs = jaw_scan(r, model, cam, mask, wins[-1], Tg, start, cfg)
        assert qs is not None and qs.shape[1:] == (3,) and 1 <= len(qs) <= 3
        q = qs[0]                                       # best first
        assert model.spec.limits.contains(q)
        assert np.degrees(abs(q[j] - qg[j])) <= cfg.scan_step_deg / 2 + 1e-6
        others = [k for k in range(3) if k != j]
        np.testing.assert_allclose(q[others], start[others])
    assert jaw_scan(r, model, cam, mask, wins[-1], Tg, qg, cfg) is None


def test_jaw_scan_turns_both_jaws_together(setup):
    """A jaw pair at the wrong yaw (both jaws 30 deg off, the opening right), which no one jaw's turn
    reaches without opening the pair: jaw_scan's yaw line returns the yaw within half a scan step, the
    opening and the wrist pitch as they were."""
    from surgipose.coarse import jaw_scan
    from surgipose.joints import q_model_to_dvrk

    model, r, cam, Tg, qg, mask, cfg, wins = _open_jaw_frame(setup)
    start = qg + np.radians([0.0, 30.0, 30.0])
    assert model.spec.limits.contains(start)
    qs = jaw_scan(r, model, cam, mask, wins[-1], Tg, start, cfg)
    assert qs is not None
    d = np.degrees(q_model_to_dvrk(qs[0]) - q_model_to_dvrk(qg))      # (pitch, yaw, jaw)
    assert abs(d[1]) <= cfg.scan_step_deg / 2 + 1e-6
    np.testing.assert_allclose(np.degrees(q_model_to_dvrk(qs[0]))[[0, 2]], np.degrees(q_model_to_dvrk(start))[[0, 2]])


def torch_t(x):
    import torch

    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def test_pitch_swaps_keep_the_distal_links_in_place(setup):
    from surgipose.coarse import pitch_swaps

    model, _, cam = setup
    Tg, qg, _ = _frames(model, cam, 1, seed=4)[0]
    sw = pitch_swaps(model, Tg, qg, np.radians([-30.0, 20.0, 170.0]))
    assert len(sw) == 2                                # 170 deg leaves the pitch limits
    fk0 = model.fk_numpy(qg)
    for (T, q), d in zip(sw, np.radians([-30.0, 20.0])):
        assert q[0] == pytest.approx(qg[0] - d) and np.allclose(q[1:], qg[1:])
        fk = model.fk_numpy(q)
        np.testing.assert_allclose(T @ fk["tooltip"], Tg @ fk0["tooltip"], atol=1e-12)
        ang = math.degrees(math.acos(np.clip(T[:3, 2] @ Tg[:3, 2], -1, 1)))
        assert ang == pytest.approx(abs(math.degrees(d)), abs=1e-6)      # the shaft did turn


def test_cascade_scores_rescore_each_cells_best_at_full_size(setup):
    """The prescore keeps each cell's ``prescore_keep`` best (at the small size) and gives them their
    full-size score exactly; with it off, every hypothesis has its full-size score.  The full-size
    winner survives the prescore on these frames (what the search needs of it)."""
    from dataclasses import replace

    import torch
    from surgipose.coarse import CoarseConfig, _cascade_scores, _cells, line_hypotheses
    from surgipose.crop import make_views

    model, r, cam = setup
    cfg = CoarseConfig()
    sw = replace(cfg.weights, rgb=0.0)
    for _, _, fr in _frames(model, cam, 2, seed=5):
        Ts, qs = line_hypotheses(model, cam, fr.mask, cfg)
        win = make_views(cam, fr.mask, None, cfg.refine_size, cfg.full_size)[2][0]
        cell = _cells(Ts)
        full = _cascade_scores(r, cam, fr.mask, None, win, Ts, qs, cell, replace(cfg, prescore_size=0), sw,
                               torch.float32)
        assert np.isfinite(full).all()
        cas = _cascade_scores(r, cam, fr.mask, None, win, Ts, qs, cell, replace(cfg, prescore_keep=5), sw,
                              torch.float32)
        kept = np.isfinite(cas)
        np.testing.assert_allclose(cas[kept], full[kept], rtol=1e-6)
        assert np.bincount(cell[kept], minlength=cell.max() + 1).max() <= 5
        assert (np.bincount(cell[kept], minlength=cell.max() + 1) >= np.minimum(np.bincount(cell), 1)).all()
        assert 0.02 < kept.mean() < 0.2
        assert kept[np.argmin(full)]
