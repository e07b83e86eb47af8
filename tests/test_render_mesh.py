"""Exact-mesh renderer: coverage against an independent rasteriser, edge-sampling derivatives against
finite differences (known shapes and the articulated tool, pose and each joint), the Gauss-Newton
pass against autograd, culling, the contour term, refinement, and bad input."""

import math

import numpy as np
import pytest
import torch
import trimesh

from surgipose.geometry import axis_angle_to_matrix
from surgipose.render import _mesh_kernels as mk
from surgipose.render.base import RenderSettings
from surgipose.render.fit import get_primitives, mesh_mask, random_views
from surgipose.render.mesh import MeshRenderer, MeshSet, _edge_faces, _edges_with_opposites, _face_edges, signed_distance
from surgipose.render.primitives import PrimitiveRenderer

SIL = RenderSettings(want_parts=False, want_rgb=False, want_depth=False)


@pytest.fixture(scope="module")
def tool():
    from surgipose.tool import builtin_lnd

    return builtin_lnd()


@pytest.fixture(scope="module")
def mesh(tool):
    return MeshRenderer(tool)


def _render(r, T, q, K, size, settings=SIL):
    return r.render(torch.as_tensor(T)[None], torch.as_tensor(q)[None], torch.as_tensor(K), (size, size), settings)


def _shape_area(V, F, t, S, K, H, grad=False):
    """Coverage sum of a rigid mesh translated by t, and (grad) its analytic derivative w.r.t. t."""
    E, O, _ = _edges_with_opposites(F)
    vl = np.zeros(len(V), np.int64)
    Tc = np.zeros((1, 3, 4))
    Tc[0, :, :3] = np.eye(3)
    Tc[0, :, 3] = t
    X, uvz, xyz = np.empty((len(V), 3)), np.empty((len(V), 3)), np.empty((len(V), 3))
    mk.transform(V, vl, Tc, K, S, X, uvz, xyz)
    buf = np.zeros((H * S, H * S), np.uint8)
    one = np.ones(1, np.uint8)
    mk.raster(uvz, F, np.zeros(len(F), np.uint8), np.array([0, len(F)]), one, H, H, S, buf,
              np.zeros((H * S, H * S)), np.zeros((H * S, H * S), np.int64))
    cov = np.zeros((H, H))
    mk.coverage(buf, H, H, S, cov)
    if not grad:
        return cov.sum()
    tw = np.zeros((1, 9, 6))
    tw[0, 3:6, 3:6] = np.eye(3)
    pix, Js, geo = np.empty(200000, np.int64), np.empty((200000, 9)), np.empty((200000, 5))
    fe, fes = _face_edges(F, E)
    w, fs = np.empty(len(F), np.int8), np.empty(len(F), np.int8)
    mk.face_signs(xyz, F, np.zeros(len(F), np.uint8), np.array([0, len(F)]), one, w, fs)
    ef, efs = _edge_faces(fe, fes, len(E))
    n = mk.edge_samples(uvz, X, vl, E, O, fs, ef, mk.edge_folds(O, efs), np.array([0, len(E)]), one, buf, H, H, S,
                        K[0, 0], K[1, 1], tw, pix, Js, geo)
    return cov.sum(), Js[:n, 3:6].sum(0)


def test_coverage_is_the_exact_area():
    """A finely tessellated sphere covers the area of its exact image to 0.2 % (S = 4)."""
    m = trimesh.creation.icosphere(5, 0.005)
    V, F = np.ascontiguousarray(m.vertices), np.ascontiguousarray(m.faces, dtype=np.int64)
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    exact = math.pi * (300.0 * 0.005) ** 2 / (0.06 ** 2 - 0.005 ** 2)
    assert _shape_area(V, F, np.array([0.0003, -0.0002, 0.06]), 4, K, 128) == pytest.approx(exact, rel=2e-3)


