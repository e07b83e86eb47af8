"""Tool models: FK against an independent dVRK modified-DH chain, gradients, meshes, bad input."""
import math
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from conftest import LND_2024, LND_2026, need_shared
from surgipose import cli
from surgipose.joints import q_dvrk_to_model
from surgipose.tool import ToolModelError, load_tool, load_urdf, write_urdf
from surgipose.tool.model import JointMapping, ToolSpec

RNG = np.random.default_rng(2026)

# ----------------------------------------------------------------------------- independent DH reference
# dvrk_lnd/README.md: modified DH  T = Rx(alpha) Tx(A) Rz(q + offset) Tz(D)
#   wrist_pitch: alpha -pi/2, A 0,      offset -pi/2
#   wrist_yaw:   alpha -pi/2, A 0.0091, offset -pi/2
# conventions.md: tool tip = T_shaft_yaw(pitch, yaw) . Ty(0.0102) . R_tooltip
PITCH_TO_YAW_DH = 0.0091
PITCH_TO_YAW_2024 = 0.0086973
YAW_TO_TIP = 0.0102
R_TOOLTIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


def _Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _T(x=0.0, y=0.0, z=0.0):
    M = np.eye(4)
    M[:3, 3] = (x, y, z)
    return M


def _mdh(alpha, A, q, offset, D=0.0):
    return _Rx(alpha) @ _T(x=A) @ _Rz(q + offset) @ _T(z=D)


def _tip(T_yaw_frame):
    R = np.eye(4)
    R[:3, :3] = R_TOOLTIP
    return T_yaw_frame @ _T(y=YAW_TO_TIP) @ R


def dh_frames(pitch, jaw_1, jaw_2, A_yaw=PITCH_TO_YAW_DH):
    """Reference frames in the shaft frame for model joints (pitch, jaw_1, jaw_2)."""
    yaw = 0.5 * (jaw_1 + jaw_2)
    T_p = _mdh(-math.pi / 2, 0.0, pitch, -math.pi / 2)
    yaw_frame = lambda q: T_p @ _mdh(-math.pi / 2, A_yaw, q, -math.pi / 2)
    return {
        "wrist_pitch_link": T_p,
        "yaw_axis_link": yaw_frame(0.0),
        "jaw_1_link": yaw_frame(jaw_1),
        "jaw_2_link": yaw_frame(jaw_2),
        "jaw_1_tip_link": _tip(yaw_frame(jaw_1)),
        "jaw_2_tip_link": _tip(yaw_frame(jaw_2)),
        "tooltip": _tip(yaw_frame(yaw)),
    }


def _random_dvrk(n):
    lim = 1.39626
    return np.stack([RNG.uniform(-lim, lim, n), RNG.uniform(-lim, lim, n), RNG.uniform(-0.349066, lim, n)], 1)


def _as_shipped(path, preset):
    """The URDF's meshes as shipped (no shaft extension): these tests check the loader."""
    spec = preset()
    spec.shaft_length = None
    return load_urdf(path, spec=spec)


@pytest.fixture(scope="module")
def lnd2026():
    from surgipose.tool.presets import lnd_2026

    return _as_shipped(need_shared(LND_2026), lnd_2026)


@pytest.fixture(scope="module")
def lnd2024():
    from surgipose.tool.presets import lnd_2024

    return _as_shipped(need_shared(LND_2024), lnd_2024)


def _models(request, names):
    return {n: request.getfixturevalue(n) for n in names}


# ----------------------------------------------------------------------------- FK vs DH


