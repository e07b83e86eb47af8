"""Round-cone renderer: numba == torch (values and gradients), FD gradients for pose and joints,
exactness for the built-in tool, crop intrinsics, refinement and bad input."""

import numpy as np
import pytest
import torch

from surgipose.camera import Camera, crop_image
from surgipose.geometry import axis_angle_to_matrix
from surgipose.render.fit import get_primitives, mesh_mask, random_views
from surgipose.render.primitives import PrimitiveRenderer, render_torch


@pytest.fixture(scope="module")
def tool():
    from surgipose.tool import builtin_lnd

    return builtin_lnd()


def _views(tool, n, size, seed):
    v = random_views(tool, n, size, seed)
    return (torch.tensor(np.stack([x[0] for x in v])), torch.tensor(np.stack([x[1] for x in v])),
            torch.tensor(np.stack([x[2] for x in v])))


def test_numba_matches_torch_values_and_gradients(tool):
    from surgipose.render._numba_kernels import render_numba

    prims = get_primitives(tool)
    T, q, K = _views(tool, 3, 40, seed=3)
    r = PrimitiveRenderer(tool, prims, "torch")
    a, b, ra, rb = r.primitives_camera(T, q)
    leaves = [a.detach().requires_grad_(), b.detach().requires_grad_(),
              ra.expand(3, -1).detach().clone().requires_grad_(), rb.expand(3, -1).detach().clone().requires_grad_()]
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    col, part = torch.tensor(prims.color), torch.as_tensor(prims.part)
    g = torch.Generator().manual_seed(0)
    wts = [torch.randn(3, 40, 40, generator=g), torch.randn(3, 4, 40, 40, generator=g), torch.randn(3, 40, 40, 3, generator=g)]
    outs, grads = {}, {}
    for name, fn in [("torch", render_torch), ("numba", render_numba)]:
        for x in leaves:
            x.grad = None
        o = fn(*leaves, K, f, col, part, 40, 40, 0.7, 5e-4)
        sum((oo * w).sum() for oo, w in zip(o[:3], wts)).backward()
        outs[name] = [x.detach() for x in o]
        grads[name] = [x.grad.clone() for x in leaves]
    assert outs["torch"][0].max() > 0.9                      # the tool is in view
    np.testing.assert_allclose(outs["numba"][0], outs["torch"][0], atol=2e-4)
    np.testing.assert_allclose(outs["numba"][2], outs["torch"][2], atol=2e-3)
    np.testing.assert_allclose(outs["numba"][1], outs["torch"][1], atol=3e-2)
    for gn, gt in zip(grads["numba"], grads["torch"]):
        scale = float(gt.abs().max())
        assert scale > 0
        assert float((gn - gt).abs().max()) < 1e-3 * scale


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_pose_and_joint_gradients_match_finite_differences(tool, backend):
    prims = get_primitives(tool)
    r = PrimitiveRenderer(tool, prims, backend)
    T, q, K = _views(tool, 1, 32, seed=7)
    g = torch.Generator().manual_seed(1)
    W = torch.randn(1, 32, 32, generator=g, dtype=torch.float64)

    def loss(x):
        R = axis_angle_to_matrix(x[:3]) @ T[0, :3, :3]
        Tn = torch.eye(4, dtype=torch.float64)
        Tn[:3, :3] = R
        Tn[:3, 3] = T[0, :3, 3] + x[3:6]
        o = r.render(Tn[None], (q[0] + x[6:9])[None], K, (32, 32))
        return (o.alpha * W).sum()   # silhouette: smooth in the state (colour uses a depth-ordered choice)

    x0 = torch.zeros(9, dtype=torch.float64, requires_grad=True)
    l0 = loss(x0)
    l0.backward()
    ga = x0.grad.numpy()
    steps = [2e-5] * 3 + [1e-6] * 3 + [2e-5] * 3
    fd = np.zeros(9)
    for i in range(9):
        e = torch.zeros(9, dtype=torch.float64)
        e[i] = steps[i]
        with torch.no_grad():
            fd[i] = (float(loss(e)) - float(loss(-e))) / (2 * steps[i])
    for grp in (slice(0, 3), slice(3, 6), slice(6, 9)):      # rotation, translation, joints
        scale = np.abs(fd[grp]).max()
        assert scale > 0
        np.testing.assert_allclose(ga[grp], fd[grp], atol=0.05 * scale)