@pytest.mark.parametrize("shape", ["sphere", "cylinder", "box"])
def test_outline_derivative_of_known_shapes(shape):
    m = {"sphere": trimesh.creation.icosphere(3, 0.005), "cylinder": trimesh.creation.cylinder(0.004, 0.03, sections=32),
         "box": trimesh.creation.box((0.01, 0.006, 0.02))}[shape]
    m.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 0.3, 0.2]))
    V, F = np.ascontiguousarray(m.vertices), np.ascontiguousarray(m.faces, dtype=np.int64)
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    t0 = np.array([0.001, -0.002, 0.06])
    area, g = _shape_area(V, F, t0, 4, K, 128, grad=True)
    if shape == "sphere":        # d(pi r^2 f^2 / z^2)/dz = -2 area / z (and ~0 sideways)
        assert g[2] == pytest.approx(-2 * area / t0[2], rel=0.02)
    for k in range(3):           # central differences of the finely supersampled coverage
        h = np.zeros(3)
        h[k] = 2e-5
        fd = (_shape_area(V, F, t0 + h, 16, K, 128) - _shape_area(V, F, t0 - h, 16, K, 128)) / 4e-5
        scale = np.abs(g).max()
        assert abs(g[k] - fd) < 0.04 * scale, (k, g, fd)


def test_coverage_matches_independent_rasteriser_and_cones(tool, mesh):
    prim = PrimitiveRenderer(tool, get_primitives(tool), "numba")
    for T, q, K in random_views(tool, 4, 96, seed=5):
        a = _render(mesh, T, q, K, 96).alpha[0].numpy()
        ref = mesh_mask(tool, T, q, K, 96, 96, max_faces=None, supersample=8)
        assert ref.sum() > 300
        # every pixel clearly inside / outside agrees; only edge pixels may differ
        assert not (ref & (a < 0.25)).any() and not (~ref & (a > 0.75)).any()
        assert ((a > 0.5) != ref).sum() < 0.025 * ref.sum()     # edge pixels (the reference is inclusive)
        # the built-in tool is made of round cones: the analytic model draws the same silhouette
        c = _render(prim, T, q, K, 96, RenderSettings(sigma_px=0.35, want_parts=False, want_rgb=False,
                                                       want_depth=False)).alpha[0].numpy()
        assert ((a > 0.5) & (c > 0.5)).sum() / ((a > 0.5) | (c > 0.5)).sum() > 0.985


def _drawn_cells(r, uvz, vis, H):
    """Every drawn triangle filled (the z-buffer pass's raster, cell by cell)."""
    ms = r.meshes
    buf = np.zeros((H * r.S, H * r.S), np.uint8)
    cells = (H * r.S, H * r.S)
    mk.raster(uvz, ms.faces, ms.face_cull, ms.chunk_faces, vis, H, H, r.S, buf, np.zeros(cells),
              np.zeros(cells, np.int64))
    return buf


