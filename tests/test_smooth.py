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


# ------------------------------------------------------------------ information-weighted smoothing

def _info(H_diag, n=N):
    """The same information matrix for every frame, and a constant fit cost (scale 1.5 / 1)."""
    return np.tile(np.diag(H_diag), (n, 1, 1)), np.ones(n)


def test_information_fills_in_what_a_mask_does_not_show_and_keeps_what_it_does(builtin_tool):
    """Frames whose roll about the camera z axis their masks barely show (weak information there) and
    whose x position they pin (strong information): the roll noise is filled in from the neighbours
    (constant-velocity prior) while a sharp kink of the well-seen x motion is kept frame for frame."""
    T, q = _states()
    T[16:, 0, 3] += 0.002 * np.arange(1, N - 15)              # x: 2 mm / frame more from frame 16 on (a kink)
    noise = 0.08 * (-1.0) ** np.arange(N)                     # +-4.6 deg of roll, alternating
    T2 = T.copy()
    T2[:, :3, :3] = Rotation.from_rotvec(noise[:, None] * [0.0, 0.0, 1.0]).as_matrix() @ T[:, :3, :3]
    H = [1e12, 1e12, 1e-3, 1e12, 1e12, 1e12, 1e12, 1e12, 1e12]          # omega_z barely seen
    st = ["reinitialised"] + ["tracked"] * (N - 1)
    s = smooth_table(_table(builtin_tool, T2, q, st), builtin_tool, SmoothConfig(method="information"),
                     information=_info(H))
    roll_err = lambda X: np.abs(Rotation.from_matrix(X[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2)).as_rotvec()[:, 2])
    assert roll_err(s.T_camera_shaft)[2:-2].mean() < 0.2 * roll_err(T2)[2:-2].mean()
    assert np.abs(s.T_camera_shaft[:, :3, 3] - T[:, :3, 3]).max() < 1e-5          # the kink is not rounded
    assert np.allclose(s.q, q, atol=1e-5)
    # without the information the same prior rounds the kink (what the information keeps)
    s0 = smooth_table(_table(builtin_tool, T2, q, st), builtin_tool, SmoothConfig(method="information"),
                      information=_info([1e-3] * 9))
    assert np.abs(s0.T_camera_shaft[14:18, 0, 3] - T[14:18, 0, 3]).max() > 2e-4
    # the tool tip is FK of the smoothed state
    from surgipose.table import KinematicsTable as KT
    fk = KT.from_states(builtin_tool, s.frame, s.time_s, s.T_camera_shaft, s.q, {})
    assert np.allclose(fk.T_camera_tooltip, s.T_camera_tooltip, atol=1e-9)


def test_information_scale_follows_the_videos_fit_cost(builtin_tool):
    """The same information counts for more on a video whose fits cost less (clean masks): its
    frames move less from their (median-filtered) fits toward the prior's straight line."""
    T, q = _states()
    rng = np.random.default_rng(1)
    T2 = T.copy()
    T2[:, :3, 3] += rng.normal(0, 5e-4, (N, 3))
    st = ["reinitialised"] + ["tracked"] * (N - 1)
    H = np.tile(np.eye(9) * 1e6, (N, 1, 1))
    med = smooth_table(_table(builtin_tool, T2, q, st), builtin_tool, SmoothConfig(5, method="median"))
    moved = []
    for c in (1.0, 1e-3):       # the running median first, then each frame held by its information
        s = smooth_table(_table(builtin_tool, T2, q, st), builtin_tool, SmoothConfig(5, method="information"),
                         information=(H, np.full(N, c)))
        moved.append(np.abs(s.T_camera_shaft[:, :3, 3] - med.T_camera_shaft[:, :3, 3]).mean())
    assert moved[1] < 0.2 * moved[0]