def test_fused_numba_path_matches_torch_with_signed_joint_map():
    """The numba path (numpy FK + hand-written chain rule through the joint screws) against torch
    autograd, for every output, on a tool whose joint map flips and offsets joints."""
    import copy

    from surgipose.render.base import RenderSettings
    from surgipose.tool import builtin_lnd
    from surgipose.tool.model import JointMapping

    tool = builtin_lnd()
    tool = copy.copy(tool)
    jm = tool.spec.joint_map
    spec = copy.copy(tool.spec)
    spec.joint_map = {"wrist_pitch": JointMapping(jm["wrist_pitch"].urdf_joint, -1.0, 0.1),
                      "jaw_1": JointMapping(jm["jaw_1"].urdf_joint, 1.0, -0.05), "jaw_2": jm["jaw_2"]}
    tool.spec = spec
    tool._urdf_to_canon = {m.urdf_joint: (i, m) for i, m in enumerate(spec.joint_map[n] for n in
                                                                      ("wrist_pitch", "jaw_1", "jaw_2"))}
    tool._cache = {}
    prims = get_primitives(builtin_lnd())
    T, q, K = _views(tool, 2, 40, seed=5)
    g = torch.Generator().manual_seed(2)
    wts = [torch.randn(2, 40, 40, generator=g), torch.randn(2, 4, 40, 40, generator=g),
           torch.randn(2, 40, 40, 3, generator=g), torch.randn(2, 40, 40, generator=g) * 20]
    for use, tol in (([0, 1, 2], 2e-3), ([3], 5e-2)):
        # depth at the fringe is a ratio of faint coverages, which the numba path culls below
        # sigmoid(-16): its gradient agrees to a few per cent, the other outputs' to 0.2 %
        res = {}
        for backend in ("torch", "numba"):
            Tp, qp = T.clone().requires_grad_(), q.clone().requires_grad_()
            o = PrimitiveRenderer(tool, prims, backend).render(Tp, qp, K, (40, 40), RenderSettings())
            outs = [o.alpha, o.part_alpha, o.rgb, o.depth]
            sum((outs[i] * wts[i]).sum() for i in use).backward()
            res[backend] = ([x.detach() for x in outs], Tp.grad, qp.grad)
        assert res["torch"][0][0].max() > 0.9
        for xn, xt in zip(res["numba"][0], res["torch"][0]):
            assert float((xn - xt).abs().max()) < 3e-2
        for gn, gt in zip(res["numba"][1:], res["torch"][1:]):
            scale = float(gt.abs().max())
            assert scale > 0 and float((gn - gt).abs().max()) < tol * scale, (use, float((gn - gt).abs().max()) / scale)
    # alpha-only output (the scoring path) equals the full path's alpha
    with torch.no_grad():
        r = PrimitiveRenderer(tool, prims, "numba")
        a1 = r.render(T, q, K, (40, 40), RenderSettings(want_rgb=False, want_parts=False, want_depth=False)).alpha
        a2 = r.render(T, q, K, (40, 40)).alpha
    assert float((a1 - a2).abs().max()) < 1e-9


def test_builtin_primitives_are_the_mesh(tool):
    """The built-in tool's analytic model and its tessellated mesh give the same silhouette."""
    r = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    for Tn, qn, Kn in random_views(tool, 4, 96, seed=11):
        m = mesh_mask(tool, Tn, qn, Kn, 96, 96, max_faces=None)
        a = r.render(torch.tensor(Tn)[None], torch.tensor(qn)[None], torch.tensor(Kn)[None], (96, 96)).alpha[0].numpy() > 0.5
        iou = (m & a).sum() / (m | a).sum()
        assert iou > 0.93, iou


def test_crop_intrinsics_are_exact():
    cam = Camera.default()
    p = np.array([[0.004, -0.003, 0.08]])
    uv = cam.project(p)[0]
    img = np.zeros((cam.height, cam.width), np.float32)
    img[int(round(uv[1])), int(round(uv[0]))] = 1.0
    x0, y0, side, S = float(np.floor(uv[0]) - 20), float(np.floor(uv[1]) - 30), 64.0, 128
    c = cam.crop(x0, y0, side, side, S)
    out = crop_image(img, x0, y0, side, side, S, "linear")
    uv_c = c.project(p)[0]
    ys, xs = np.nonzero(out > 0)
    cen = np.array([np.average(xs, weights=out[ys, xs]), np.average(ys, weights=out[ys, xs])])
    # the delta sits at the rounded pixel; map that pixel through the crop formula and compare
    expect = (np.round(uv) - [x0, y0] + 0.5) * (S / side) - 0.5
    np.testing.assert_allclose(cen, expect, atol=0.3)
    np.testing.assert_allclose(uv_c, (uv - [x0, y0] + 0.5) * (S / side) - 0.5, atol=1e-9)