def test_reference_dh_chain_sanity():
    # at q = 0 the tool points along the shaft: yaw axis 9.1 mm and tip 19.3 mm down +z
    F = dh_frames(0.0, 0.0, 0.0)
    np.testing.assert_allclose(F["yaw_axis_link"][:3, 3], [0, 0, PITCH_TO_YAW_DH], atol=1e-15)
    np.testing.assert_allclose(F["tooltip"][:3, 3], [0, 0, PITCH_TO_YAW_DH + YAW_TO_TIP], atol=1e-15)
    # README: pitch axis +y in the shaft frame, yaw axis +x at q = 0
    np.testing.assert_allclose(F["wrist_pitch_link"][:3, 2], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(F["yaw_axis_link"][:3, 2], [1, 0, 0], atol=1e-15)


@pytest.mark.parametrize("name", ["builtin_tool", "lnd2026"])
def test_fk_matches_dvrk_dh_exactly(request, name):
    model = request.getfixturevalue(name)
    d = _random_dvrk(64)
    d[0] = 0.0
    q = q_dvrk_to_model(d)
    T = model.fk_numpy(q)
    for i, qi in enumerate(q):
        ref = dh_frames(*qi)
        for k, Tk in ref.items():
            np.testing.assert_allclose(T[k][i], Tk, atol=1e-9, err_msg=f"{name} {k} at q={qi}")
    np.testing.assert_allclose(T["shaft"], np.broadcast_to(np.eye(4), T["shaft"].shape), atol=0)


@pytest.mark.parametrize("name", ["builtin_tool", "lnd2026", "lnd2024"])
def test_numpy_tooltip_equals_torch_fk(request, name):
    """``tooltip_numpy`` (the tables', the sd's and the jump test's tool tip) is the torch FK's
    ``"tooltip"`` for batches of any shape, jaws apart or not."""
    model = request.getfixturevalue(name)
    q = q_dvrk_to_model(_random_dvrk(40)).reshape(2, 20, 3)
    ref = model.fk_numpy(q)["tooltip"]
    np.testing.assert_allclose(model.tooltip_numpy(q), ref, atol=1e-14, rtol=0)
    np.testing.assert_allclose(model.tooltip_numpy(q[0, 3]), ref[0, 3], atol=1e-14, rtol=0)
    assert model.tooltip_numpy(q[0, 3]).shape == (4, 4)


@pytest.mark.parametrize("name", ["builtin_tool", "lnd2026"])
def test_fk_distances_pitch_yaw_tip(request, name):
    model = request.getfixturevalue(name)
    q = q_dvrk_to_model(_random_dvrk(64))
    T = model.fk_numpy(q)
    p_yaw, p_tip = T["yaw_axis_link"][:, :3, 3], T["tooltip"][:, :3, 3]
    # pitch axis is the shaft-frame y axis through the origin
    pitch_dist = np.linalg.norm(p_yaw[:, [0, 2]], axis=1)
    np.testing.assert_allclose(np.abs(p_yaw[:, 1]), 0.0, atol=1e-12)
    np.testing.assert_allclose(pitch_dist, PITCH_TO_YAW_DH, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p_tip - p_yaw, axis=1), YAW_TO_TIP, atol=1e-9)


def test_fk_2024_structure_against_dh(lnd2024):
    """2024 file: shorter pitch-to-yaw (0.0086973 m) and inverted pitch axis, handled by its ToolSpec preset."""
    # the source places the pitch pin 10 um off the shaft axis; read it from the file, not from the code under test
    root = ET.parse(LND_2024).getroot()
    pin = next(j for j in root.findall("joint") if j.get("name") == "pitch_pin")
    pin_xyz = np.array([float(x) for x in pin.find("origin").get("xyz").split()])
    pitch_axis_point = pin_xyz - np.array([0.0, 0.0, 0.009])      # README: pitch axis at z = +0.009 of the root
    assert np.linalg.norm(pitch_axis_point) < 2e-5

    d = _random_dvrk(64)
    d[0] = 0.0
    q = q_dvrk_to_model(d)
    T = lnd2024.fk_numpy(q)
    for i, qi in enumerate(q):
        ref = dh_frames(*qi, A_yaw=PITCH_TO_YAW_2024)
        # tool-tip frame: same orientation as the DH model, same chain with the file's pitch-to-yaw length
        np.testing.assert_allclose(T["tooltip"][i][:3, :3], dh_frames(*qi)["tooltip"][:3, :3], atol=1e-9)
        np.testing.assert_allclose(T["tooltip"][i][:3, 3], ref["tooltip"][:3, 3] + pitch_axis_point, atol=1e-9)
        # yaw axis position and direction follow the DH chain (so dVRK pitch bends both files the same way)
        np.testing.assert_allclose(T["yaw_axis_link"][i][:3, 3], ref["yaw_axis_link"][:3, 3] + pitch_axis_point,
                                   atol=1e-9)
        yaw_axis_2024 = T["yaw_axis_link"][i][:3, 0]               # jaws turn about +x in the 2024 file
        np.testing.assert_allclose(yaw_axis_2024, ref["yaw_axis_link"][:3, 2], atol=1e-9)
        # each jaw's tip lies 10.2 mm from the yaw axis along that jaw, on the same side as in the DH model
        for k in ("jaw_1_tip_link", "jaw_2_tip_link"):
            np.testing.assert_allclose(T[k][i][:3, 3] - T["yaw_axis_link"][i][:3, 3],
                                       ref[k][:3, 3] - ref["yaw_axis_link"][:3, 3], atol=1e-9)
    p_pitch = pitch_axis_point
    p_yaw, p_tip = T["yaw_axis_link"][:, :3, 3], T["tooltip"][:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(p_yaw - p_pitch, axis=1), PITCH_TO_YAW_2024, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p_tip - p_yaw, axis=1), YAW_TO_TIP, atol=1e-9)