@pytest.mark.parametrize("which", ["builtin", "dvrk_model"])
def test_silhouette_fill_from_the_outline_equals_drawing_every_triangle(tool, mesh, which):
    """The silhouette pass fills cells from the winding of the drawn triangles' boundary chain: the
    same cells as filling each triangle, with and without back-face culling, for crops that see the
    whole tool, part of it (chunks outside the crop: the chain still holds their outlines, which wind
    around none of its cells) or that cut through the camera plane (triangles behind it not drawn);
    the accumulator is left zero for the next call.  Two crops of one state share the signs and the
    chain (the tracker's whole-mask and distal crops): the second crop's cells are its own.
    The dvrk_model LND's CAD meshes add open, non-manifold and degenerate triangles."""
    if which == "dvrk_model":
        from conftest import LND_2026, need_shared
        from surgipose.tool import load_tool

        tool = load_tool(str(need_shared(LND_2026)))
        mesh = MeshRenderer(tool)
    ms = mesh.meshes
    nocull = MeshRenderer(tool, MeshSet(**{**ms.__dict__, "face_cull": np.zeros_like(ms.face_cull)}))
    rng = np.random.default_rng(11)
    n_part = n_near = 0
    for k, (T, q, K) in enumerate(random_views(tool, 24, 64, seed=31)):
        T, K = np.array(T, float), np.array(K, float)
        K0 = K.copy()
        if k % 3 == 1:
            K[:2, 2] += rng.uniform(-50, 50, 2)           # off centre: part of the tool outside the crop
        if k % 3 == 2:
            T[2, 3] = rng.uniform(-0.01, 0.01)             # the camera plane through the tool
        for r in (mesh, nocull):
            X, uvz, xyz, tw, vis = r._pose(T, np.asarray(q, float), K, 64, 64)
            n_part += k % 3 == 1 and vis.sum() < len(vis)
            n_near += k % 3 == 2 and bool((uvz[:, 2] <= mk.ZNEAR).any())
            buf, _, _, cov, fs = r._raster(uvz, xyz, vis, 64, 64, False)
            ref = _drawn_cells(r, uvz, vis, 64)
            np.testing.assert_array_equal(buf, ref)
            state = (T.tobytes(), np.asarray(q, float).tobytes())
            K2 = K0 * np.array([[0.5], [0.5], [1.0]])       # the same state at half scale first, then this crop
            K2[:2, 2] += 9.0
            a = r._pose(T, np.asarray(q, float), K2, 48, 48)
            r._raster(a[1], a[2], a[4], 48, 48, False, state)
            assert r._topo[0] == state
            X, uvz, xyz, tw, vis = r._pose(T, np.asarray(q, float), K, 64, 64)
            shared = r._raster(uvz, xyz, vis, 64, 64, False, state)
            np.testing.assert_array_equal(shared[0], ref)
            # the area signs are the same where both crops' coordinates make them clear of rounding (a
            # sign that is clear in one crop is the true sign in both: the crops scale and shift the image)
            both = (shared[4] != 0) & (fs != 0)
            np.testing.assert_array_equal(shared[4][both], fs[both])
            assert both.sum() >= 0.999 * len(fs[fs != 0])
            assert not r._fill_scratch[(64, 64)][0].any() and not r._chain[0].any()
            # the outline candidates' fold test from the area signs is the geometric one (opposite
            # vertices on one side of the projected edge, which the kernel computes where a sign is 0,
            # not clear of rounding) on every manifold edge in front of the camera
            i, j, k1, k2 = ms.edges[:, 0], ms.edges[:, 1], ms.opp[:, 0], ms.opp[:, 1]
            man = (k2 >= 0) & (uvz[i, 2] > mk.ZNEAR) & (uvz[j, 2] > mk.ZNEAR)
            i, j, k1, k2 = i[man], j[man], k1[man], k2[man]
            d = uvz[j, :2] - uvz[i, :2]
            side = lambda k: d[:, 0] * (uvz[k, 1] - uvz[i, 1]) - d[:, 1] * (uvz[k, 0] - uvz[i, 0])
            ef, efs = ms.edge_face[man], ms.edge_face_sign[man].astype(int)
            np.testing.assert_array_equal(r._edge_fold[man], efs[:, 0] * efs[:, 1])   # what the kernel reads
            assert not r._edge_fold[ms.opp[:, 1] < 0].any()
            signed = (fs[ef] != 0).all(1)
            folds_off = fs[ef[:, 0]].astype(int) * fs[ef[:, 1]] * efs[:, 0] * efs[:, 1] < 0
            np.testing.assert_array_equal((side(k1) * side(k2) < 0)[signed], folds_off[signed])
            assert signed.sum() >= 0.98 * len(signed)
    assert n_part > 4 and n_near > 4
    T, q, K = random_views(tool, 1, 64, seed=32)[0]
    T = np.array(T, float)
    T[1, 3] = np.nan                                   # a broken state draws nothing (nor garbage rows)
    X, uvz, xyz, tw, vis = mesh._pose(T, np.asarray(q, float), np.asarray(K, float), 64, 64)
    assert not mesh._raster(uvz, xyz, vis, 64, 64, False)[0].any() and not _drawn_cells(mesh, uvz, vis, 64).any()
    assert ms.face_edge.shape == ms.faces.shape      # every triangle edge is in the edge list (both ways)
    e = ms.edges[ms.face_edge]
    a, b = ms.faces, ms.faces[:, [1, 2, 0]]
    np.testing.assert_array_equal(np.where(ms.face_edge_sign > 0, e[..., 0], e[..., 1]), a)
    np.testing.assert_array_equal(np.where(ms.face_edge_sign > 0, e[..., 1], e[..., 0]), b)


