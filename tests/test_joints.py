"""surgipose.joints: dVRK <-> model joints and the coupled Large Needle Driver limits."""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from surgipose.joints import (DVRK_NAMES, JOINT_NAMES, JointLimits, dvrk_to_model, model_to_dvrk, q_dvrk_to_model,
                              q_model_to_dvrk)

RNG = np.random.default_rng(7)
LIM = JointLimits.lnd()
# conventions.md: |pitch| <= 1.39626, |yaw| <= 1.39626, -0.349066 <= jaw <= 1.39626
P_MAX, Y_MAX, J_MIN, J_MAX = 1.39626, 1.39626, -0.349066, 1.39626


def test_names_and_default_limits_follow_the_conventions():
    assert JOINT_NAMES == ("wrist_pitch", "jaw_1", "jaw_2")
    assert DVRK_NAMES == ("wrist_pitch", "wrist_yaw", "jaw")
    assert LIM.pitch == (-P_MAX, P_MAX) and LIM.yaw == (-Y_MAX, Y_MAX) and LIM.jaw == (J_MIN, J_MAX)
    deg = LIM.as_degrees()
    assert deg["pitch"][1] == pytest.approx(80.0, abs=1e-3) and deg["jaw"][0] == pytest.approx(-20.0, abs=1e-3)


def test_dvrk_model_conversion_known_values():
    # jaw_1 = yaw + jaw/2, jaw_2 = yaw - jaw/2
    assert dvrk_to_model(0.1, 0.2, 0.4) == pytest.approx((0.1, 0.4, 0.0))
    assert model_to_dvrk(0.1, 0.4, 0.0) == pytest.approx((0.1, 0.2, 0.4))
    # jaws opened symmetrically about yaw = 0: positive opening
    p, y, j = model_to_dvrk(0.0, 0.3, -0.3)
    assert y == 0.0 and j == pytest.approx(0.6)


def test_dvrk_model_round_trips_numpy_torch_batched():
    d = RNG.uniform(-2, 2, size=(4, 6, 3))
    q = q_dvrk_to_model(d)
    assert q.shape == (4, 6, 3)
    np.testing.assert_allclose(q_model_to_dvrk(q), d, atol=1e-15)
    np.testing.assert_allclose(q[..., 1] - q[..., 2], d[..., 2], atol=1e-15)
    np.testing.assert_allclose(0.5 * (q[..., 1] + q[..., 2]), d[..., 1], atol=1e-15)
    qt = q_dvrk_to_model(torch.as_tensor(d, dtype=torch.float32))
    assert isinstance(qt, torch.Tensor) and qt.dtype == torch.float32
    np.testing.assert_allclose(qt.numpy(), q, atol=1e-6)
    torch.testing.assert_close(q_model_to_dvrk(qt), torch.as_tensor(d, dtype=torch.float32))
    # scalar form agrees with the vector form
    np.testing.assert_allclose(np.array(dvrk_to_model(*d[1, 2])), q[1, 2], atol=0)


def _feasible_dvrk(n):
    return np.stack([RNG.uniform(-P_MAX, P_MAX, n), RNG.uniform(-Y_MAX, Y_MAX, n), RNG.uniform(J_MIN, J_MAX, n)], 1)


def test_contains_accepts_feasible_and_rejects_each_violated_limit():
    q_ok = q_dvrk_to_model(_feasible_dvrk(200))
    assert LIM.contains(q_ok).all()
    assert LIM.contains(torch.as_tensor(q_ok)).all()
    corners = q_dvrk_to_model(np.array([[P_MAX, Y_MAX, J_MAX], [-P_MAX, -Y_MAX, J_MIN]]))
    assert LIM.contains(corners).all()
    eps = 1e-6
    for bad in ([P_MAX + eps, 0, 0], [-P_MAX - eps, 0, 0], [0, Y_MAX + eps, 0], [0, -Y_MAX - eps, 0],
                [0, 0, J_MAX + eps], [0, 0, J_MIN - eps]):
        assert not LIM.contains(q_dvrk_to_model(np.array(bad, dtype=float))), bad


def test_point_inside_the_urdf_box_but_outside_the_coupled_limits_is_rejected(builtin_tool):
    j1, j2 = builtin_tool.joints["jaw_1"], builtin_tool.joints["jaw_2"]
    cases = [
        np.array([0.0, 2.0, 1.5]),      # yaw 1.75 rad (> 80 deg), jaw 0.5
        np.array([0.0, -1.5, -2.0]),    # yaw -1.75 rad
        np.array([0.0, -0.5, 0.5]),     # jaw -1.0 rad (jaws crossed by 57 deg)
        np.array([0.0, 1.5, -1.5]),     # jaw 3.0 rad (opened 172 deg)
    ]
    for q in cases:
        assert j1.lower <= q[1] <= j1.upper and j2.lower <= q[2] <= j2.upper, "case must be inside the URDF box"
        assert not LIM.contains(q), q
        p = LIM.project(q)
        assert LIM.contains(p)


def _nearest_feasible_qp(q):
    """Independent reference: minimise |x - q|^2 over model joints with the coupled limits as constraints."""
    A = np.array([[1.0, 0, 0], [0, 0.5, 0.5], [0, 1.0, -1.0]])
    lo, hi = np.array([-P_MAX, -Y_MAX, J_MIN]), np.array([P_MAX, Y_MAX, J_MAX])
    cons = [{"type": "ineq", "fun": lambda x: A @ x - lo, "jac": lambda x: A},
            {"type": "ineq", "fun": lambda x: hi - A @ x, "jac": lambda x: -A}]
    x0 = q_dvrk_to_model(np.zeros(3))
    r = minimize(lambda x: np.sum((x - q) ** 2), x0, jac=lambda x: 2 * (x - q), constraints=cons,
                 method="SLSQP", options={"ftol": 1e-14, "maxiter": 200})
    assert r.success
    return r.x