def _scene(tool):
    cam = Camera.default()
    d = np.array([0.7, -0.5, 0.6])
    z = d / np.linalg.norm(d)
    x = np.cross([0, 1.0, 0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = [0.0, 0.0, 0.09]
    q = np.array([0.3, 0.4, -0.1])
    return cam, T, q


def test_mask_pixels_equal_nonzero():
    from surgipose.crop import mask_pixels

    rng = np.random.default_rng(0)
    for shape in ((480, 640), (7, 3), (1, 9)):
        m = rng.random(shape) < 0.3
        for got, want in zip(mask_pixels(m), np.nonzero(m)):
            assert got.dtype == want.dtype and np.array_equal(got, want)
    empty = mask_pixels(np.zeros((4, 5), bool))
    assert all(len(a) == 0 for a in empty)


def test_observation_crops_equal_the_crop_of_the_whole_image():
    """make_observation resamples only the window's part of the mask and image (with a margin for
    the interpolation taps): the same crops as from the whole image, for windows inside, across the
    border, smaller and larger than the crop size, and wholly outside."""
    from surgipose.crop import distal_window, make_observation

    rng = np.random.default_rng(0)
    cam = Camera.default()
    img = rng.random((cam.height, cam.width, 3)).astype(np.float32)
    mask = rng.random((cam.height, cam.width)) > 0.5
    for win in [(100.3, 50.7, 80.2, 80.2), (-30.5, -20.2, 100.0, 100.0), (600.5, 440.1, 90.0, 90.0),
                (10.0, 10.0, 30.0, 30.0), (-500.0, -500.0, 100.0, 100.0), (0.0, 0.0, 640.0, 640.0),
                distal_window(mask)]:
        for size in (64, 128):
            o, _, _ = make_observation(cam, mask, img, win, size)
            x0, y0, w, h = win
            np.testing.assert_array_equal(o.mask.numpy(), crop_image(mask.astype(np.float32), x0, y0, w, h, size))
            np.testing.assert_array_equal(o.rgb.numpy(), crop_image(img, x0, y0, w, h, size))


def test_refine_recovers_offset_and_reports(tool):
    from surgipose.crop import distal_window, make_observation
    from surgipose.refine import RefineConfig, refine

    cam, Tgt, qgt = _scene(tool)
    mask = mesh_mask(tool, Tgt, qgt, cam.K, cam.height, cam.width, max_faces=None)
    obs, Kc, _ = make_observation(cam, mask, None, distal_window(mask), 96)
    r = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    T0 = Tgt.copy()
    T0[:3, 3] += [0.002, -0.0015, 0.002]
    cfg = RefineConfig(max_iters=50)
    res = refine(r, tool, Kc, obs, torch.tensor(T0)[None].float(), torch.tensor(qgt)[None].float(), cfg)
    err0 = np.linalg.norm(T0[:3, 3] - Tgt[:3, 3])
    err = np.linalg.norm(res.T_camera_shaft[0, :3, 3].double().numpy() - Tgt[:3, 3])
    assert err < 0.35 * err0, (err, err0)
    assert res.history.shape[1] == 1 and res.iterations[0] >= 1
    assert res.reason[0] in ("converged", "max_iters") and res.ok[0]
    assert tool.spec.limits.contains(res.q[0].double().numpy())


def test_refine_bad_input(tool):
    from surgipose.objective import Observation
    from surgipose.refine import RefineError, refine

    r = PrimitiveRenderer(tool, get_primitives(tool), "torch")
    K = torch.tensor(Camera.default().crop(0, 0, 64, 64, 32).K).float()
    T = torch.eye(4)[None]
    T[0, 2, 3] = 0.08
    q = torch.zeros(1, 3)
    full = torch.zeros(32, 32)
    full[10:20, 10:20] = 1
    with pytest.raises(RefineError, match="empty mask"):
        refine(r, tool, K, Observation(torch.zeros(32, 32)), T, q)
    with pytest.raises(RefineError, match="differ in size"):
        refine(r, tool, K, Observation(full, torch.zeros(16, 16, 3)), T, q)
    Tn = T.clone()
    Tn[0, 0, 3] = float("nan")
    with pytest.raises(RefineError, match="NaN"):
        refine(r, tool, K, Observation(full), Tn, q)
    Tb = T.clone()
    Tb[0, 2, 3] = -0.05
    with pytest.raises(RefineError, match="behind the camera"):
        refine(r, tool, K, Observation(full), Tb, q)


@pytest.mark.parametrize("w_rgb", [0.0, 0.3])
def test_gauss_newton_kernel_matches_autograd_and_finite_differences(tool, w_rgb):
    """The one-pass normal equations (JtJ, Jtr, cost) used by Levenberg-Marquardt: Jtr equals the
    autograd gradient of cost / 2 (silhouette and colour), the cost equals the rendered residuals,
    and for the (smooth) silhouette residuals JtJ equals the finite-difference J^T J."""
    from surgipose.refine import _apply
    from surgipose.render.base import RenderSettings

    r = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    T, q, K = random_views(tool, 1, 48, seed=3)[0]
    rng = np.random.default_rng(0)
    mask = (rng.random((48, 48)) > 0.5).astype(float)
    tgt = rng.random((48, 48, 3)) * mask[..., None]
    valid = np.ones((48, 48))
    valid[:5] = 0
    ws = 0.7
    st = RenderSettings(sigma_px=0.7)

    def resid(x):
        Tn, qn = _apply(torch.tensor(T), torch.tensor(q), x[None])
        o = r.render(Tn, qn, torch.tensor(K)[None], (48, 48), st)
        v = torch.tensor(valid)
        parts = [(ws * v * (o.alpha[0] - torch.tensor(mask))).ravel()]
        if w_rgb:
            parts.append((w_rgb * v[..., None] * (o.rgb[0] - torch.tensor(tgt))).ravel())
        return torch.cat(parts)

    JtJ, Jtr, cost, alpha = r.gauss_newton(T, q, K, mask, tgt if w_rgb else None, valid, ws, w_rgb, True)
    x = torch.zeros(9, dtype=torch.float64, requires_grad=True)
    res = resid(x)
    (0.5 * (res @ res)).backward()
    assert cost == pytest.approx(float((res @ res).detach()), rel=1e-9)
    np.testing.assert_allclose(Jtr, x.grad.numpy(), rtol=1e-6, atol=1e-6 * np.abs(Jtr).max())
    assert alpha.max() > 0.9
    if not w_rgb:
        h = [1e-6] * 3 + [1e-7] * 3 + [1e-6] * 3
        with torch.no_grad():
            J = torch.stack([(resid(torch.eye(9, dtype=torch.float64)[k] * h[k])
                              - resid(-torch.eye(9, dtype=torch.float64)[k] * h[k])) / (2 * h[k]) for k in range(9)], 1)
        np.testing.assert_allclose(JtJ, (J.T @ J).numpy(), rtol=1e-5, atol=1e-6 * np.abs(JtJ).max())
    # cost-only pass (the LM trial step) gives the same cost
    assert r.gauss_newton(T, q, K, mask, tgt if w_rgb else None, valid, ws, w_rgb, False)[2] == pytest.approx(cost)


def test_lm_joint_prior_holds_joints(tool):
    """LMConfig.w_prior_q pulls the joints toward q_ref: a huge weight keeps them, none lets the
    image move them back toward the truth."""
    from surgipose.crop import make_views
    from surgipose.refine import LMConfig, refine_lm

    cam, Tgt, qgt = _scene(tool)
    mask = mesh_mask(tool, Tgt, qgt, cam.K, cam.height, cam.width, max_faces=None)
    Ks, obs, _ = make_views(cam, mask, None, 128, 96)
    q0 = qgt + np.array([0.0, 0.12, -0.12])
    free = refine_lm(tool_renderer(tool), tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0), LMConfig(max_iters=8))
    held = refine_lm(tool_renderer(tool), tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0),
                     LMConfig(max_iters=8, w_prior_q=1e3))
    assert np.abs(free.q[0].numpy() - qgt).max() < 0.05
    assert np.abs(held.q[0].numpy() - q0).max() < 0.01
    # without the final terms (the tracker's start and cost-only calls): the same fit, no terms
    bare = refine_lm(tool_renderer(tool), tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0), LMConfig(max_iters=8),
                     terms=False)
    assert bare.terms == {} and "hard_iou" in free.terms
    assert torch.equal(bare.T_camera_shaft, free.T_camera_shaft) and torch.equal(bare.q, free.q)
    assert torch.equal(bare.loss, free.loss) and np.array_equal(bare.history, free.history)
    # the hard IoU alone (the tracker's fits): the same fit and IoU, which is the render's against the mask
    iou = refine_lm(tool_renderer(tool), tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0), LMConfig(max_iters=8),
                    terms="iou")
    assert set(iou.terms) == {"hard_iou"} and {"hard_iou", "silhouette", "mask_mse"} <= set(free.terms)
    assert torch.equal(iou.terms["hard_iou"], free.terms["hard_iou"]) and torch.equal(iou.q, free.q)
    assert float(iou.terms["hard_iou"][0]) > 0.9
    with pytest.raises(ValueError, match="terms"):
        refine_lm(tool_renderer(tool), tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0), LMConfig(max_iters=1),
                  terms="IoU")
    # ... computed in numpy (objective.hard_iou_arrays, which hard_iou_of calls): soft edges, a validity mask
    # (float or bool), none
    from surgipose.objective import Observation, hard_iou_arrays, hard_iou_of

    rng = np.random.default_rng(3)
    a, m = rng.uniform(0, 1, (2, 40, 50))
    v = (rng.uniform(0, 1, (40, 50)) > 0.2).astype(float)
    for valid in (v, v > 0.5, None):
        sel = np.ones_like(m, bool) if valid is None else np.asarray(valid) > 0.5
        ref = ((a > 0.5) & (m > 0.5) & sel).sum() / (((a > 0.5) | (m > 0.5)) & sel).sum()
        o = Observation(torch.from_numpy(m), None, None if valid is None else torch.from_numpy(valid))
        assert hard_iou_arrays(a, m, np.ones_like(m) if valid is None else valid) == hard_iou_of(torch.from_numpy(a), o)
        assert hard_iou_of(torch.from_numpy(a), o) == pytest.approx(ref, abs=1e-15)