def test_pitch_bends_2024_and_2026_the_same_way(lnd2024, lnd2026):
    for pitch in (-1.0, -0.3, 0.4, 1.2):
        q = np.array([pitch, 0.0, 0.0])
        a, b = lnd2024.fk_numpy(q), lnd2026.fk_numpy(q)
        da = a["yaw_axis_link"][:3, 3] - a["wrist_pitch_link"][:3, 3]
        db = b["yaw_axis_link"][:3, 3] - b["wrist_pitch_link"][:3, 3]
        np.testing.assert_allclose(da / np.linalg.norm(da), db / np.linalg.norm(db), atol=1e-9)
        # positive DH pitch turns the wrist about +y: the yaw axis moves towards +x
        assert np.sign(db[0]) == np.sign(pitch)


def test_fk_of_written_urdf_equals_builtin(builtin_tool, tmp_path):
    urdf = write_urdf(builtin_tool, tmp_path / "out")
    m = load_urdf(urdf)
    q = q_dvrk_to_model(_random_dvrk(16))
    A, B = builtin_tool.fk_numpy(q), m.fk_numpy(q)
    for k in A:
        np.testing.assert_allclose(B[k], A[k], atol=1e-9, err_msg=k)
    for ln in builtin_tool.geometry_links:
        assert len(m.link_mesh(ln).faces) == len(builtin_tool.link_mesh(ln).faces)


# ----------------------------------------------------------------------------- gradients, batching, dtypes