def test_information_smoothing_stays_within_its_segment_and_keeps_the_jaw_median(builtin_tool):
    T, q = _states()
    T2, q2 = T.copy(), q.copy()
    T2[15:, :3, 3] += [0.02, 0.0, 0.0]                   # a 20 mm jump at a re-initialisation
    q2[8] = q_dvrk_to_model(np.array([0.3 * 8 / 30, 0.2 - 0.1 * 8 / 30, 0.4 + 0.3]))   # one jaw spike
    st = ["reinitialised"] + ["tracked"] * 14 + ["reinitialised"] + ["tracked"] * (N - 16)
    st[22] = "no_mask"
    tab = _table(builtin_tool, T2, q2, st)
    tab.T_camera_shaft[22] = np.nan
    tab.q[22] = np.nan
    tab.T_camera_tooltip[22] = np.nan
    H, c = _info([1e3] * 9)                              # weak: the prior dominates inside a segment
    H[22], c[22] = 0.0, np.nan
    s = smooth_table(tab, builtin_tool, SmoothConfig(method="information"), information=(H, c))
    assert np.abs(s.T_camera_shaft[[13, 14], 0, 3] - T2[[13, 14], 0, 3]).max() < 2e-4      # not dragged by the jump
    assert np.abs(s.T_camera_shaft[[15, 16], 0, 3] - T2[[15, 16], 0, 3]).max() < 2e-4
    assert np.isnan(s.T_camera_shaft[22]).all()
    truth = _table(builtin_tool, T, q, ["tracked"] * N)
    assert abs(s.dvrk[8, 2] - truth.dvrk[8, 2]) < 0.02                                       # the jaw: median


def test_information_method_needs_matching_information(builtin_tool):
    T, q = _states()
    tab = _table(builtin_tool, T, q, ["tracked"] * N)
    with pytest.raises(ValueError, match="needs each frame's information"):
        smooth_table(tab, builtin_tool, SmoothConfig(method="information"))
    with pytest.raises(ValueError, match="do not match the table's 30 rows"):
        smooth_table(tab, builtin_tool, SmoothConfig(method="information"), information=_info([1.0] * 9, N - 1))
    with pytest.raises(ValueError, match="accel_position must be > 0"):
        SmoothConfig(method="information", accel_position=0.0)


def _information_scene(builtin_tool, kind, n, grow: bool = False):
    """A 320 x 240 camera, ``n`` states of a smooth trajectory, the renderer ``kind`` ("mesh" | "cones")
    and the mesh's masks of the first two states (``grow``: dilated by 1 px) -> (cam, T, q, r, masks)."""
    import torch
    from scipy.ndimage import binary_dilation

    from surgipose.camera import Camera
    from surgipose.render.mesh import MeshRenderer

    from runs_helpers import smooth_trajectory

    cam = Camera(np.array([[450.0, 0, 159.5], [0, 450.0, 119.5], [0, 0, 1]]), 320, 240)
    _, T, q = smooth_trajectory(n)
    mesh = MeshRenderer(builtin_tool)
    if kind == "mesh":
        r = mesh
    else:
        from surgipose.render.fit import get_primitives
        from surgipose.render.primitives import PrimitiveRenderer

        r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    masks = {}
    for i in range(2):
        m = mesh.render(torch.tensor(T[i])[None], torch.tensor(q[i])[None], torch.tensor(cam.K),
                        (240, 320)).alpha[0].numpy() > 0.5
        masks[i] = binary_dilation(m) if grow else m
    return cam, T, q, r, masks


@pytest.mark.parametrize("kind", ["mesh", "cones"])
def test_frame_information_is_the_fits_gauss_newton_matrix(builtin_tool, kind):
    """frame_information on rendered masks: symmetric positive semi-definite, a near-zero cost at the
    true state and more at a moved one, zero for a frame without a mask; its gradient-free quadratic
    predicts the cost of a small move (H is the J^T J of that cost)."""
    from surgipose.smooth import frame_information

    cam, T, q, r, masks = _information_scene(builtin_tool, kind, 3)
    tab = KinematicsTable.from_states(builtin_tool, np.arange(3), np.arange(3) / 30.0, T, q, {})
    H, c = frame_information(r, tab, cam, masks.get)
    assert H.shape == (3, 9, 9) and np.allclose(H, np.swapaxes(H, 1, 2))
    assert np.linalg.eigvalsh(H[:2]).min() > -1e-9 * np.abs(H[:2]).max()
    assert (H[2] == 0).all() and np.isnan(c[2]) and c[0] < 5e-3
    d = np.zeros(9)
    d[3] = 3e-4                                            # 0.3 mm across the image
    T_moved = T.copy()
    T_moved[0, :3, 3] += d[3:6]
    moved = KinematicsTable.from_states(builtin_tool, np.arange(3), np.arange(3) / 30.0, T_moved, q, {})
    _, c_moved = frame_information(r, moved, cam, masks.get)
    assert c_moved[0] > c[0]
    assert 0.3 < (c_moved[0] - c[0]) / (d @ H[0] @ d) < 3.0