@pytest.mark.parametrize("renderer", ["cones", "mesh"])
def test_lm_normal_is_the_information_at_its_result(tool, renderer):
    """refine_lm(normal=True): the image's normal equations and cost at the final state, exactly what
    smooth.view_information computes there (the tracker writes the rows' sd columns and the smoother's
    information from it), also with priors (left out of it) and a mask offset; without ``normal`` a fit
    that ends at its iteration limit has none (its last state's equations were never computed)."""
    from surgipose.crop import make_views
    from surgipose.refine import LMConfig, refine_lm
    from surgipose.render.mesh import MeshRenderer
    from surgipose.smooth import view_information

    cam, Tgt, qgt = _scene(tool)
    mask = mesh_mask(tool, Tgt, qgt, cam.K, cam.height, cam.width, max_faces=None)
    Ks, obs, _ = make_views(cam, mask, None, 128, 64)
    r = tool_renderer(tool) if renderer == "cones" else MeshRenderer(tool)
    T0 = Tgt.copy()
    T0[:3, 3] += [4e-4, -3e-4, 1e-3]
    q0 = qgt + np.array([0.05, 0.1, -0.08])
    for lm in (LMConfig(max_iters=3, tol=0.0), LMConfig(max_iters=3, tol=0.0, w_prior_q=0.5, w_prior_rot=0.2),
               LMConfig(max_iters=3, tol=0.0, offset_prior=0.1)):
        res = refine_lm(r, tool, Ks, obs, torch.tensor(T0), torch.tensor(q0), lm, terms=False, normal=True)
        assert res.normal is not None and res.reason[0] == "max_iters"
        H, c = view_information(r, res.T_camera_shaft[0].numpy(), res.q[0].numpy(), Ks, obs, lm.render.sigma_px,
                                lm.render.depth_tau, lm.offset_prior)
        assert np.array_equal(res.normal[0], H) and res.normal[1] == c
        assert np.abs(H).max() > 0 and c > 0
        # the same fit without it
        plain = refine_lm(r, tool, Ks, obs, torch.tensor(T0), torch.tensor(q0), lm, terms=False)
        assert torch.equal(plain.T_camera_shaft, res.T_camera_shaft) and torch.equal(plain.q, res.q)
        assert plain.normal is None