@pytest.mark.parametrize("name", ["builtin_tool", "lnd2026", "lnd2024"])
def test_fk_gradients_match_finite_differences(request, name):
    model = request.getfixturevalue(name)
    keys = ["tooltip", "jaw_1_link", "jaw_2_tip_link", "wrist_pitch_link"]
    f = lambda q: tuple(model.fk(q, links=keys)[k] for k in keys)
    for q0 in ([0.0, 0.0, 0.0], [0.4, 0.9, -0.2], [-1.2, -0.3, -0.1]):
        q = torch.tensor([q0, [0.1, 0.2, 0.3]], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(f, (q,), eps=1e-6, atol=1e-8)


def test_fk_batched_shapes_match_single_evaluations(builtin_tool):
    q = torch.as_tensor(q_dvrk_to_model(_random_dvrk(24))).reshape(2, 3, 4, 3)
    T = builtin_tool.fk(q)
    for k, v in T.items():
        assert v.shape == (2, 3, 4, 4, 4), k
    single = builtin_tool.fk(q[1, 2, 3])
    for k, v in single.items():
        assert v.shape == (4, 4)
        torch.testing.assert_close(T[k][1, 2, 3], v, atol=1e-15, rtol=0)
    sub = builtin_tool.fk(q, links=["tooltip"])
    assert list(sub) == ["tooltip"]
    # an integer vector is accepted (promoted to float64)
    assert builtin_tool.fk(torch.tensor([0, 0, 0]))["tooltip"].dtype == torch.float64
    with pytest.raises(ValueError):
        builtin_tool.fk(torch.zeros(4, 2))


@pytest.mark.parametrize("name", ["builtin_tool", "lnd2026", "lnd2024"])
def test_numpy_fk_screws_and_increment_twists(request, name):
    """The kernels behind ``fk_links_jac`` / ``increment_twists`` (the LMs' Jacobians): link frames equal
    the torch FK; each screw moves a point of every link downstream of it as finite differences of the
    FK do (and no other link); the twists give dX/dx of a camera-frame point for all 9 increments."""
    from surgipose.geometry import rotvec_to_matrix
    from surgipose.tool.model import Screws, ToolModel

    model = request.getfixturevalue(name)
    links = list(model.geometry_links)
    q = RNG.uniform(-1.0, 1.0, (5, 3))
    T, screws = model.fk_links_jac(q, links)
    ref = model.fk(torch.as_tensor(q), links=links)
    for li, ln in enumerate(links):
        np.testing.assert_allclose(T[:, li], ref[ln].numpy(), atol=1e-14, rtol=0)
    assert isinstance(screws, Screws) and len(screws) == 3      # the three SurgiPose joints drive this tool
    p_l = np.array([0.002, -0.001, 0.004, 1.0])                  # a point fixed to each link (its frame)
    eps = 1e-6
    for i in range(3):
        dq = np.zeros(3)
        dq[i] = eps
        Tp, _ = model._fk_links_jac(q + dq, links)
        Tm, _ = model._fk_links_jac(q - dq, links)
        fd = ((Tp - Tm) @ p_l)[..., :3] / (2 * eps)              # (B, L, 3)
        an = np.zeros_like(fd)
        for ci, sign, jtype, down, w, o in screws:
            if ci == i:
                an[:, down] += sign * np.cross(w[:, None], (T @ p_l)[..., :3][:, down] - o[:, None])
        np.testing.assert_allclose(an, fd, atol=1e-8, rtol=0)
    # twists: X = Exp(omega) R0 p_s(q0 + dq) + t0 + dt
    R0 = rotvec_to_matrix(RNG.normal(size=(5, 3)))
    t0 = RNG.normal(size=(5, 3)) * 0.05 + [0, 0, 0.1]
    tw = ToolModel.increment_twists(R0, t0, screws, len(links))
    np.testing.assert_array_equal(tw, ToolModel.increment_twists(R0, t0, list(screws), len(links)))  # plain list
    np.testing.assert_array_equal(tw[2], ToolModel.increment_twists(R0[2], t0[2], model.fk_links_jac(q[2:3], links)[1],
                                                                     len(links)))
    X = lambda x: (np.einsum("bij,blj->bli", rotvec_to_matrix(np.broadcast_to(x[:3], (5, 3))) @ R0,
                             (model._fk_links_jac(q + x[6:], links)[0] @ p_l)[..., :3]) + (t0 + x[3:6])[:, None])
    X0 = X(np.zeros(9))
    for c in range(9):
        dx = np.zeros(9)
        dx[c] = eps
        fd = (X(dx) - X(-dx)) / (2 * eps)
        an = np.cross(tw[:, :, c, :3], X0) + tw[:, :, c, 3:]
        np.testing.assert_allclose(an, fd, atol=1e-8, rtol=0, err_msg=f"increment component {c}")


@pytest.mark.parametrize("name", ["builtin_tool", "lnd2026"])
def test_fk_float32_agrees_with_float64(request, name):
    model = request.getfixturevalue(name)
    q = torch.as_tensor(q_dvrk_to_model(_random_dvrk(32)))
    T64 = model.fk(q)
    T32 = model.fk(q.float())
    for k in T64:
        assert T32[k].dtype == torch.float32
        np.testing.assert_allclose(T32[k].double().numpy(), T64[k].numpy(), atol=2e-6, err_msg=k)
    np.testing.assert_allclose(model.fk_numpy(q.numpy())["tooltip"], T64["tooltip"].numpy(), atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_fk_cuda_matches_cpu(builtin_tool):
    q = torch.as_tensor(q_dvrk_to_model(_random_dvrk(16)))
    cpu = builtin_tool.fk(q)
    qc = q.cuda().requires_grad_(True)
    gpu = builtin_tool.fk(qc)
    for k in cpu:
        assert gpu[k].device.type == "cuda"
        torch.testing.assert_close(gpu[k].cpu(), cpu[k], atol=1e-12, rtol=0)
    gpu["tooltip"][..., :3, 3].sum().backward()
    assert torch.isfinite(qc.grad).all()
    g32 = builtin_tool.fk(q.float().cuda())["tooltip"].cpu().double()
    torch.testing.assert_close(g32, cpu["tooltip"], atol=2e-6, rtol=0)


# ----------------------------------------------------------------------------- structure, meshes


def test_link_parts_and_shaft_radius(builtin_tool, lnd2026, lnd2024):
    expect = {"shaft_link": "shaft", "wrist_pitch_link": "wrist", "yaw_axis_link": "wrist", "jaw_1_link": "jaw_1",
              "jaw_2_link": "jaw_2", "jaw_1_tip_link": "jaw_1", "jaw_2_tip_link": "jaw_2"}
    for m in (builtin_tool, lnd2026):
        assert m.link_parts == expect
    assert lnd2024.link_parts == {**expect, "pitch_pin_link": "shaft"}
    # README mesh shaft diameters: 8.74 mm (2026), 8.30 mm (2024); built-in 8.4 mm
    assert 2 * lnd2026.shaft_radius == pytest.approx(8.74e-3, abs=0.02e-3)
    assert 2 * lnd2024.shaft_radius == pytest.approx(8.30e-3, abs=0.02e-3)
    assert 2 * builtin_tool.shaft_radius == pytest.approx(8.4e-3, abs=1e-9)


# README "Mesh statistics": triangles and extents after the URDF scale (mm, given to 2 decimals; 43.0 to 1)
README_MESHES_2026 = {
    "shaft_link": (11124, (8.74, 43.0, 8.74), 1),
    "wrist_pitch_link": (26812, (6.30, 14.53, 6.39), 2),
    "yaw_axis_link": (1500, (1.23, 1.23, 5.46), 2),
    "jaw_1_link": (20376, (4.83, 12.07, 3.00), 2),
    "jaw_2_link": (20376, (4.83, 12.07, 3.00), 2),
}
README_MESHES_2024 = {
    "shaft_link": (846, (8.30, 8.30, 11.00), 2),
    "pitch_pin_link": (6760, (3.55, 8.28, 3.51), 2),
    "wrist_pitch_link": (9112, (6.25, 5.66, 13.54), 2),
    "yaw_axis_link": (96, (6.00, 1.50, 1.50), 2),
    "jaw_1_link": (31690, (3.16, 5.00, 11.50), 2),
    "jaw_2_link": (31690, (3.16, 5.00, 11.50), 2),
}


@pytest.mark.parametrize("name,table", [("lnd2026", README_MESHES_2026), ("lnd2024", README_MESHES_2024)])
def test_mesh_sizes_match_readme_so_scale_is_honoured(request, name, table):
    model = request.getfixturevalue(name)
    assert sorted(model.geometry_links) == sorted(table)
    for ln, (faces, ext_mm, decimals) in table.items():
        mesh = model.link_mesh(ln)
        assert len(mesh.faces) == faces, ln
        # visual origins only permute axes (multiples of 90 deg), so compare sorted extents
        tol = 0.5 * 10 ** -decimals + 1e-3
        np.testing.assert_allclose(np.sort(mesh.extents * 1e3), np.sort(ext_mm), atol=tol, err_msg=ln)


def test_2026_shaft_mesh_ends_at_the_wrist(lnd2026):
    # the 40 mm distal shaft piece lies behind the pitch axis (z < 0), centred on the shaft axis
    v = lnd2026.link_mesh("shaft_link").vertices
    assert v[:, 2].max() < 0.005 and v[:, 2].min() == pytest.approx(-0.040, abs=0.004)
    assert np.abs(v[:, :2].mean(0)).max() < 2e-4


def _box_stl(path, size=(0.002, 0.004, 0.006)):
    trimesh.creation.box(size).export(path)
    return path


def _mini_urdf(d: Path, mesh_xml: str, origin='xyz="0 0 0" rpy="0 0 0"', extra="") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    u = d / "mini.urdf"
    u.write_text(f"""<?xml version="1.0"?>
<robot name="mini_tool">
  <link name="shaft_link"><visual><origin {origin}/><geometry>{mesh_xml}</geometry></visual></link>
  <joint name="wrist_pitch" type="revolute"><parent link="shaft_link"/><child link="wrist_pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-1" upper="1"/></joint>
  <link name="wrist_pitch_link"/>
  <joint name="jaw_1" type="revolute"><parent link="wrist_pitch_link"/><child link="jaw_1_link"/>
    <origin xyz="0 0 0.009" rpy="0 0 0"/><axis xyz="1 0 0"/></joint>
  <link name="jaw_1_link"/>
  <joint name="jaw_2" type="revolute"><parent link="wrist_pitch_link"/><child link="jaw_2_link"/>
    <origin xyz="0 0 0.009" rpy="0 0 0"/><axis xyz="1 0 0"/></joint>
  <link name="jaw_2_link"/>
  {extra}
</robot>
""")
    return u


@pytest.mark.parametrize("scale,factors", [(None, (1, 1, 1)), ("0.1", (0.1, 0.1, 0.1)),
                                           ("0.1 0.1 0.1", (0.1, 0.1, 0.1)), ("2 1 0.5", (2, 1, 0.5))])
def test_mesh_scale_is_applied_before_the_visual_origin(tmp_path, scale, factors):
    _box_stl(tmp_path / "box.stl")
    attr = f' scale="{scale}"' if scale else ""
    u = _mini_urdf(tmp_path, f'<mesh filename="box.stl"{attr}/>', origin='xyz="0 0 -0.01" rpy="0 0 1.5707963267948966"')
    m = load_urdf(u)
    box = np.array([0.002, 0.004, 0.006]) * np.array(factors)
    # Rz(90 deg) swaps x and y of the scaled box, then it is moved 10 mm back
    np.testing.assert_allclose(m.link_mesh("shaft_link").extents, [box[1], box[0], box[2]], atol=1e-12)
    np.testing.assert_allclose(m.link_mesh("shaft_link").bounds.mean(0), [0, 0, -0.01], atol=1e-12)


def test_decimation_reduces_faces_and_keeps_the_exact_mesh(lnd2026):
    for ln in lnd2026.geometry_links:
        exact = lnd2026.link_mesh(ln)
        n_exact, v_exact = len(exact.faces), exact.vertices.copy()
        for cap in (2000, 400):
            dec = lnd2026.link_mesh(ln, max_faces=cap)
            assert 0 < len(dec.faces) <= cap, (ln, cap, len(dec.faces))
            # still the same part: same place and size (within 1 mm; coarser caps lose detail, not scale)
            np.testing.assert_allclose(dec.bounds, exact.bounds, atol=1.0e-3, err_msg=f"{ln} {cap}")
        again = lnd2026.link_mesh(ln)
        assert len(again.faces) == n_exact
        np.testing.assert_array_equal(again.vertices, v_exact)
    assert lnd2026.link_mesh("yaw_axis_link", max_faces=10**6).faces.shape == (1500, 3)


def test_model_points_are_deterministic_and_on_the_surface(builtin_tool):
    a, b = builtin_tool.model_points(400, seed=3), builtin_tool.model_points(400, seed=3)
    assert set(a) == set(builtin_tool.geometry_links)
    for ln in a:
        np.testing.assert_array_equal(a[ln], b[ln])
        _, dist, _ = trimesh.proximity.closest_point(builtin_tool.link_mesh(ln), a[ln])
        assert dist.max() < 1e-9
    total = sum(len(p) for p in a.values())
    assert 400 <= total <= 400 + 8 * len(a)
    c = builtin_tool.model_points(400, seed=4)
    assert any(not np.array_equal(a[ln], c[ln]) for ln in a)


# ----------------------------------------------------------------------------- bad input


def _copy_2024(tmp_path) -> Path:
    src = need_shared(LND_2024).parent
    dst = tmp_path / "lnd2024"
    shutil.copytree(src, dst)
    return dst / LND_2024.name


def _edit(u: Path, old: str, new: str):
    s = u.read_text()
    assert old in s
    u.write_text(s.replace(old, new))


def _expect_error(path, *fragments, **kw):
    with pytest.raises(ToolModelError) as ei:
        load_urdf(path, **kw)
    msg = str(ei.value)
    for f in fragments:
        assert str(f) in msg, msg
    return msg


def test_missing_urdf(tmp_path):
    _expect_error(tmp_path / "nope.urdf", tmp_path / "nope.urdf", "not found")
    _expect_error(tmp_path, tmp_path)                                  # a directory is not a URDF


def test_invalid_xml_and_non_urdf(tmp_path):
    bad = tmp_path / "garbage.urdf"
    bad.write_bytes(bytes(RNG.integers(0, 256, 400, dtype=np.uint8)))
    _expect_error(bad, bad, "XML")
    trunc = tmp_path / "trunc.urdf"
    trunc.write_text('<robot name="x"><link name="a">')
    _expect_error(trunc, trunc, "XML")
    other = tmp_path / "other.urdf"
    other.write_text("<sdf version='1.6'/>")
    _expect_error(other, other, "<sdf>")


def test_unreadable_urdf(tmp_path, monkeypatch):
    u = tmp_path / "locked.urdf"
    u.write_text("<robot/>")

    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(ET, "parse", deny)
    _expect_error(u, u, "Permission denied")


def test_missing_mesh_file(tmp_path):
    u = _copy_2024(tmp_path)
    (u.parent / "meshes/tool_wrist_sca_ee_link_1.STL").unlink()
    _expect_error(u, u, "tool_wrist_sca_ee_link_1.STL", "not found")


@pytest.mark.parametrize("corrupt", ["garbage", "truncated", "empty", "text"])
def test_corrupt_mesh(tmp_path, corrupt):
    u = _copy_2024(tmp_path)
    mesh = u.parent / "meshes/tool_wrist_sca_ee_link_2.STL"
    data = mesh.read_bytes()
    mesh.write_bytes({"garbage": bytes(RNG.integers(0, 256, 3000, dtype=np.uint8)), "truncated": data[:3000],
                      "empty": b"", "text": b"solid x\n this is not a mesh\nendsolid x\n"}[corrupt])
    _expect_error(u, mesh)


def test_corrupt_obj_mesh(tmp_path):
    _box_stl(tmp_path / "box.stl")
    (tmp_path / "bad.obj").write_text("this is not\nan obj file\n")
    u = _mini_urdf(tmp_path, '<mesh filename="bad.obj"/>')
    _expect_error(u, tmp_path / "bad.obj")


@pytest.mark.parametrize("old,new,where", [
    ('xyz="0 0 0.0086973"', 'xyz="0 0 abc"', "yaw_axis"),
    ('xyz="0 0 0.0086973"', 'xyz="0 0"', "yaw_axis"),
    ('<axis xyz="0 -1 0"/>', "<axis/>", "wrist_pitch"),
    ('<axis xyz="0 -1 0"/>', '<axis xyz="0 0 0"/>', "wrist_pitch"),
    ('lower="-1.39626"', 'lower="low"', "wrist_pitch"),
    ('filename="meshes/tool_wrist_link.STL"', 'filename="meshes/tool_wrist_link.STL" scale="1 2"', "shaft_link"),
    ('rgba="0.79216 0.81961 0.93333 1"', 'rgba="blue"', "lnd_body"),
])
def test_malformed_urdf_values(tmp_path, old, new, where):
    u = _copy_2024(tmp_path)
    _edit(u, old, new)
    _expect_error(u, u, where)


def test_joint_map_naming_an_unknown_joint(tmp_path, builtin_tool):
    u = _copy_2024(tmp_path)
    side = u.with_suffix(".surgipose.yaml")
    side.write_text("joint_map:\n  wrist_pitch: {urdf_joint: no_such_joint, sign: -1}\n  jaw_1: jaw_1\n  jaw_2: jaw_2\n")
    _expect_error(u, u, "no_such_joint")
    spec = ToolSpec(joint_map={"wrist_pitch": JointMapping("pitch"), "jaw_1": JointMapping("jaw_1"),
                               "jaw_2": JointMapping("jaw_2")})
    side.unlink()
    _expect_error(u, u, "'pitch'", spec=spec)
    # a fixed joint cannot drive a tool joint
    spec = ToolSpec(joint_map={"wrist_pitch": JointMapping("yaw_axis"), "jaw_1": JointMapping("jaw_1"),
                               "jaw_2": JointMapping("jaw_2")})
    _expect_error(u, u, "yaw_axis", spec=spec)


@pytest.mark.parametrize("text", ["joint_map: [\n", "- 1\n- 2\n", "T_root_shaft: [1, 2, 3]\n",
                                  "joint_map:\n  wrist_pitch: {joint: x}\n"])
def test_bad_sidecar_spec(tmp_path, text):
    u = _copy_2024(tmp_path)
    side = u.with_suffix(".surgipose.yaml")
    side.write_text(text)
    msg = _expect_error(u, side)
    assert "\n" not in msg


def test_sidecar_spec_is_used(tmp_path, lnd2024):
    u = _copy_2024(tmp_path)
    u.with_suffix(".surgipose.yaml").write_text(
        "joint_map:\n  wrist_pitch: {urdf_joint: wrist_pitch, sign: 1.0}\n  jaw_1: jaw_1\n  jaw_2: jaw_2\n"
        "shaft_radius: 0.005\n")
    m = load_urdf(u)
    assert m.shaft_radius == 0.005
    q = np.array([0.5, 0.1, 0.0])
    # sign +1 instead of the preset's -1: the same dVRK pitch now bends the other way
    a, b = m.fk_numpy(q)["yaw_axis_link"][:3, 3], lnd2024.fk_numpy(q)["yaw_axis_link"][:3, 3]
    assert a[0] == pytest.approx(-b[0], abs=1e-9) and a[0] != pytest.approx(b[0], abs=1e-4)


def test_load_tool_dispatch(builtin_tool):
    assert load_tool(None).name == load_tool("builtin").name == builtin_tool.name
    with pytest.raises(ToolModelError):
        load_tool("/nonexistent/tool.urdf")


def _cli(argv, capsys):
    rc = cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_tool_info_bad_inputs_exit_nonzero_with_one_line(tmp_path, capsys):
    bad_xml = tmp_path / "bad.urdf"
    bad_xml.write_text("<robot><link")
    u = _copy_2024(tmp_path)
    (u.parent / "meshes/tool_wrist_link.STL").write_bytes(b"\x00" * 10)
    side_dir = tmp_path / "side"
    shutil.copytree(u.parent, side_dir)
    (side_dir / "meshes/tool_wrist_link.STL").write_bytes(LND_2024.parent.joinpath("meshes/tool_wrist_link.STL").read_bytes())
    (side_dir / (u.stem + ".surgipose.yaml")).write_text("joint_map: [\n")
    for tool, frag in [(tmp_path / "missing.urdf", "missing.urdf"), (bad_xml, "bad.urdf"),
                       (u, "tool_wrist_link.STL"), (side_dir / u.name, "surgipose.yaml")]:
        rc, out, err = _cli(["tool-info", "--tool", str(tool)], capsys)
        assert rc != 0
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("surgipose tool-info: error:") and frag in lines[0], err


def test_cli_tool_info_prints_structure(capsys):
    rc, out, err = _cli(["tool-info", "--tool", "builtin"], capsys)
    assert rc == 0 and err == ""
    tip = next(l for l in out.splitlines() if "tool tip at q=0" in l)
    xyz = [float(x) for x in tip.split("[")[1].split("]")[0].split()]
    np.testing.assert_allclose(xyz, [0.0, 0.0, 19.3], atol=1e-9)
    for ln in ("shaft_link", "wrist_pitch_link", "jaw_1_link", "jaw_2_link"):
        assert ln in out


def test_cli_entry_point_exit_status(tmp_path):
    r = subprocess.run([sys.executable, "-m", "surgipose.cli", "tool-info", "--tool", str(tmp_path / "x.urdf")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "x.urdf" in r.stderr


def test_clipped_shaft_is_extended_to_the_spec_length():
    """dvrk_model ships a 40 mm shaft piece: the preset extends it (cylinder of the shaft radius) to
    0.30 m behind the pitch axis; with shaft_length None the mesh is as shipped."""
    from surgipose.tool import load_urdf
    from surgipose.tool.presets import lnd_2026

    path = need_shared(LND_2026)
    m = load_urdf(path)
    z = m.link_mesh("shaft_link").bounds[:, 2]
    assert z[0] == pytest.approx(-0.30, abs=1e-4)
    r = np.linalg.norm(m.link_mesh("shaft_link").vertices[:, :2], axis=1)
    assert r.max() < m.shaft_radius * 1.01 + 1e-4
    spec = lnd_2026()
    spec.shaft_length = None
    z0 = load_urdf(path, spec=spec).link_mesh("shaft_link").bounds[:, 2]
    assert -0.05 < z0[0] < -0.03
    assert load_tool(str(path), shaft_length=None).link_mesh("shaft_link").bounds[0, 2] == pytest.approx(z0[0])
    assert load_tool(str(path), shaft_length=0.12).link_mesh("shaft_link").bounds[0, 2] == pytest.approx(-0.12, abs=1e-4)


def test_shaft_length_chosen_when_loading(builtin_tool, tmp_path):
    """load_tool / load_urdf(shaft_length=...): the spec's length, another one (a shorter shaft mesh is
    extended, a longer one kept), or the meshes as they are; the built-in tool's shaft is its model's."""
    urdf = write_urdf(builtin_tool, tmp_path / "out")          # a 0.30 m shaft (the built-in's)
    zmin = lambda m: m.link_mesh("shaft_link").bounds[0, 2]
    assert zmin(load_urdf(urdf)) == pytest.approx(-0.30, abs=5e-3)
    assert zmin(load_tool(str(urdf), shaft_length=0.5)) == pytest.approx(-0.5, abs=1e-4)
    assert zmin(load_tool(str(urdf), shaft_length=0.1)) == pytest.approx(-0.30, abs=5e-3)
    m = load_tool(str(urdf), shaft_length=None)
    assert m.spec.shaft_length is None and zmin(m) == pytest.approx(-0.30, abs=5e-3)
    with pytest.raises(ToolModelError, match="shaft length must be > 0"):
        load_tool(str(urdf), shaft_length=-0.1)
    with pytest.raises(ToolModelError, match="built-in tool's shaft"):
        load_tool("builtin", shaft_length=0.4)
    assert load_tool("builtin").name == builtin_tool.name
    from surgipose.tool import parse_shaft_length

    assert parse_shaft_length("spec") == "spec" and parse_shaft_length(" Mesh ") is None
    assert parse_shaft_length("0.25") == 0.25 and parse_shaft_length("auto", auto=True) == "auto"
    for bad in ("auto", "0", "-1", "nan", "long"):
        with pytest.raises(ToolModelError, match=f"--shaft-length {bad}: expected metres > 0, spec or mesh"):
            parse_shaft_length(bad)


def test_synth_video_cli_shaft_length_errors(tmp_path, capsys):
    from surgipose.cli import main

    for value, msg in (("x", "--shaft-length x: expected metres > 0, spec or mesh"),
                       ("mesh", "the built-in tool's shaft is part of its model")):
        assert main(["synth", "video", "--out", str(tmp_path / "v"), "--frames", "2", "--shaft-length", value]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0] and not (tmp_path / "v").exists()