def test_project_is_feasible_nearest_and_idempotent():
    q_bad = RNG.uniform(-3.5, 3.5, size=(40, 3))
    p = LIM.project(q_bad)
    assert LIM.contains(p).all()
    for qi, pi in zip(q_bad, p):
        ref = _nearest_feasible_qp(qi)
        assert np.linalg.norm(qi - pi) <= np.linalg.norm(qi - ref) + 1e-9
        np.testing.assert_allclose(pi, ref, atol=1e-6)
    np.testing.assert_allclose(LIM.project(p), p, atol=1e-15)
    q_ok = q_dvrk_to_model(_feasible_dvrk(50))
    np.testing.assert_allclose(LIM.project(q_ok), q_ok, atol=1e-15)


def test_project_torch_matches_numpy_and_keeps_gradients_inside():
    q_bad = RNG.uniform(-3, 3, size=(30, 3))
    pt = LIM.project(torch.as_tensor(q_bad))
    np.testing.assert_allclose(pt.numpy(), LIM.project(q_bad), atol=1e-15)
    x = torch.tensor([0.1, 0.3, 0.1], dtype=torch.float64, requires_grad=True)   # interior: identity map
    LIM.project(x).sum().backward()
    torch.testing.assert_close(x.grad, torch.ones(3, dtype=torch.float64))


def test_unbounded_parametrisation_is_a_bijection_onto_the_feasible_set():
    u = torch.as_tensor(RNG.normal(scale=3.0, size=(500, 3)))
    u[:5] = torch.tensor([[40.0, -40.0, 40.0], [-40.0, 40.0, -40.0], [0, 0, 0], [1e3, 0, 0], [0, -1e3, 0]],
                         dtype=torch.float64)
    q = LIM.from_unbounded(u)
    assert q.shape == (500, 3)
    assert LIM.contains(q).all()
    # u = 0 is the centre of the dVRK box
    centre = np.array([0.0, 0.0, 0.5 * (J_MIN + J_MAX)])
    np.testing.assert_allclose(q_model_to_dvrk(q[2].numpy()), centre, atol=1e-15)
    # inverse both ways (away from saturation, where tanh is invertible in float64)
    um = torch.as_tensor(RNG.normal(scale=2.0, size=(200, 3)))
    torch.testing.assert_close(LIM.to_unbounded(LIM.from_unbounded(um)), um, atol=1e-9, rtol=0)
    q_in = torch.as_tensor(q_dvrk_to_model(_feasible_dvrk(200) * 0.999))
    torch.testing.assert_close(LIM.from_unbounded(LIM.to_unbounded(q_in)), q_in, atol=1e-12, rtol=0)
    # numpy input to to_unbounded gives the same numbers
    np.testing.assert_allclose(LIM.to_unbounded(q_in.numpy()), LIM.to_unbounded(q_in).numpy(), atol=1e-12)


def test_to_unbounded_is_finite_on_the_boundary_and_gradients_flow():
    edge = torch.as_tensor(q_dvrk_to_model(np.array([[P_MAX, -Y_MAX, J_MIN], [-P_MAX, Y_MAX, J_MAX]])))
    u = LIM.to_unbounded(edge)
    assert torch.isfinite(u).all()
    torch.testing.assert_close(LIM.from_unbounded(u), edge, atol=1e-5, rtol=0)
    x = torch.tensor([0.2, -0.1, 0.4], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(LIM.from_unbounded, (x,))


def test_custom_limits():
    lim = JointLimits(pitch=(-1.0, 1.0), yaw=(-0.5, 0.5), jaw=(-0.698132, 1.39626))
    assert lim.contains(q_dvrk_to_model(np.array([0.9, 0.4, -0.6])))
    assert not LIM.contains(q_dvrk_to_model(np.array([0.9, 0.4, -0.6])))
    assert not lim.contains(q_dvrk_to_model(np.array([0.0, 0.6, 0.0])))
    assert math.isclose(lim.as_degrees()["yaw"][1], math.degrees(0.5))


def test_roll_twin_is_an_involution_rolled_half_a_turn_with_pitch_and_yaw_negated():
    from surgipose.joints import q_model_to_dvrk, roll_twin

    rng = np.random.default_rng(3)
    T = np.tile(np.eye(4), (5, 1, 1))
    R = np.linalg.qr(rng.normal(size=(5, 3, 3)))[0]
    T[:, :3, :3] = R * np.sign(np.linalg.det(R))[:, None, None]           # random proper rotations
    T[:, :3, 3] = rng.normal(size=(5, 3))
    q = q_dvrk_to_model(rng.uniform(-0.5, 0.5, (5, 3)))
    Tw, qw = roll_twin(T, q)
    np.testing.assert_allclose(Tw[:, :3, 2], T[:, :3, 2], atol=1e-12)      # same shaft axis and origin
    np.testing.assert_allclose(Tw[:, :3, 3], T[:, :3, 3], atol=1e-12)
    np.testing.assert_allclose(Tw[:, :3, 0], -T[:, :3, 0], atol=1e-12)     # x turned over
    d, dw = q_model_to_dvrk(q), q_model_to_dvrk(qw)
    np.testing.assert_allclose(dw, d * np.array([-1, -1, 1]), atol=1e-12)
    T2, q2 = roll_twin(Tw, qw)
    np.testing.assert_allclose(T2, T, atol=1e-12)
    np.testing.assert_allclose(q2, q, atol=1e-12)
    T1, q1 = roll_twin(T[0], q[0])                                         # unbatched
    np.testing.assert_allclose(T1, Tw[0])
    np.testing.assert_allclose(q1, qw[0])