def test_lm_max_tries_bounds_the_rejected_steps(tool):
    """LMConfig.max_tries: an iteration tries at most that many damped steps; where none lowers the
    cost the fit ends "converged" at its start.  A renderer whose every state but the start costs more
    draws the start once (both crops) and then exactly max_tries steps; one that lowers the cost on
    the last allowed try is taken."""
    from surgipose.crop import make_views
    from surgipose.refine import LMConfig, refine_lm

    cam, Tgt, qgt = _scene(tool)
    mask = mesh_mask(tool, Tgt, qgt, cam.K, cam.height, cam.width, max_faces=None)
    Ks, obs, _ = make_views(cam, mask, None, 128, 96)
    r = tool_renderer(tool)
    T0, q0 = Tgt.copy(), qgt + np.array([0.0, 0.1, -0.1])

    class Worse:
        """Every state after the start costs 1 more than it does (its steps are rejected) until the
        call ``good_from`` on."""
        has_gauss_newton, calls, good_from = True, 0, 10 ** 9

        def gauss_newton(self, *a, **k):
            Worse.calls += 1
            JtJ, Jtr, cost, alpha = r.gauss_newton(*a, **k)
            bad = len(Ks) < Worse.calls < Worse.good_from
            return JtJ, Jtr, cost + (1.0 if bad else 0.0), alpha

    for tries in (1, 3, 6):
        Worse.calls, Worse.good_from = 0, 10 ** 9
        out = refine_lm(Worse(), tool, Ks, obs, torch.tensor(T0), torch.tensor(q0),
                        LMConfig(max_iters=5, tol=0.0, max_tries=tries))
        assert out.reason[0] == "converged" and out.iterations[0] == 1
        assert Worse.calls == len(Ks) * (1 + tries)
        assert np.array_equal(out.T_camera_shaft[0].numpy(), T0) and np.allclose(out.q[0].numpy(), q0)
        # the same fit whose last allowed try improves: it moves on (and the joints toward the truth)
        Worse.calls, Worse.good_from = 0, len(Ks) * tries + 1
        out = refine_lm(Worse(), tool, Ks, obs, torch.tensor(T0), torch.tensor(q0),
                        LMConfig(max_iters=1, tol=0.0, max_tries=tries))
        assert Worse.calls == len(Ks) * (1 + tries)
        assert np.abs(out.q[0].numpy() - qgt).max() < np.abs(q0 - qgt).max()