def test_parts_depth_rgb_and_back_face_culling(tool, mesh):
    T, q, K = random_views(tool, 1, 80, seed=2)[0]
    full = RenderSettings()
    o = _render(mesh, T, q, K, 80, full)
    np.testing.assert_allclose(o.part_alpha[0].sum(0).numpy(), o.alpha[0].numpy(), atol=1e-9)
    inside = o.alpha[0].numpy() > 0.99
    z = o.depth[0].numpy()[inside]
    assert inside.sum() > 50 and np.all(z > 0.03) and np.all(z < 0.2)
    assert float(o.rgb.max()) <= 1.0 and float(o.rgb[0][torch.as_tensor(~inside)].abs().max()) < 1.0
    # without culling the same coverage and the same (nearest) depth
    ms = mesh.meshes
    nocull = MeshRenderer(tool, MeshSet(**{**ms.__dict__, "face_cull": np.zeros_like(ms.face_cull)}))
    o2 = _render(nocull, T, q, K, 80, full)
    assert ms.face_cull.all()                      # the built-in meshes are closed and outward
    np.testing.assert_array_equal(o.alpha.numpy(), o2.alpha.numpy())
    np.testing.assert_allclose(o.depth.numpy(), o2.depth.numpy(), atol=1e-12)


def test_chunk_culling_keeps_every_drawn_triangle(tool, mesh, monkeypatch):
    """The chunks a crop culls (bounding sphere off the crop, or behind the camera) change no pixel: a
    distal-sized crop that sees part of the tool renders the same with every chunk drawn; and the
    kernel's rule is the bounding-sphere test it states (checked against numpy, near the camera too)."""
    ms = mesh.meshes
    rng = np.random.default_rng(5)
    for T, q, K in random_views(tool, 4, 64, seed=21):
        K = K.copy()
        K[:2, 2] += rng.uniform(-40, 40, 2)           # the crop off centre: part of the tool outside it
        X, uvz, xyz, tw, vis = mesh._pose(T, q, K, 64, 64)
        assert 0 < vis.sum() < len(vis)                 # some, not all, chunks are culled
        a = _render(mesh, T, q, K, 64).alpha.numpy()
        with monkeypatch.context() as m:
            m.setattr(MeshSet, "visible_chunks", lambda self, Tcl, K, H, W: np.ones(len(self.chunk_link), bool))
            mesh._memo = None
            b = _render(mesh, T, q, K, 64).alpha.numpy()
        mesh._memo = None
        np.testing.assert_array_equal(a, b)
    for _ in range(20):                                 # the rule itself, poses near and through z = 0
        Tcl = np.zeros((len(ms.links), 3, 4))
        Tcl[:, :, :3] = axis_angle_to_matrix(torch.as_tensor(rng.normal(size=3))).numpy()
        Tcl[:, :, 3] = rng.normal(size=3) * [0.02, 0.02, 0.03]
        K = np.array([[900.0, 0, rng.uniform(0, 64)], [0, 900.0, rng.uniform(0, 64)], [0, 0, 1]])
        T = Tcl[ms.chunk_link]
        c = np.einsum("cij,cj->ci", T[:, :, :3], ms.chunk_center) + T[:, :, 3]
        z, r = c[:, 2], ms.chunk_radius
        near = z - r
        u = 900.0 * c[:, 0] / np.maximum(z, 1e-9) + K[0, 2]
        v = 900.0 * c[:, 1] / np.maximum(z, 1e-9) + K[1, 2]
        rad = 900.0 * r / np.maximum(near, 1e-9) * 1.5 + 2.0
        inside = (u + rad > -1) & (u - rad < 64) & (v + rad > -1) & (v - rad < 64)
        ref = ((near <= 1e-4) & (z + r > 1e-4)) | ((near > 1e-4) & inside)
        np.testing.assert_array_equal(ms.visible_chunks(Tcl, K, 64, 64), ref)


