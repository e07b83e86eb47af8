"""surgipose.smooth: the running median and the robust local fit remove isolated spikes, keep motion,
never cross gaps or re-initialisations, and keep the table consistent (tool tip = FK of the smoothed
state); the local fit averages jitter that a median keeps."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgipose.joints import q_dvrk_to_model
from surgipose.smooth import SmoothConfig, smooth_table
from surgipose.table import KinematicsTable

N = 30


def _states():
    t = np.arange(N) / 30.0
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.stack([0.9 + 0.3 * t, 0.2 * t, 0.5 + 0.1 * t], 1)).as_matrix()
    T[:, :3, 3] = np.stack([0.01 * t, -0.005 * t, 0.09 + 0.01 * t], 1)
    q = q_dvrk_to_model(np.stack([0.3 * t, 0.2 - 0.1 * t, 0.4 + 0.0 * t], 1))
    return T, q


def _table(model, T, q, status):
    return KinematicsTable.from_states(model, np.arange(N), np.arange(N) / 30.0, T, q,
                                       {"status": np.array(status, dtype=object)})


def test_isolated_spikes_are_removed_and_smooth_motion_kept(builtin_tool):
    T, q = _states()
    T2, q2 = T.copy(), q.copy()
    q2[10] = q_dvrk_to_model(np.array([0.3 * 10 / 30, 0.2 - 0.1 * 10 / 30, 0.4 + 0.25]))   # jaw +14 deg once
    T2[20, :3, 3] += [0.004, 0.0, 0.0]                                                    # 4 mm off once
    T2[15, :3, :3] = Rotation.from_rotvec([0.0, 0.15, 0.0]).as_matrix() @ T[15, :3, :3]   # 8.6 deg off once
    st = ["reinitialised"] + ["tracked"] * (N - 1)
    s = smooth_table(_table(builtin_tool, T2, q2, st), builtin_tool, SmoothConfig(5, method="median"))
    truth = _table(builtin_tool, T, q, st)
    assert np.abs(s.dvrk[10, 2] - truth.dvrk[10, 2]) < 0.02
    assert np.linalg.norm(s.T_camera_shaft[20, :3, 3] - T[20, :3, 3]) < 5e-4
    ang = Rotation.from_matrix(s.T_camera_shaft[15, :3, :3] @ T[15, :3, :3].T).magnitude()
    assert ang < 0.02                             # 8.6 deg spike -> within a frame step of the motion
    # linear motion passes a median unchanged (away from the ends of the segment)
    np.testing.assert_allclose(s.T_camera_shaft[3:8, :3, 3], T[3:8, :3, 3], atol=1e-12)
    np.testing.assert_allclose(s.q[25:28], q[25:28], atol=1e-12)
    # the tool tip is the FK of the smoothed state
    fk = KinematicsTable.from_states(builtin_tool, s.frame, s.time_s, s.T_camera_shaft, s.q)
    np.testing.assert_allclose(s.T_camera_tooltip, fk.T_camera_tooltip, atol=1e-12)
    assert list(s.extras["status"]) == st


def _jump_and_gap(T, q):
    """The states with a re-initialisation at frame 12 that jumps 20 mm and no mask at frame 20."""
    T2 = T.copy()
    T2[12:, :3, 3] += [0.02, 0.0, 0.0]
    st = ["reinitialised"] + ["tracked"] * (N - 1)
    st[12] = "reinitialised"
    st[20] = "no_mask"
    T2[20] = np.nan
    q2 = q.copy()
    q2[20] = np.nan
    return T2, q2, st


def test_gaps_and_reinitialisations_split_the_segments(builtin_tool):
    T, q = _states()
    T2, q2, st = _jump_and_gap(T, q)
    s = smooth_table(_table(builtin_tool, T2, q2, st), builtin_tool, SmoothConfig(7, method="median"))
    # frames next to the jump are smoothed only with their own side
    np.testing.assert_allclose(s.T_camera_shaft[10:12, :3, 3], T2[10:12, :3, 3], atol=3e-4)
    np.testing.assert_allclose(s.T_camera_shaft[12:15, :3, 3], T2[12:15, :3, 3], atol=3e-4)
    assert np.isnan(s.T_camera_tooltip[20]).all() and s.extras["status"][20] == "no_mask"
    # a frame whose window holds fewer than 3 valid frames of its segment is left as it is
    st2 = ["tracked", "lost", "tracked", "lost"] + ["tracked"] * (N - 4)
    T3 = T2.copy()
    T3[2, :3, 3] += 0.003
    s2 = smooth_table(_table(builtin_tool, T3, q, st2), builtin_tool, SmoothConfig(3, method="median"))
    np.testing.assert_allclose(s2.T_camera_shaft[2], T3[2])


def test_window_must_be_odd_and_rows_in_order(builtin_tool):
    with pytest.raises(ValueError, match="odd"):
        SmoothConfig(4)
    with pytest.raises(ValueError, match="odd"):
        SmoothConfig(11, jaw_window=2)
    with pytest.raises(ValueError, match="method"):
        SmoothConfig(11, method="mean")
    T, q = _states()
    t = _table(builtin_tool, T, q, ["tracked"] * N)
    rev = KinematicsTable(t.frame[::-1].copy(), t.time_s[::-1].copy(), t.T_camera_shaft[::-1].copy(), t.q[::-1].copy(),
                          t.T_camera_tooltip[::-1].copy(), {"status": t.extras["status"][::-1].copy()})
    with pytest.raises(ValueError, match="frame order"):
        smooth_table(rev, builtin_tool)
    one = smooth_table(t, builtin_tool, SmoothConfig(1))
    np.testing.assert_allclose(one.T_camera_shaft, t.T_camera_shaft, atol=1e-12)


def _accelerating_states():
    """States with acceleration in every coordinate (a quadratic fit follows them, a linear one lags)."""
    t = np.arange(N) / 30.0
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.stack([0.9 + 0.3 * t + 0.8 * t**2, 0.2 * t, 0.5 - 0.6 * t**2], 1)).as_matrix()
    T[:, :3, 3] = np.stack([0.01 * t + 0.04 * t**2, -0.005 * t, 0.09 + 0.03 * t**2], 1)
    q = q_dvrk_to_model(np.stack([0.3 * t - 0.9 * t**2, 0.2 - 0.1 * t + 0.5 * t**2, 0.4 + 0.0 * t], 1))
    return T, q


def _errors(model, s, T, q):
    ang = np.degrees(Rotation.from_matrix(s.T_camera_shaft[:, :3, :3] @ np.transpose(T[:, :3, :3], (0, 2, 1))).magnitude())
    return (np.linalg.norm(s.T_camera_shaft[:, :3, 3] - T[:, :3, 3], axis=1) * 1e3, ang,
            np.degrees(np.abs(s.dvrk - _table(model, T, q, ["tracked"] * N).dvrk)))


def test_local_fit_follows_accelerating_motion_and_averages_jitter(builtin_tool):
    T, q = _accelerating_states()
    st = ["reinitialised"] + ["tracked"] * (N - 1)
    exact = smooth_table(_table(builtin_tool, T, q, st), builtin_tool, SmoothConfig(11, method="local"))
    pos, ang, jnt = _errors(builtin_tool, exact, T, q)
    assert pos.max() < 0.01 and ang.max() < 0.05 and jnt.max() < 0.05      # a quadratic passes unchanged
    # per-frame jitter: 1 mm, 2 deg about a random axis, 2 deg on each joint
    rng = np.random.default_rng(0)
    Tn, qn = T.copy(), q.copy()
    Tn[:, :3, 3] += rng.normal(0, 1e-3 / np.sqrt(3), (N, 3))
    Tn[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(2) / np.sqrt(3), (N, 3))).as_matrix() @ T[:, :3, :3]
    d = _table(builtin_tool, T, q, st).dvrk + rng.normal(0, np.radians(2), (N, 3))
    qn = q_dvrk_to_model(d)
    noisy = _table(builtin_tool, Tn, qn, st)
    raw = _errors(builtin_tool, noisy, T, q)
    loc = _errors(builtin_tool, smooth_table(noisy, builtin_tool, SmoothConfig(11, method="local")), T, q)
    med = _errors(builtin_tool, smooth_table(noisy, builtin_tool, SmoothConfig(5, method="median")), T, q)
    for k in range(2):                            # position, rotation: the local fit averages more than the median
        assert loc[k].mean() < 0.7 * raw[k].mean() and loc[k].mean() < med[k].mean(), (k, raw[k].mean(), loc[k].mean(), med[k].mean())
    assert loc[2][:, :2].mean() < 0.7 * raw[2][:, :2].mean()              # wrist pitch and yaw
    np.testing.assert_allclose(smooth_table(noisy, builtin_tool, SmoothConfig(11, method="local")).dvrk[:, 2],
                               smooth_table(noisy, builtin_tool, SmoothConfig(5, method="median")).dvrk[:, 2])  # jaw: median of 5


def test_local_fit_drops_a_bad_frame_from_its_neighbours(builtin_tool):
    T, q = _accelerating_states()
    st = ["reinitialised"] + ["tracked"] * (N - 1)
    T2 = T.copy()
    T2[15, :3, 3] += [0.008, 0.0, 0.0]            # one frame 8 mm off
    T2[15, :3, :3] = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix() @ T[15, :3, :3]   # and 17 deg
    s = smooth_table(_table(builtin_tool, T2, q, st), builtin_tool, SmoothConfig(11, method="local"))
    pos, ang, _ = _errors(builtin_tool, s, T, q)
    assert pos.max() < 0.05 and ang.max() < 0.1, (pos.max(), ang.max())   # the bad frame too, from its neighbours
    fk = KinematicsTable.from_states(builtin_tool, s.frame, s.time_s, s.T_camera_shaft, s.q)
    np.testing.assert_allclose(s.T_camera_tooltip, fk.T_camera_tooltip, atol=1e-12)
    # without the robust weights the bad frame drags its neighbours
    plain = smooth_table(_table(builtin_tool, T2, q, st), builtin_tool, SmoothConfig(11, method="local", robust_iters=1))
    assert _errors(builtin_tool, plain, T, q)[0][12:19].max() > 0.3


def test_local_fit_stays_within_its_segment(builtin_tool):
    T, q = _accelerating_states()
    T2, q2, st = _jump_and_gap(T, q)
    s = smooth_table(_table(builtin_tool, T2, q2, st), builtin_tool, SmoothConfig(11, method="local"))
    np.testing.assert_allclose(s.T_camera_shaft[8:20, :3, 3], T2[8:20, :3, 3], atol=1e-5)   # each side fitted alone
    assert np.isnan(s.T_camera_tooltip[20]).all() and s.extras["status"][20] == "no_mask"