def test_lm_rotation_prior_holds_the_rotation(tool):
    """LMConfig.w_prior_rot pulls the shaft rotation toward the start's: none lets the image turn a
    start 0.06 rad off back to the truth, a huge weight keeps it, a middling one lands in between and
    pays for it in image cost; the reported loss is the image cost alone (the prior is not in it)."""
    from surgipose.crop import make_views
    from surgipose.geometry import rotation_angle, rotvec_to_matrix
    from surgipose.refine import LMConfig, refine_lm

    cam, Tgt, qgt = _scene(tool)
    mask = mesh_mask(tool, Tgt, qgt, cam.K, cam.height, cam.width, max_faces=None)
    Ks, obs, _ = make_views(cam, mask, None, 128, 96)
    T0 = Tgt.copy()
    T0[:3, :3] = rotvec_to_matrix(np.array([0.03, -0.04, 0.03])) @ Tgt[:3, :3]
    r = tool_renderer(tool)
    out = {w: refine_lm(r, tool, Ks, obs, torch.tensor(T0), torch.tensor(qgt), LMConfig(max_iters=10, w_prior_rot=w))
           for w in (0.0, 0.03, 1e3)}
    to_gt = {w: float(rotation_angle(o.T_camera_shaft[0].numpy()[:3, :3], Tgt[:3, :3])) for w, o in out.items()}
    to_start = {w: float(rotation_angle(o.T_camera_shaft[0].numpy()[:3, :3], T0[:3, :3])) for w, o in out.items()}
    assert to_gt[0.0] < 0.01 and to_start[1e3] < 0.003
    assert to_start[0.0] > to_start[0.03] + 0.01 and to_start[0.03] > to_start[1e3] + 0.01
    loss = {w: float(o.loss[0]) for w, o in out.items()}
    assert loss[0.0] < loss[0.03] < loss[1e3]
    held = out[0.03]
    img = refine_lm(r, tool, Ks, obs, held.T_camera_shaft[0], held.q[0], LMConfig(max_iters=0))
    assert float(held.loss[0]) == pytest.approx(float(img.loss[0]), rel=1e-9)