def test_information_sd_is_the_spread_of_the_states_that_covariance_draws(builtin_tool):
    """The standard deviations of ``information_sd`` equal the spread of states drawn from the
    covariance cost x H^-1 of the increments [omega, dt, dq] (R = Exp(omega) R, t = t + dt, q = q + dq):
    the dVRK joints' and the tool tip's in the camera frame (which catches a wrong order, sign or
    lever arm in the tip's Jacobian); a joint the information does not hold gets a very large sd, a
    fit without a cost none."""
    from surgipose.geometry import rotvec_to_matrix
    from surgipose.joints import q_model_to_dvrk
    from surgipose.smooth import SD_COLS, information_sd

    rng = np.random.default_rng(4)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.4, -0.9, 0.3]).as_matrix()
    T[:3, 3] = [0.01, -0.02, 0.09]
    q = q_dvrk_to_model(np.radians([20.0, -15.0, 30.0]))
    L = rng.normal(size=(9, 9))
    H = L @ L.T + 0.5 * np.eye(9)
    for k, f in ((slice(3, 6), 100.0), (slice(6, 9), 3.0)):   # stiffer translation and joints: the rotation's
        H[k] *= f                 # lever arm to the tip (~1 cm from the shaft frame's origin) matters as much
        H[:, k] *= f              # as they do, and all are correlated
    cost = 2e-7
    sd = information_sd(builtin_tool, T, q, H, cost)
    assert sd.shape == (len(SD_COLS),) and np.all(sd > 0)
    x = rng.multivariate_normal(np.zeros(9), cost * np.linalg.inv(H), size=4000)
    tips, joints = [], []
    for dx in x:
        Tn = T.copy()
        Tn[:3, :3] = rotvec_to_matrix(dx[:3]) @ T[:3, :3]
        Tn[:3, 3] += dx[3:6]
        tips.append((Tn @ builtin_tool.fk_numpy(q + dx[6:])["tooltip"])[:3, 3])
        joints.append(q_model_to_dvrk(q + dx[6:]))
    tips, joints = np.array(tips), np.array(joints)
    np.testing.assert_allclose(sd[:3], joints.std(0), rtol=0.05)
    np.testing.assert_allclose(sd[3], np.sqrt(np.trace(np.cov(tips.T))), rtol=0.05)
    Hs = H.copy()                 # jaw_1 and jaw_2 not held at all: the jaw opening and the yaw unknown
    Hs[7:, :] = Hs[:, 7:] = 0.0
    big = information_sd(builtin_tool, T, q, Hs, cost)
    assert np.isfinite(big).all() and big[1] > 100 * sd[1] and big[2] > 100 * sd[2]
    assert abs(big[0] / sd[0] - 1.0) < 0.5            # the pitch still held
    assert np.isnan(information_sd(builtin_tool, T, q, H, np.nan)).all()
    assert np.isnan(information_sd(builtin_tool, T, q, np.zeros((9, 9)), cost)).all()


def test_information_smoothing_survives_directions_no_frame_shows(builtin_tool):
    """Frames whose view hides both jaws (no information at all in two directions, as a noisy track of
    a closed jaw pair seen edge-on gives): the system must stay solvable. Its ridge was relative to
    those directions' own (zero) information, 1e-21: singular to machine precision, so the jaws came
    back up to 80 deg off (or NaN, and a crash converting the rotations, on a real track).  Now the
    unseen yaw follows the constant-velocity prior within its inputs' range, every row finite."""
    import warnings

    n = 60
    t = np.arange(n) / 30.0
    H = np.tile(np.diag([5e3, 1.7e4, 2e3, 1.7e7, 5e6, 2e5, 40.0, 0.0, 0.0]), (n, 1, 1))   # jaw_1, jaw_2: nothing
    st = np.array(["reinitialised"] + ["tracked"] * (n - 1), dtype=object)
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = Rotation.from_rotvec(np.stack([0.9 + 0.3 * t, 0.2 * t, 0.5 + 0.1 * t], 1)
                                            + rng.normal(0, 0.02, (n, 3))).as_matrix()
        T[:, :3, 3] = np.stack([0.01 * t, -0.005 * t, 0.09 + 0.01 * t], 1) + rng.normal(0, 1e-3, (n, 3))
        q = q_dvrk_to_model(np.stack([0.3 * t, 0.2 - 0.1 * t, 0.4 + 0.0 * t], 1) + rng.normal(0, 0.1, (n, 3)))
        tab = KinematicsTable.from_states(builtin_tool, np.arange(n), t, T, q, {"status": st})
        med = smooth_table(tab, builtin_tool, SmoothConfig(5, method="median"))
        with warnings.catch_warnings():
            warnings.simplefilter("error")               # no "matrix is exactly singular"
            s = smooth_table(tab, builtin_tool, SmoothConfig(5, method="information"),
                             information=(H, rng.uniform(0.01, 0.03, n)))
        assert np.isfinite(s.T_camera_shaft).all() and np.isfinite(s.q).all()
        yaw, yaw_m = s.dvrk[:, 1], med.dvrk[:, 1]
        assert yaw.min() > yaw_m.min() - 0.05 and yaw.max() < yaw_m.max() + 0.05
        assert np.abs(yaw - yaw_m).max() < 0.3


