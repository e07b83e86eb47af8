"""surgipose.evaluate: metrics against known perturbations, failure accounting, CLI and files."""
import csv
import json
import math

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from conftest import LND_2026, need_shared
from surgipose import cli
from surgipose.camera import Camera
from surgipose.camera_io import write_ros_camera_info
from surgipose.evaluate import ADD_POINTS, add_model_points, evaluate, per_frame_errors
from surgipose.joints import q_dvrk_to_model
from surgipose.table import SHAFT_COLS, KinematicsTable, read_csv

N = 40
FPS = 30.0


def _gt_states(n=N, seed=0):
    """A smooth trajectory in front of the camera: T_camera_shaft (n,4,4) and model joints (n,3)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    ph = rng.uniform(0, 2 * np.pi, 8)
    T = np.tile(np.eye(4), (n, 1, 1))
    # shaft roughly pointing into the scene and down-right, rolling and swinging slowly
    rv = np.stack([0.9 + 0.2 * np.sin(2.0 * t + ph[0]), 0.3 * np.sin(1.3 * t + ph[1]),
                   0.5 + 0.6 * np.sin(0.8 * t + ph[2])], 1)
    T[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    T[:, :3, 3] = np.stack([0.01 * np.sin(1.5 * t + ph[3]), 0.008 * np.sin(1.1 * t + ph[4]),
                            0.09 + 0.01 * np.sin(0.9 * t + ph[5])], 1)
    d = np.stack([0.9 * np.sin(1.7 * t + ph[6]), 0.8 * np.sin(1.2 * t + ph[7]), 0.5 + 0.4 * np.sin(2.3 * t)], 1)
    return T, q_dvrk_to_model(d)


def _table(model, T_cs, q, frames=None, status=None):
    n = len(q)
    frames = np.arange(n) if frames is None else np.asarray(frames)
    extras = {"status": np.array(status, dtype=object)} if status is not None else None
    return KinematicsTable.from_states(model, frames, frames / FPS, T_cs, q, extras)


@pytest.fixture(scope="module")
def gt_states():
    return _gt_states()


@pytest.fixture(scope="module")
def gt(builtin_tool, gt_states):
    return _table(builtin_tool, *gt_states)


ERROR_KEYS = ["ade_mm", "fde_mm", "position_error_median_mm", "position_error_p95_mm", "position_error_rmse_mm",
              "position_error_max_mm", "error_x_mean_mm", "error_y_mean_mm", "error_z_mean_mm", "error_x_std_mm",
              "error_y_std_mm", "error_z_std_mm", "rotation_error_mean_deg", "rotation_error_median_deg",
              "shaft_direction_error_mean_deg", "shaft_direction_error_median_deg", "wrist_pitch_mae_deg",
              "wrist_pitch_median_deg", "wrist_yaw_mae_deg", "wrist_yaw_median_deg", "jaw_mae_deg", "jaw_median_deg",
              "add_mean_mm", "add_median_mm", "reprojection_error_mean_px", "reprojection_error_median_px",
              "shape_ade_mm", "shape_fde_mm", "shape_rotation_error_mean_deg"]


def test_self_comparison_is_exactly_zero(builtin_tool, gt):
    r = evaluate(gt, gt, builtin_tool, Camera.default())
    for k in ERROR_KEYS:
        assert r[k] == 0.0, k
    assert r["n_frames"] == r["n_valid"] == N and r["n_failed"] == 0 and r["failed_fraction"] == 0.0
    assert r["within_5mm_5deg_fraction"] == 1.0 and r["add_pass_rate"] == 1.0
    assert r["fde_frame"] == N - 1 and r["shape_reference_frame"] == 0
    assert r["add_threshold_mm"] == pytest.approx(0.1 * 2 * builtin_tool.shaft_radius * 1e3)


def test_plus_2mm_camera_z_on_every_frame(builtin_tool, gt_states, gt):
    T, q = gt_states
    T2 = T.copy()
    T2[:, 2, 3] += 0.002                       # the whole tool 2 mm further from the camera
    cam = Camera.default()
    r = evaluate(_table(builtin_tool, T2, q), gt, builtin_tool, cam)
    for k in ("ade_mm", "fde_mm", "position_error_median_mm", "position_error_p95_mm", "position_error_max_mm",
              "error_z_mean_mm", "error_z_mae_mm", "add_mean_mm", "add_median_mm"):
        assert r[k] == pytest.approx(2.0, abs=1e-9), k
    for k in ("error_x_mean_mm", "error_y_mean_mm", "error_x_std_mm", "error_y_std_mm", "error_z_std_mm",
              "rotation_error_mean_deg", "shaft_direction_error_mean_deg", "wrist_pitch_mae_deg", "wrist_yaw_mae_deg",
              "jaw_mae_deg", "shape_ade_mm", "shape_fde_mm", "shape_rotation_error_mean_deg"):
        assert r[k] == pytest.approx(0.0, abs=1e-9), k
    assert r["within_5mm_5deg_fraction"] == 1.0
    assert r["add_pass_rate"] == 0.0                   # 2 mm > 10 % of the 8.4 mm diameter
    # reprojection: pinhole by hand
    p = gt.T_camera_tooltip[:, :3, 3]
    uv = lambda P: np.stack([cam.fx * P[:, 0] / P[:, 2] + cam.cx, cam.fy * P[:, 1] / P[:, 2] + cam.cy], 1)
    e = np.linalg.norm(uv(p + [0, 0, 0.002]) - uv(p), axis=1)
    assert r["reprojection_error_mean_px"] == pytest.approx(e.mean(), rel=1e-9)
    assert r["reprojection_error_median_px"] == pytest.approx(np.median(e), rel=1e-9)
    assert r["reprojection_n"] == N


def test_per_axis_std_is_the_population_std_and_percentiles(builtin_tool, gt_states, gt):
    T, q = gt_states
    T2 = T.copy()
    T2[:, 2, 3] += np.where(np.arange(N) % 2 == 0, 0.001, 0.003)      # +1 / +3 mm alternately
    T2[:, 0, 3] -= 0.0005
    r = evaluate(_table(builtin_tool, T2, q), gt, builtin_tool)
    assert r["error_z_mean_mm"] == pytest.approx(2.0, abs=1e-9)
    assert r["error_z_std_mm"] == pytest.approx(1.0, abs=1e-9)
    assert r["error_x_mean_mm"] == pytest.approx(-0.5, abs=1e-9) and r["error_x_std_mm"] == pytest.approx(0, abs=1e-9)
    e = np.sqrt(0.5 ** 2 + np.where(np.arange(N) % 2 == 0, 1.0, 3.0) ** 2)
    assert r["ade_mm"] == pytest.approx(e.mean(), abs=1e-9)
    assert r["position_error_median_mm"] == pytest.approx(np.median(e), abs=1e-9)
    assert r["position_error_p95_mm"] == pytest.approx(math.sqrt(0.25 + 9), abs=1e-9)
    assert r["fde_mm"] == pytest.approx(e[-1], abs=1e-9)


def test_three_degrees_extra_wrist_pitch(builtin_tool, gt_states, gt):
    T, q = gt_states
    delta = math.radians(3.0)
    r = evaluate(_table(builtin_tool, T, q + [delta, 0, 0]), gt, builtin_tool)
    assert r["wrist_pitch_mae_deg"] == pytest.approx(3.0, abs=1e-9)
    assert r["wrist_pitch_median_deg"] == pytest.approx(3.0, abs=1e-9)
    assert r["wrist_pitch_mean_signed_deg"] == pytest.approx(3.0, abs=1e-9)
    assert r["wrist_yaw_mae_deg"] == pytest.approx(0, abs=1e-9) and r["jaw_mae_deg"] == pytest.approx(0, abs=1e-9)
    # a rotation by 3 deg about the pitch axis (shaft-frame y through the origin)
    assert r["rotation_error_mean_deg"] == pytest.approx(3.0, abs=1e-7)
    assert r["rotation_error_median_deg"] == pytest.approx(3.0, abs=1e-7)
    assert r["shaft_direction_error_mean_deg"] == pytest.approx(0.0, abs=1e-9)
    tip = builtin_tool.fk_numpy(q)["tooltip"][:, :3, 3]
    radius = np.linalg.norm(tip[:, [0, 2]], axis=1)                  # distance of the tip from the pitch axis
    chord = 2 * radius * math.sin(delta / 2) * 1e3
    assert r["ade_mm"] == pytest.approx(chord.mean(), abs=1e-9)
    assert r["fde_mm"] == pytest.approx(chord[-1], abs=1e-9)
    assert r["within_5mm_5deg_fraction"] == 1.0
    # ADD: every wrist/jaw point moves on a circle about the pitch axis, the shaft stays
    pts = add_model_points(builtin_tool)
    T0 = builtin_tool.fk_numpy(q[0])
    d = []
    for ln, p in pts.items():
        ps = p @ T0[ln][:3, :3].T + T0[ln][:3, 3]
        rr = np.linalg.norm(ps[:, [0, 2]], axis=1)
        d.append(np.zeros(len(p)) if builtin_tool.link_parts[ln] == "shaft" else 2 * rr * math.sin(delta / 2))
    pf = per_frame_errors(_table(builtin_tool, T, q + [delta, 0, 0]), gt, builtin_tool)
    assert pf["add_mm"][0] == pytest.approx(np.concatenate(d).mean() * 1e3, abs=1e-9)


def test_add_points_cover_the_distal_tool(builtin_tool):
    pts = add_model_points(builtin_tool)
    T0 = builtin_tool.fk_numpy(np.zeros(3))
    assert abs(sum(len(p) for p in pts.values()) - ADD_POINTS) <= 0
    assert set(pts) == set(builtin_tool.geometry_links)
    z = pts["shaft_link"] @ T0["shaft_link"][2, :3] + T0["shaft_link"][2, 3]
    assert z.min() >= -0.010 and z.max() < 0.005            # the 300 mm built-in shaft is cut to 10 mm
    jaw_share = sum(len(p) for ln, p in pts.items() if builtin_tool.link_parts[ln] in ("jaw_1", "jaw_2")) / ADD_POINTS
    assert jaw_share > 0.05
    again = add_model_points(builtin_tool)
    for ln in pts:
        np.testing.assert_array_equal(pts[ln], again[ln])


def test_yaw_and_jaw_errors(builtin_tool, gt_states, gt):
    T, q = gt_states
    r = evaluate(_table(builtin_tool, T, q + [0, math.radians(2), math.radians(2)]), gt, builtin_tool)
    assert r["wrist_yaw_mae_deg"] == pytest.approx(2.0, abs=1e-9)
    assert r["jaw_mae_deg"] == pytest.approx(0.0, abs=1e-9) and r["wrist_pitch_mae_deg"] == 0.0
    assert r["rotation_error_mean_deg"] == pytest.approx(2.0, abs=1e-7)
    # opening the jaws by 2 deg more leaves the dVRK tool tip where it was
    r = evaluate(_table(builtin_tool, T, q + [0, math.radians(1), -math.radians(1)]), gt, builtin_tool)
    assert r["jaw_mae_deg"] == pytest.approx(2.0, abs=1e-9) and r["jaw_mean_signed_deg"] == pytest.approx(2.0)
    assert r["wrist_yaw_mae_deg"] == pytest.approx(0.0, abs=1e-9)
    assert r["ade_mm"] == pytest.approx(0.0, abs=1e-9) and r["rotation_error_mean_deg"] == pytest.approx(0, abs=1e-6)
    assert r["add_mean_mm"] > 1e-3                     # but the jaws moved


def _rotate_about_tip(T_cs, tip, axis, angle):
    R = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = tip - R @ tip
    return G @ T_cs


def test_within_5mm_and_5deg_thresholds(builtin_tool, gt_states, gt):
    T, q = gt_states
    T2 = T.copy()
    tips = gt.T_camera_tooltip[:, :3, 3]
    for i in range(N):
        axis = np.cross(T[i, :3, 2], [1.0, 0.0, 0.0])                  # perpendicular to the shaft
        ang = math.radians(6.0 if i < 10 else 4.0)
        T2[i] = _rotate_about_tip(T[i], tips[i], axis, ang)
    T2[30:, 0, 3] += 0.006                                            # 6 mm off in x for the last 10
    r = evaluate(_table(builtin_tool, T2, q), gt, builtin_tool)
    pf = per_frame_errors(_table(builtin_tool, T2, q), gt, builtin_tool)
    np.testing.assert_allclose(pf["rot_err_deg"][:10], 6.0, atol=1e-7)
    np.testing.assert_allclose(pf["rot_err_deg"][10:], 4.0, atol=1e-7)
    np.testing.assert_allclose(pf["shaft_err_deg"], np.where(np.arange(N) < 10, 6.0, 4.0), atol=1e-7)
    np.testing.assert_allclose(pf["pos_err_mm"][:30], 0.0, atol=1e-9)
    np.testing.assert_allclose(pf["pos_err_mm"][30:], 6.0, atol=1e-9)
    assert r["within_5mm_5deg_count"] == 20 and r["within_5mm_5deg_fraction"] == pytest.approx(0.5)


def test_missing_nan_and_lost_frames_are_failures(builtin_tool, gt_states, gt):
    T, q = gt_states
    keep = np.setdiff1d(np.arange(N), [3, 17, N - 1])                 # three frames missing, the last one too
    Tp, qp = T[keep].copy(), q[keep].copy()
    status = ["tracked"] * len(keep)
    nan_frames, lost_frame = [5, 20], 30
    for f in nan_frames:
        i = int(np.flatnonzero(keep == f)[0])
        qp[i] = np.nan
    i_lost = int(np.flatnonzero(keep == lost_frame)[0])
    status[i_lost] = "lost"
    frames = np.concatenate([keep, [N + 5, N + 6]])                  # two estimate rows beyond the GT
    Tp = np.concatenate([Tp, T[:2]])
    qp = np.concatenate([qp, q[:2]])
    pred = _table(builtin_tool, Tp, qp, frames=frames, status=status + ["tracked"] * 2)
    r = evaluate(pred, gt, builtin_tool)
    assert r["n_frames"] == N and r["n_missing"] == 3 and r["n_invalid"] == 3 and r["n_failed"] == 6
    assert r["n_valid"] == N - 6
    assert r["missing_frames"] == [3, 17, N - 1] and r["invalid_frames"] == sorted(nan_frames + [lost_frame])
    assert r["missing_fraction"] == pytest.approx(3 / N) and r["failed_fraction"] == pytest.approx(6 / N)
    assert r["n_extra_pred_frames"] == 2 and r["extra_pred_frames"] == [N + 5, N + 6]
    # the valid frames are perfect: zero errors, but failures are not within the thresholds
    assert r["ade_mm"] == 0.0 and r["add_mean_mm"] == 0.0
    assert r["within_5mm_5deg_fraction"] == pytest.approx((N - 6) / N)
    assert r["add_pass_rate"] == pytest.approx((N - 6) / N) and r["add_pass_count"] == N - 6
    assert r["fde_frame"] == N - 2                                    # last frame with a valid estimate


def test_invalid_ground_truth_rows_are_excluded(builtin_tool, gt_states):
    T, q = gt_states
    qg = q.copy()
    qg[[4, 9]] = np.nan
    gt = _table(builtin_tool, T, qg)
    r = evaluate(_table(builtin_tool, T, q), gt, builtin_tool)
    assert r["n_gt_rows"] == N and r["n_gt_invalid"] == 2 and r["gt_invalid_frames"] == [4, 9]
    assert r["n_frames"] == N - 2 and r["n_failed"] == 0 and r["within_5mm_5deg_fraction"] == 1.0


def test_nothing_valid(builtin_tool, gt_states, gt):
    T, q = gt_states
    pred = _table(builtin_tool, T[:3], np.full((3, 3), np.nan), frames=[0, 1, 2])
    r = evaluate(pred, gt, builtin_tool, Camera.default())
    assert r["n_valid"] == 0 and r["n_failed"] == N and r["failed_fraction"] == 1.0
    assert r["ade_mm"] is None and r["fde_mm"] is None and r["add_mean_mm"] is None
    assert r["within_5mm_5deg_fraction"] == 0.0 and r["add_pass_rate"] == 0.0
    json.dumps(r, allow_nan=False)


def test_trajectory_shape_ignores_a_rigid_offset_but_sees_drift(builtin_tool, gt_states, gt):
    T, q = gt_states
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec([0.05, -0.1, 0.2]).as_matrix()
    G[:3, 3] = [0.004, -0.003, 0.01]
    r = evaluate(_table(builtin_tool, G @ T, q), gt, builtin_tool)        # e.g. a wrong camera extrinsic
    assert r["ade_mm"] > 1.0
    assert r["shape_ade_mm"] == pytest.approx(0.0, abs=1e-9) and r["shape_fde_mm"] == pytest.approx(0.0, abs=1e-9)
    assert r["shape_rotation_error_mean_deg"] == pytest.approx(0.0, abs=1e-6)
    # a drift of 0.1 mm per frame along camera x: relative error grows linearly from the first frame
    Td = T.copy()
    Td[:, 0, 3] += 1e-4 * np.arange(N)
    r = evaluate(_table(builtin_tool, Td, q), gt, builtin_tool)
    assert r["shape_fde_mm"] == pytest.approx(0.1 * (N - 1), abs=1e-9)
    assert r["shape_ade_mm"] == pytest.approx(0.1 * np.arange(N).mean(), abs=1e-9)
    assert r["ade_mm"] == pytest.approx(0.1 * np.arange(N).mean(), abs=1e-9)
    assert r["error_x_std_mm"] == pytest.approx(0.1 * np.arange(N).std(), abs=1e-9)


def test_shaft_pose_is_derived_when_the_table_lacks_it(builtin_tool, gt_states, gt, tmp_path):
    T, q = gt_states
    pred = _table(builtin_tool, T, q + [0.05, 0.02, -0.03])
    full = evaluate(pred, gt, builtin_tool)
    pred.T_camera_shaft = np.full_like(pred.T_camera_shaft, np.nan)
    gt2 = KinematicsTable(gt.frame, gt.time_s, np.full_like(gt.T_camera_shaft, np.nan), gt.q, gt.T_camera_tooltip)
    derived = evaluate(pred, gt2, builtin_tool)
    for k in ("add_mean_mm", "shaft_direction_error_mean_deg", "ade_mm"):
        assert derived[k] == pytest.approx(full[k], abs=1e-9), k


def test_duplicate_frames_are_an_error(builtin_tool, gt_states, gt):
    T, q = gt_states
    from surgipose.evaluate import EvaluationError

    with pytest.raises(EvaluationError, match="frame 2"):
        evaluate(_table(builtin_tool, T[:4], q[:4], frames=[0, 1, 2, 2]), gt, builtin_tool)


# ----------------------------------------------------------------------------- CLI


def _cli(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    o = capsys.readouterr()
    return rc, o.out, o.err


def test_cli_end_to_end_outputs(builtin_tool, gt_states, gt, tmp_path, capsys):
    T, q = gt_states
    T2 = T.copy()
    T2[:, 2, 3] += 0.002
    pred_p, gt_p = tmp_path / "pred.csv", tmp_path / "gt.csv"
    keep = np.arange(1, N)
    _table(builtin_tool, T2[keep], q[keep], frames=keep).write_csv(pred_p)
    gt.write_csv(gt_p)
    cam_p = write_ros_camera_info(Camera.default(), tmp_path / "cam.yaml")
    out, js, plots = tmp_path / "out", tmp_path / "m.json", tmp_path / "figs"
    rc, stdout, err = _cli(["evaluate", pred_p, gt_p, "--camera", cam_p, "--json", js, "--plots", plots,
                            "--out", out], capsys)
    assert rc == 0, err
    assert "ADE / FDE" in stdout and "2.000 / 2.000" in stdout and "reprojection" in stdout
    r = json.loads(js.read_text())
    lib = evaluate(read_csv(pred_p), read_csv(gt_p), builtin_tool, Camera.default())
    for k in ERROR_KEYS + ["within_5mm_5deg_fraction", "add_pass_rate", "n_missing", "missing_fraction"]:
        assert r[k] == pytest.approx(lib[k], abs=1e-12), k
    assert r["ade_mm"] == pytest.approx(2.0, abs=1e-9) and r["n_missing"] == 1 and r["missing_frames"] == [0]
    assert r["missing_fraction"] == pytest.approx(1 / N)
    assert r["within_5mm_5deg_fraction"] == pytest.approx((N - 1) / N)
    assert r["camera"] is not None and r["reprojection_n"] == N - 1
    assert all(k.endswith(("_mm", "_deg", "_px", "_fraction", "_rate")) for k in r
               if isinstance(r[k], float) and not k.startswith("n_"))
    for name in ("trajectory_3d.png", "axis_error.png", "joints.png"):
        with Image.open(plots / name) as im:
            assert im.format == "PNG" and im.size[0] > 300 and im.size[1] > 300
    with open(out / "per_frame.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == N and rows[0]["state"] == "missing" and rows[0]["pos_err_mm"] == ""
    assert float(rows[5]["err_z_mm"]) == pytest.approx(2.0, abs=1e-9)
    assert not (out / "metrics.json").exists()           # --json given explicitly wins over --out
    # --out alone writes everything under it
    rc, _, _ = _cli(["evaluate", pred_p, gt_p, "--out", tmp_path / "o2"], capsys)
    assert rc == 0
    assert (tmp_path / "o2/metrics.json").is_file() and (tmp_path / "o2/plots/joints.png").is_file()


def test_cli_with_a_urdf_tool(builtin_tool, gt, tmp_path, capsys):
    urdf = need_shared(LND_2026)
    gt_p = tmp_path / "gt.csv"
    gt.write_csv(gt_p)
    rc, stdout, err = _cli(["evaluate", gt_p, gt_p, "--tool", urdf, "--json", tmp_path / "m.json"], capsys)
    assert rc == 0, err
    r = json.loads((tmp_path / "m.json").read_text())
    assert r["tool"] == "dvrk_lnd_006_ee" and r["add_threshold_mm"] == pytest.approx(0.874, abs=0.003)
    assert r["add_mean_mm"] == 0.0 and r["ade_mm"] == 0.0


def _bad_files(tmp_path, gt):
    good = tmp_path / "good.csv"
    gt.write_csv(good)
    with open(good, newline="") as f:
        rows = list(csv.reader(f))
    ragged = tmp_path / "ragged.csv"
    with open(ragged, "w", newline="") as f:
        csv.writer(f).writerows(rows[:3] + [rows[3][:5]] + rows[4:])
    wrong = tmp_path / "wrong_columns.csv"
    wrong.write_text("time,x,y,z\n0,1,2,3\n")
    nonnum = tmp_path / "nonnumeric.csv"
    rows2 = [list(r) for r in rows]
    rows2[2][rows2[0].index("tz")] = "far"
    with open(nonnum, "w", newline="") as f:
        csv.writer(f).writerows(rows2)
    dup = tmp_path / "duplicate.csv"
    with open(dup, "w", newline="") as f:
        csv.writer(f).writerows(rows + [rows[1]])
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe" * 20)
    return good, [ragged, wrong, nonnum, dup, binary, tmp_path / "absent.csv"]


def test_cli_malformed_inputs_give_one_line_errors(gt, tmp_path, capsys):
    good, bad = _bad_files(tmp_path, gt)
    for b in bad:
        for argv in (["evaluate", b, good], ["evaluate", good, b]):
            rc, out, err = _cli(argv, capsys)
            assert rc == 2, (b, out)
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("surgipose evaluate: error:") and b.name in lines[0], err
    cam = tmp_path / "cam.yaml"
    cam.write_text("just: text\n")
    rc, out, err = _cli(["evaluate", good, good, "--camera", cam], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "cam.yaml" in err
    rc, out, err = _cli(["evaluate", good, good, "--tool", tmp_path / "none.urdf"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "none.urdf" in err


def test_cli_unwritable_output_is_a_one_line_error(gt, tmp_path, capsys):
    good = tmp_path / "good.csv"
    gt.write_csv(good)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, out, err = _cli(["evaluate", good, good, "--json", blocker / "m.json"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "file" in err


def test_csv_round_trip_keeps_metrics(builtin_tool, gt_states, gt, tmp_path):
    """Metrics through files equal in-memory metrics (the table stores what evaluate needs)."""
    T, q = gt_states
    pred = _table(builtin_tool, T, q + [0.02, -0.01, 0.03])
    pred.write_csv(tmp_path / "p.csv")
    gt.write_csv(tmp_path / "g.csv")
    a = evaluate(pred, gt, builtin_tool)
    b = evaluate(read_csv(tmp_path / "p.csv"), read_csv(tmp_path / "g.csv"), builtin_tool)
    for k in ERROR_KEYS:
        if a[k] is not None:
            assert b[k] == pytest.approx(a[k], abs=1e-9), k
    # without the shaft columns in the files, the shaft pose is derived and the metrics hold
    for name in ("p.csv", "g.csv"):
        with open(tmp_path / name, newline="") as f:
            rows = list(csv.reader(f))
        keep = [i for i, h in enumerate(rows[0]) if h not in SHAFT_COLS]
        with open(tmp_path / name, "w", newline="") as f:
            csv.writer(f).writerows([[r[i] for i in keep] for r in rows])
    c = evaluate(read_csv(tmp_path / "p.csv"), read_csv(tmp_path / "g.csv"), builtin_tool)
    assert c["add_mean_mm"] == pytest.approx(a["add_mean_mm"], abs=1e-9)


# ----------------------------------------------------------------------------- synthetic ground truth


def test_synthetic_gt_video_evaluates_to_zero(builtin_tool, tmp_path, capsys):
    """Render a short GT video (built-in tool, 4 frames, 96x72), then evaluate its gt.csv via the CLI."""
    video = pytest.importorskip("surgipose.synth.video")
    cam = Camera(np.array([[120.0, 0, 47.5], [0, 120.0, 35.5], [0, 0, 1]]), 96, 72, np.zeros(5), "tiny")
    res = video.render_video(tmp_path / "syn", builtin_tool, cam, "tissue_lift", n_frames=4, seed=1, tissue=False,
                             sensor_noise=None, mask_noise=None)
    gt_p, cam_p = tmp_path / "syn/gt.csv", tmp_path / "syn/camera.yaml"
    gt = read_csv(gt_p)
    assert len(gt) == 4 and gt.valid.all()
    # the ground truth agrees with the rendered masks: the yaw-pin centre projects onto the tool
    pin = (gt.T_camera_shaft @ builtin_tool.fk_numpy(gt.q)["yaw_axis_link"])[:, :3, 3]
    uv = cam.project(pin)
    for i, (u, v) in enumerate(uv):
        m = np.asarray(Image.open(tmp_path / f"syn/masks/{i:06d}.png"))
        iu, iv = int(round(u)), int(round(v))
        if 1 <= iu < cam.width - 1 and 1 <= iv < cam.height - 1:
            assert m[iv - 1:iv + 2, iu - 1:iu + 2].max() > 0, f"frame {i}: pin at ({u:.1f}, {v:.1f}) off the mask"
    # an estimate equal to the rendered trajectory: exactly zero error through `surgipose evaluate`
    traj = res["trajectory"]
    pred_p = tmp_path / "pred.csv"
    KinematicsTable.from_states(builtin_tool, np.arange(len(traj)), traj.times, traj.T_camera_shaft,
                                traj.q).write_csv(pred_p)
    js = tmp_path / "m.json"
    rc, out, err = _cli(["evaluate", pred_p, gt_p, "--camera", cam_p, "--json", js], capsys)
    assert rc == 0, err
    r = json.loads(js.read_text())
    for k in ERROR_KEYS:
        assert r[k] == 0.0, k
    assert r["n_frames"] == 4 and r["n_failed"] == 0 and r["within_5mm_5deg_fraction"] == 1.0
    assert r["add_pass_rate"] == 1.0 and r["reprojection_n"] >= 1
    # and 1 mm along the optical axis is seen as exactly that
    T1 = traj.T_camera_shaft.copy()
    T1[:, 2, 3] += 0.001
    KinematicsTable.from_states(builtin_tool, np.arange(len(traj)), traj.times, T1, traj.q).write_csv(pred_p)
    rc, out, err = _cli(["evaluate", pred_p, gt_p, "--json", js], capsys)
    r = json.loads(js.read_text())
    assert rc == 0 and r["ade_mm"] == pytest.approx(1.0, abs=1e-9) and r["error_z_mean_mm"] == pytest.approx(1.0)


def test_roll_twin_estimates_are_counted_as_twins_not_within(builtin_tool, gt_states, gt):
    from surgipose.joints import roll_twin

    T, q = gt_states
    Tw, qw = roll_twin(T, q)
    T2, q2 = T.copy(), q.copy()
    T2[:15], q2[:15] = Tw[:15], qw[:15]                    # the first 15 frames are the truth's twin
    pf = per_frame_errors(_table(builtin_tool, T2, q2), gt, builtin_tool)
    r = evaluate(_table(builtin_tool, T2, q2), gt, builtin_tool)
    np.testing.assert_allclose(pf["twin_pos_err_mm"][:15], 0.0, atol=1e-9)
    np.testing.assert_allclose(pf["twin_rot_err_deg"][:15], 0.0, atol=1e-5)
    assert (pf["rot_err_deg"][:15] > 90).all()             # the twin's tip frame is turned over
    assert r["within_5mm_5deg_count"] == N - 15
    assert r["twin_5mm_5deg_count"] == 15 and r["twin_5mm_5deg_fraction"] == pytest.approx(15 / N)
    self_r = evaluate(gt, gt, builtin_tool)
    assert self_r["twin_5mm_5deg_count"] == 0              # within the truth is never also counted as a twin


def test_within_frames_needs_a_valid_estimate_within_both_thresholds():
    """The per-frame rule behind within_5mm_5deg and twin_5mm_5deg (and the benches' failing frames): a
    frame counts only where the estimate is valid and both its tip and tool-tip-frame errors are within
    the thresholds (exactly on a threshold counts; NaN never does); the twin rule reads the twin's errors."""
    from surgipose.evaluate import WITHIN_DEG, WITHIN_MM, within_frames

    pf = {"valid": np.array([True, True, True, True, False, True]),
          "pos_err_mm": np.array([1.0, WITHIN_MM, 6.0, np.nan, 1.0, 1.0]),
          "rot_err_deg": np.array([1.0, WITHIN_DEG, 1.0, 1.0, 1.0, 179.0]),
          "twin_pos_err_mm": np.array([1.0, 9.0, 9.0, 9.0, 1.0, 1.0]),
          "twin_rot_err_deg": np.array([179.0, 179.0, 179.0, 179.0, 1.0, 1.0])}
    np.testing.assert_array_equal(within_frames(pf), [True, True, False, False, False, False])
    np.testing.assert_array_equal(within_frames(pf, twin=True), [False, False, False, False, False, True])