def test_lm_holds_the_jaws_at_contact(tool):
    """LMConfig.jaw_min (default 0: the jaws touch): a silhouette of jaws squeezed past contact
    (interpenetrating, jaw -0.25 rad) pulls a fit without the floor below 0, never one with it (single
    and batched LM); the floor is the model's limit when it is lower than that."""
    from surgipose.crop import make_views
    from surgipose.joints import q_dvrk_to_model, q_model_to_dvrk
    from surgipose.refine import LMConfig, fit_limits, refine_lm, refine_lm_batch

    cam, Tgt, _ = _scene(tool)
    qs = q_dvrk_to_model(np.array([0.3, 0.2, -0.25]))
    mask = mesh_mask(tool, Tgt, qs, cam.K, cam.height, cam.width, max_faces=None)
    Ks, obs, _ = make_views(cam, mask, None, 128, 96)
    q0 = q_dvrk_to_model(np.array([0.3, 0.2, -0.1]))       # (held: projected to contact first)
    r = tool_renderer(tool)
    free_cfg, held_cfg = LMConfig(max_iters=10, jaw_min=None), LMConfig(max_iters=10)
    free = refine_lm(r, tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0), free_cfg)
    held = refine_lm(r, tool, Ks, obs, torch.tensor(Tgt), torch.tensor(q0), held_cfg)
    assert q_model_to_dvrk(free.q[0].numpy())[2] < -0.2
    assert q_model_to_dvrk(held.q[0].numpy())[2] >= -1e-9
    _, qb, _ = refine_lm_batch(r, tool, Ks, obs, Tgt[None], q0[None], held_cfg)
    assert q_model_to_dvrk(qb[0])[2] >= -1e-9
    assert fit_limits(tool, held_cfg).jaw[0] == 0.0
    assert fit_limits(tool, free_cfg) == tool.spec.limits
    assert fit_limits(tool, LMConfig(jaw_min=-1.0)) == tool.spec.limits


def tool_renderer(tool):
    return PrimitiveRenderer(tool, get_primitives(tool), "numba")