def test_pose_and_joint_gradients_match_finite_differences(tool):
    """Autograd (edge sampling) vs central differences of a smooth weighting of the coverage, for the
    rotation increment, translation and every joint (finely supersampled FD reference)."""
    r4, r32 = MeshRenderer(tool, supersample=4), MeshRenderer(tool, supersample=32)
    T, q, K = random_views(tool, 1, 64, seed=11)[0]
    q = q + np.array([0.2, 0.25, -0.1])            # jaws apart: each jaw has its own outline
    yy, xx = np.mgrid[0:64, 0:64]
    wimg = torch.tensor(np.sin(xx / 9.0) + np.cos(yy / 7.0) + 2.0)

    def f(r, x, grad=False):
        om = x[:3].clone().requires_grad_(grad)
        dt = x[3:6].clone().requires_grad_(grad)
        dq = x[6:].clone().requires_grad_(grad)
        Tt = torch.eye(4, dtype=torch.float64).clone()
        Tt[:3, :3] = axis_angle_to_matrix(om) @ torch.tensor(T[:3, :3])
        Tt[:3, 3] = torch.tensor(T[:3, 3]) + dt
        out = r.render(Tt[None], (torch.tensor(q) + dq)[None], torch.tensor(K), (64, 64), SIL)
        val = (out.alpha[0] * wimg).sum()
        if grad:
            val.backward()
            return torch.cat([om.grad, dt.grad, dq.grad]).numpy()
        return float(val)

    x0 = torch.zeros(9, dtype=torch.float64)
    g = f(r4, x0, grad=True)
    hs = [4e-3] * 3 + [1.5e-4] * 3 + [1.5e-2] * 3
    for k in range(9):
        e = torch.zeros(9, dtype=torch.float64)
        e[k] = hs[k]
        fd = (f(r32, x0 + e) - f(r32, x0 - e)) / (2 * hs[k])
        assert abs(fd) > 1.0 or k in (0, 1, 2), (k, fd)
        assert abs(g[k] - fd) < 0.08 * abs(fd) + 2.0, (k, g[k], fd)