@pytest.mark.parametrize("kind", ["mesh", "cones"])
def test_frame_information_with_the_mask_offset_eliminated(builtin_tool, kind):
    """With ``offset_prior`` the information is the state's with the mask's uniform dilation / erosion
    eliminated: the plain information less one positive rank-1 term (the Schur complement of the
    offset's column), less depth information (a mask's width tells depth and offset alike), and a
    cost no higher than the plain one on a dilated mask."""
    from surgipose.smooth import frame_information

    cam, T, q, r, masks = _information_scene(builtin_tool, kind, 2, grow=True)
    tab = KinematicsTable.from_states(builtin_tool, np.arange(2), np.arange(2) / 30.0, T, q, {})
    H, c = frame_information(r, tab, cam, masks.get)
    Ho, co = frame_information(r, tab, cam, masks.get, offset_prior=0.1)
    for i in range(2):
        D = H[i] - Ho[i]
        w = np.linalg.eigvalsh(D)
        # per crop one rank-1 term: at most two positive eigenvalues, none negative
        assert w.min() > -1e-9 * w.max() and w.max() > 1e-3 * np.abs(H[i]).max()
        assert (w > 1e-6 * w.max()).sum() <= 2
        e = np.zeros(9)
        e[5] = 1.0                                          # the increment's depth (camera z) translation
        assert e @ Ho[i] @ e < e @ H[i] @ e
        assert co[i] < c[i]


def test_an_unseen_yaw_comes_to_rest_instead_of_running_on(builtin_tool):
    """A yaw seen while it turns at 3 deg / frame, then hidden to the segment's end (its information
    ~0, as a closed jaw pair seen edge-on gives) while the fits hold it still: the constant-velocity
    prior alone runs it on at its last speed, into the 80 deg limit (67 deg past the fits; a tracked
    built-in tissue lift went from 2.9 to 6.7 mm ADE that way). The yaw's velocity prior brings it to
    rest within 13 deg of the fits, the seen frames still kept."""
    n, seen = 60, 12
    t = np.arange(n) / 30.0
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.stack([0.9 + 0.3 * t, 0.2 * t, 0.5 + 0.1 * t], 1)).as_matrix()
    T[:, :3, 3] = np.stack([0.01 * t, -0.005 * t, 0.09 + 0.01 * t], 1)
    yaw = np.radians(np.minimum(np.arange(n), seen - 1) * 3.0 - 20.0)
    q = q_dvrk_to_model(np.stack([0.2 + 0 * t, yaw, 0.3 + 0 * t], 1))
    tab = KinematicsTable.from_states(builtin_tool, np.arange(n), t, T, q,
                                      {"status": np.array(["reinitialised"] + ["tracked"] * (n - 1), dtype=object)})
    H = np.tile(np.diag([1e4] * 6 + [1e4, 1e4, 1e4]), (n, 1, 1))
    H[seen:, 7:, 7:] = 1e4 * np.array([[1.0, -1.0], [-1.0, 1.0]]) / 2      # the jaw opening seen, the yaw not
    ends = {}
    for v in (None, SmoothConfig().velocity_yaw):
        s = smooth_table(tab, builtin_tool, SmoothConfig(5, method="information", velocity_yaw=v),
                         information=(H, np.ones(n)))
        ends[v] = np.degrees(s.dvrk[:, 1] - tab.dvrk[:, 1])
        assert np.abs(ends[v][2:seen - 3]).max() < 1.0                  # the seen turn is kept either way
    assert ends[None][-1] > 40.0
    rest = ends[SmoothConfig().velocity_yaw][-10:]
    assert np.abs(rest).max() < 15.0 and np.ptp(rest) < 0.5
    with pytest.raises(ValueError, match="velocity_yaw"):
        SmoothConfig(velocity_yaw=0.0)