def test_batched_gauss_newton_matches_one_state_at_a_time(tool):
    """PrimitiveRenderer.gauss_newton_batch: row b is gauss_newton of state b (the per-state Jacobian
    blocks of the batch must not mix states)."""
    r = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    T, q, K = _views(tool, 3, 40, seed=5)
    T, q, K = T.numpy(), q.numpy(), K[0].numpy()
    mask = np.zeros((40, 40))
    mask[10:30, 12:26] = 1.0
    valid = np.ones((40, 40))
    JtJ, Jtr, cost, alpha = r.gauss_newton_batch(T, q, K, mask, None, valid, 0.1, 0.0)
    assert JtJ.shape == (3, 9, 9) and Jtr.shape == (3, 9) and cost.shape == (3,)
    for b in range(3):
        a1, g1, c1, al1 = r.gauss_newton(T[b], q[b], K, mask, None, valid, 0.1, 0.0)
        np.testing.assert_allclose(JtJ[b], a1, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(Jtr[b], g1, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(cost[b], c1, rtol=1e-12)
        np.testing.assert_allclose(alpha[b], al1, atol=1e-12)
    assert np.abs(JtJ[0] - JtJ[1]).max() > 1e-6 * np.abs(JtJ[0]).max()     # the states differ


def test_batched_lm_refines_each_hypothesis_on_its_own(tool):
    """refine_lm_batch: near starts converge; a start behind the camera is reported (inf), not
    refined; each hypothesis ends where it ends when refined alone."""
    from surgipose.crop import make_views
    from surgipose.geometry import rotvec_to_matrix
    from surgipose.refine import LMConfig, refine_lm_batch

    cam, Tgt, qgt = _scene(tool)
    mask = mesh_mask(tool, Tgt, qgt, cam.K, cam.height, cam.width, max_faces=None)
    Ks, obs, _ = make_views(cam, mask, None, 128, 96)
    rng = np.random.default_rng(2)
    T0, q0 = [], []
    for _ in range(3):
        T = Tgt.copy()
        T[:3, :3] = rotvec_to_matrix(rng.normal(size=3) * 0.03) @ T[:3, :3]
        T[:3, 3] += rng.normal(size=3) * 7e-4
        T0.append(T)
        q0.append(qgt + rng.normal(size=3) * 0.05)
    behind = Tgt.copy()
    behind[2, 3] = -0.05
    T0, q0 = np.array(T0 + [behind]), np.array(q0 + [qgt])
    r = tool_renderer(tool)
    cfg = LMConfig(max_iters=15)
    T, q, cost = refine_lm_batch(r, tool, Ks, obs, T0, q0, cfg)
    tip = lambda T_, q_: (T_ @ tool.fk_numpy(q_)["tooltip"])[:3, 3]
    for b in range(3):
        assert np.linalg.norm(tip(T[b], q[b]) - tip(Tgt, qgt)) < 3e-4
        assert np.linalg.norm(tip(T0[b], q0[b]) - tip(Tgt, qgt)) > 5e-4      # they did move
    assert np.isinf(cost[3]) and np.allclose(T[3], behind)
    T1, q1, c1 = refine_lm_batch(r, tool, Ks, obs, T0[1:2], q0[1:2], cfg)
    np.testing.assert_allclose(T1[0], T[1], atol=1e-9)
    np.testing.assert_allclose(c1[0], cost[1], rtol=1e-9)


def test_fused_silhouette_scores_equal_the_loss_of_the_render(tool):
    """The coarse scoring's one-pass kernel (no images stored) gives the pixel-averaged loss that
    ``loss_terms`` / ``total_loss`` give for the render (1 - soft IoU and the squared difference, over
    the valid pixels, both weights), with and without the tail cut and a valid map; and
    ``coarse.score`` takes it."""
    from dataclasses import replace

    from surgipose.coarse import score
    from surgipose.objective import LossWeights, Observation, loss_terms, total_loss
    from surgipose.render.base import RenderSettings

    r = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    T, q, K = _views(tool, 24, 40, seed=11)
    rng = np.random.default_rng(3)
    ref = r.render(T[5], q[5], K[5], (40, 40)).alpha[0]
    mask = torch.tensor(np.roll(ref.numpy() > 0.5, 2, axis=1), dtype=torch.float64)   # a mask near some renders
    valid = torch.tensor(rng.uniform(size=(40, 40)) > 0.2)
    w = LossWeights(rgb=0.0, silhouette=0.7, mask_mse=1.3)
    for tail in (0.0, 1e-3):
        st = RenderSettings(want_rgb=False, want_parts=False, want_depth=False, tail=tail)
        for v in (None, valid):
            obs = Observation(mask, valid=v)
            want = total_loss(loss_terms(r.render(T, q, K, (40, 40), st), obs, w), w)
            got = r.silhouette_scores(T, q, K, mask, v, w.silhouette, w.mask_mse, st)
            np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-10, atol=1e-12)
            assert float(want.max() - want.min()) > 0.1               # the states differ: not a constant
        np.testing.assert_allclose(score(r, obs, K, T, q, w, tail=tail).numpy(), got.numpy(), rtol=0, atol=0)
    torch_r = PrimitiveRenderer(tool, get_primitives(tool), "torch")    # no fused kernel: the render path
    w0 = replace(w, mask_mse=0.0)
    np.testing.assert_allclose(score(torch_r, Observation(mask), K[:4], T[:4], q[:4], w0).numpy(),
                               r.silhouette_scores(T[:4], q[:4], K[:4], mask, None, 0.7, 0.0).numpy(), rtol=1e-5)


def test_silhouette_batch_path_and_tail_cut(tool):
    """Silhouette-only renders of many states (the coarse scoring: a kernel parallel over the batch)
    equal one state at a time and the full render's silhouette; ``RenderSettings.tail`` drops only coverage below it, and is refused
    with colour outputs or a gradient."""
    from surgipose.render.base import RenderSettings

    r = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    T, q, K = _views(tool, 20, 40, seed=8)
    P = len(r._posed_consts()[2])
    for tail in (0.0, 1e-3):
        st = RenderSettings(want_rgb=False, want_parts=False, want_depth=False, tail=tail)
        batch = r.render(T, q, K, (40, 40), st).alpha              # 20 states: the batch-parallel kernel
        for b in (0, 7, 19):
            one = r.render(T[b:b + 1], q[b:b + 1], K[b:b + 1], (40, 40), st).alpha[0]   # the row-parallel one
            np.testing.assert_array_equal(batch[b].numpy(), one.numpy())
        if tail == 0.0:
            full = batch
    # the silhouette-only kernels (primitive by primitive along a row) draw the coverage that the
    # pixel-by-pixel pass with depth, parts and colour draws
    np.testing.assert_allclose(full.numpy(), r.render(T, q, K, (40, 40), RenderSettings()).alpha.numpy(), rtol=0, atol=1e-12)
    d = (batch - full).abs()
    assert 0.0 < float(d.max()) <= P * 1e-3            # each primitive's dropped tail is below 1e-3
    assert float(((full > 0.5) != (batch > 0.5)).float().mean()) < 1e-3     # the same hard silhouettes
    with pytest.raises(ValueError, match="silhouette alone"):
        r.render(T[:2], q[:2], K[:2], (40, 40), RenderSettings(want_parts=False, want_depth=False, tail=1e-3))
    Tg = T[:2].clone().requires_grad_()
    a = r.render(Tg, q[:2], K[:2], (40, 40), RenderSettings(want_rgb=False, want_parts=False, want_depth=False,
                                                               tail=1e-3)).alpha
    with pytest.raises(ValueError, match="no gradient"):
        a.sum().backward()