def test_gauss_newton_gradient_equals_autograd(tool, mesh):
    T, q, K = random_views(tool, 1, 72, seed=4)[0]
    rng = np.random.default_rng(0)
    target = mesh_mask(tool, T, q + rng.normal(0, 0.05, 3), K, 72, 72, max_faces=None).astype(float)
    valid = np.ones((72, 72))
    JtJ, Jtr, cost, alpha = mesh.gauss_newton(T, q, K, target, None, valid, 0.1, 0.0, True)
    Tt = torch.tensor(T).requires_grad_()
    qt = torch.tensor(q).requires_grad_()
    out = mesh.render(Tt[None], qt[None], torch.tensor(K), (72, 72), SIL)
    loss = 0.5 * 0.01 * ((out.alpha[0] - torch.tensor(target)) ** 2).sum()
    loss.backward()
    assert cost == pytest.approx(2 * float(loss.detach()), rel=1e-9)
    np.testing.assert_allclose(qt.grad.numpy(), Jtr[6:], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(Tt.grad[:3, 3].numpy(), Jtr[3:6], rtol=1e-6, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(JtJ) > -1e-9) and np.abs(Jtr).max() > 0


def test_contour_term_and_signed_distance(tool, mesh):
    m = np.zeros((20, 20))
    m[5:15, 5:15] = 1
    d = signed_distance(m)
    assert d[10, 10] < -4 and d[10, 0] == pytest.approx(4.5) and d[10, 14] == pytest.approx(-0.5)
    T, q, K = random_views(tool, 1, 72, seed=4)[0]
    target = mesh_mask(tool, T, q, K, 72, 72, max_faces=None).astype(float)
    Tp = T.copy()
    Tp[:3, 3] += T[:3, :3] @ np.array([0.0015, 0.0, 0.0])        # 1.5 mm across the shaft
    terms = {}
    a = mesh.gauss_newton(Tp, q, K, target, None, np.ones((72, 72)), 0.1, 0.0, True, w_contour=1.0, terms=terms)
    b = mesh.gauss_newton(Tp, q, K, target, None, np.ones((72, 72)), 0.1, 0.0, True)
    assert terms["contour"] > 0 and a[2] == pytest.approx(b[2] + terms["contour"])
    # its Gauss-Newton step points back toward the true pose
    dx = -np.linalg.solve(a[0] + 1e-9 * np.eye(9), a[1])
    assert dx[3:6] @ (T[:3, 3] - Tp[:3, 3]) > 0


def test_refine_lm_with_the_mesh_recovers_pose(tool, mesh):
    from surgipose.objective import Observation
    from surgipose.refine import LMConfig, refine_lm

    T, q, K = random_views(tool, 1, 96, seed=7)[0]
    target = torch.tensor(mesh_mask(tool, T, q, K, 96, 96, max_faces=None, supersample=8).astype(float))
    T0 = T.copy()
    T0[:3, :3] = axis_angle_to_matrix(torch.tensor([0.02, -0.015, 0.01])).numpy() @ T[:3, :3]
    T0[:3, 3] += np.array([0.0006, -0.0004, 0.001])
    q0 = q + np.radians([2.0, -2.0, 2.0])
    obs = Observation(target, None, torch.ones(96, 96))
    res = refine_lm(mesh, tool, torch.tensor(K), obs, torch.tensor(T0), torch.tensor(q0), LMConfig(max_iters=20))
    Te = res.T_camera_shaft[0].numpy()
    assert res.ok[0] and res.loss[0] < res.history[0, 0]
    assert np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 2.5e-4
    assert math.degrees(math.acos(np.clip(Te[:3, 2] @ T[:3, 2], -1, 1))) < 0.5


@pytest.mark.parametrize("kind", ["mesh", "cones"])
def test_offset_nuisance_keeps_a_dilated_or_eroded_mask_from_moving_the_tool(tool, mesh, kind):
    """A mask grown or shrunk by one pixel all round (a segmenter's boundary bias) is fitted, without the
    offset nuisance, by moving the tool in depth and bending its joints; with it (LMConfig.offset_prior)
    the fit from the truth stays near the truth, through the exact mesh and through the round cones.
    The profiled cost is the same with and without the normal equations (the fit's step test compares
    them), and the reported loss stays the plain cost."""
    import cv2

    from surgipose.joints import q_model_to_dvrk
    from surgipose.objective import Observation
    from surgipose.refine import LMConfig, refine_lm

    ren = mesh if kind == "mesh" else PrimitiveRenderer(tool, get_primitives(tool))
    one = np.ones((96, 96))
    err = {}
    for seed in range(5):
        T, q, K = random_views(tool, 1, 96, seed=seed)[0]
        m = mesh_mask(tool, T, q, K, 96, 96, max_faces=None).astype(np.uint8)
        for op in (cv2.dilate, cv2.erode):
            t = op(m, np.ones((3, 3), np.uint8)).astype(float)
            terms = {}
            a = ren.gauss_newton(T, q, K, t, None, one, 0.1, 0.0, True, 0.35, terms=terms, offset_prior=0.0)
            b = ren.gauss_newton(T, q, K, t, None, one, 0.1, 0.0, False, 0.35, offset_prior=0.0)
            c = ren.gauss_newton(T, q, K, t, None, one, 0.1, 0.0, True, 0.35)
            assert a[2] == pytest.approx(b[2], rel=1e-12) and a[2] == pytest.approx(c[2] + terms["offset"], rel=1e-12)
            assert -0.6 * c[2] < terms["offset"] < -0.1 * c[2]
            for prior in (None, 0.0):
                cfg = LMConfig(max_iters=10, tol=1e-6, offset_prior=prior)
                r = refine_lm(ren, tool, torch.tensor(K), Observation(torch.tensor(t), None, torch.ones(96, 96)),
                              torch.tensor(T), torch.tensor(q), cfg)
                Te, qe = r.T_camera_shaft[0].numpy(), r.q[0].numpy()
                plain = ren.gauss_newton(Te, qe, K, t, None, one, 1 / 96, 0.0, False, 0.35)[2]
                assert float(r.loss[0]) == pytest.approx(plain, rel=1e-6)
                dq = np.degrees(np.abs(q_model_to_dvrk(qe) - q_model_to_dvrk(q)))
                err.setdefault(prior, []).append((abs(Te[2, 3] - T[2, 3]) * 1e3, dq.max()))
    off, on = np.mean(err[None], 0), np.mean(err[0.0], 0)
    assert off[0] > 3.0 and on[0] < 0.3 * off[0]          # mean |depth error| mm
    assert on[1] < 0.75 * off[1]                           # mean largest joint error deg


def test_behind_the_camera_and_off_crop_render_nothing(tool, mesh):
    T, q, K = random_views(tool, 1, 48, seed=1)[0]
    Tb = T.copy()
    Tb[2, 3] = -abs(T[2, 3])
    o = _render(mesh, Tb, q, K, 48, RenderSettings())
    assert float(o.alpha.abs().sum()) == 0 and torch.isfinite(o.depth).all()
    JtJ, Jtr, cost, alpha = mesh.gauss_newton(Tb, q, K, np.ones((48, 48)), None, np.ones((48, 48)), 1.0, 0.0, True)
    assert np.isfinite(cost) and not alpha.any() and not JtJ.any()
    Tf = T.copy()
    Tf[:3, 3] += np.array([1.0, 0.0, 0.0])         # a metre to the side
    assert float(_render(mesh, Tf, q, K, 48).alpha.sum()) == 0
    with pytest.raises(ValueError, match="silhouettes only"):
        mesh.gauss_newton(T, q, K, np.ones((48, 48)), np.ones((48, 48, 3)), np.ones((48, 48)), 1.0, 1.0, True)


def test_dvrk_lnd_mesh_matches_mujoco():
    """The exact-mesh model of the real dvrk_model LND draws MuJoCo's silhouette (where the fitted
    round cones reach only ~0.9 IoU at the wrist)."""
    from conftest import LND_2026, need_shared
    from surgipose.camera import Camera
    from surgipose.crop import distal_window, make_observation
    from surgipose.synth.scene import SynthScene
    from surgipose.tool import load_tool

    model = load_tool(str(need_shared(LND_2026)))
    r = MeshRenderer(model)
    cam = Camera.default()
    rng = np.random.default_rng(3)
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_refine import random_state

    with SynthScene(model, cam) as sc:
        for _ in range(3):
            T, q = random_state(model, cam, rng)
            m = sc.render(T, q).mask
            obs, K, _ = make_observation(cam, m, None, distal_window(m), 128, torch.float64)
            v = obs.valid.numpy() > 0.5                      # the window may reach past the image border
            a = (_render(r, T, q, K, 128).alpha[0].numpy() > 0.5) & v
            mm = (obs.mask.numpy() > 0.5) & v
            assert (a & mm).sum() / (a | mm).sum() > 0.985


def test_cached_kinematics_of_the_last_state_never_leak_into_another(tool, mesh):
    """Two crops of one state reuse its FK; a different pose or joints must not; the Gauss-Newton
    scratch kept per crop size is left zero (each call equals a fresh renderer's)."""
    views = random_views(tool, 3, 64, seed=11)
    args = lambda m: (m, None, np.ones(m.shape), 0.1, 0.0, True)
    target = np.zeros((64, 64))
    fresh = lambda T, q, K: MeshRenderer(tool, mesh.meshes).gauss_newton(T, q, K, *args(target))
    seq = [views[0], (views[0][0], views[0][1], views[1][2]), views[1],
           (views[1][0], views[2][1], views[1][2]), views[0]]             # same state new K; new joints only
    for T, q, K in seq:
        a = mesh.gauss_newton(T, q, K, *args(target))
        b = fresh(T, q, K)
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(a[3], b[3])
        assert np.abs(a[0]).max() > 0 and all(not x.any() for x in mesh._gn_scratch[(64, 64)])
    # a state drawn again (the last two are kept): another mask and a caller's change to the alpha it
    # was given must not reach the next result
    T, q, K = views[0]
    other = np.zeros((64, 64))
    other[20:40, 10:50] = 1.0
    a = mesh.gauss_newton(T, q, K, *args(target))
    a[3][:] = 7.0
    for m in (other, target):
        a, b = mesh.gauss_newton(T, q, K, *args(m)), fresh(T, q, K) if m is target else \
            MeshRenderer(tool, mesh.meshes).gauss_newton(T, q, K, *args(m))
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-12, atol=1e-15)
        assert a[2] == pytest.approx(b[2], rel=1e-12) and np.array_equal(a[3], b[3])


