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


def test_shaft_axis_from_mask_edges(setup):
    from surgipose.coarse import shaft_from_mask

    model, _, cam = setup
    errs = []
    for Tg, qg, fr in _frames(model, cam, 6, seed=3):
        sh = shaft_from_mask(fr.mask, cam, model.shaft_radius)
        if sh is not None:
            errs.append(math.degrees(math.acos(np.clip(sh[1] @ Tg[:3, 2], -1, 1))))
    assert len(errs) >= 4
    assert np.median(errs) < 8.0, errs          # a sign or geometry bug gives tens of degrees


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
    assert ok >= 0.75 * len(frames), ok          # measured: 18/20 and 32/40 on the bench (seeds 100, 7)