def test_outline_samples_pack_the_parallel_blocks_and_report_overflow(tool, mesh):
    """The edges are sampled in mk.NBLOCK blocks into separate shares of the output, then packed: the
    same samples (as a set) whatever the capacity, and a capacity too small is reported as len(pix)
    (so that :meth:`MeshRenderer._samples` retries), never as a silently truncated outline."""
    T, q, K = random_views(tool, 1, 96, seed=4)[0]
    X, uvz, xyz, tw, vis = mesh._pose(np.asarray(T), np.asarray(q), np.asarray(K), 96, 96)
    buf, _, _, _, fs = mesh._raster(uvz, xyz, vis, 96, 96, False)
    ms = mesh.meshes

    def run(cap):
        pix, Js, geo = np.empty(cap, np.int64), np.empty((cap, 9)), np.empty((cap, 5))
        n = mk.edge_samples(uvz, X, ms.vlink, ms.edges, ms.opp, fs, ms.edge_face, mk.edge_folds(ms.opp, ms.edge_face_sign),
                            ms.chunk_edges, vis, buf, 96, 96, mesh.S, float(K[0, 0]), float(K[1, 1]), tw, pix, Js, geo)
        if n == cap:
            return None
        order = np.lexsort((geo[:n, 1], geo[:n, 0]))
        return pix[:n][order], Js[:n][order], geo[:n][order]

    big = run(400000)
    n = len(big[0])
    assert n > 200 and len(np.unique(big[2][:, :2], axis=0)) == n         # no sample twice
    tight = None
    for cap in (n * mk.NBLOCK, 2 * n * mk.NBLOCK):
        tight = tight or run(cap)
    assert tight is not None
    for a, b in zip(big, tight):
        np.testing.assert_array_equal(a, b)
    assert run(n // 2) is None                                                # too small: reported
    # the renderer's own path gives that outline too (the caller's retry loop)
    assert mesh._samples(uvz, X, tw, vis, buf, 96, 96, np.asarray(K), fs)[0] == n


def test_footprint_holds_the_whole_silhouette(tool, mesh):
    """The overlay renders only the footprint box: that crop must equal the full render there, and
    nothing of the full render may fall outside it; a tool out of view has no footprint."""
    for T, q, K in random_views(tool, 3, 160, seed=7):
        full = _render(mesh, T, q, K, 160).alpha[0].numpy()
        x0, y0, x1, y1 = mesh.footprint(T, q, K, 160, 160)
        assert (x1 - x0) * (y1 - y0) < 160 * 160
        Kc = np.array(K, float)
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
        crop = mesh.render(torch.as_tensor(T)[None], torch.as_tensor(q)[None], torch.as_tensor(Kc),
                           (y1 - y0, x1 - x0), SIL).alpha[0].numpy()
        np.testing.assert_allclose(crop, full[y0:y1, x0:x1], atol=1e-12)
        assert full[y0:y1, x0:x1].sum() == pytest.approx(full.sum(), abs=1e-9) and full.sum() > 100
        away = np.array(T, float)
        away[0, 3] += 1.0                      # 1 m to the side: out of the image
        assert mesh.footprint(away, q, K, 160, 160) is None


def test_agreement_is_cached_per_tool_and_renderers(tool, mesh, tmp_path, monkeypatch):
    """The tracker's hybrid / exact choice reads the silhouette agreement from the cache folder once it
    was drawn; another mesh set (here: no back-face culling) or supersampling is another entry."""
    import surgipose.render.mesh as me

    monkeypatch.setenv("SURGIPOSE_CACHE", str(tmp_path))
    monkeypatch.setattr(me, "_AGREEMENT", {})
    prim = PrimitiveRenderer(tool, get_primitives(tool))
    value = me.cached_agreement(prim, mesh, tool, n=2, size=48)
    assert value == me.silhouette_agreement(prim, mesh, tool, n=2, size=48) and value > 0.9
    files = list(tmp_path.glob("agreement_*.json"))
    assert len(files) == 1
    monkeypatch.setattr(me, "_AGREEMENT", {})                       # a new process: read from the file
    monkeypatch.setattr(me, "silhouette_agreement", lambda *a, **k: pytest.fail("drawn again"))
    assert me.cached_agreement(prim, mesh, tool, n=2, size=48) == value
    files[0].write_text("{not json")                                 # a damaged entry is drawn again
    monkeypatch.setattr(me, "_AGREEMENT", {})
    monkeypatch.setattr(me, "silhouette_agreement", lambda *a, **k: 0.5)
    assert me.cached_agreement(prim, mesh, tool, n=2, size=48) == 0.5
    ms = mesh.meshes
    other = MeshRenderer(tool, MeshSet(**{**ms.__dict__, "face_cull": np.zeros_like(ms.face_cull)}))
    assert me.cached_agreement(prim, other, tool, n=2, size=48) == 0.5
    assert me.cached_agreement(prim, MeshRenderer(tool, ms, supersample=2), tool, n=2, size=48) == 0.5
    assert len(list(tmp_path.glob("agreement_*.json"))) == 3
