"""Camera files in each format (written here, read back) and hand-eye inputs."""
import json

import numpy as np
import pytest

from conftest import BENCH, need_shared
from surgipose.camera import Camera, CameraError
from surgipose.camera_io import load_camera, write_camera_json, write_opencv_camera, write_ros_camera_info
from surgipose.geometry import np_invert, np_transform, rotvec_to_matrix
from surgipose.handeye import HandEyeError, load_hand_eye, table_to_base_frame

K = np.array([[812.5, 0.0, 321.25], [0.0, 809.75, 238.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.11, 0.0012, -0.0007, 0.02])
P = np.array([[790.0, 0.0, 330.0, 0.0], [0.0, 790.0, 240.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def _cam():
    return Camera(K, 640, 480, DIST, "endo")


def _same(c, K_=K, d=DIST, w=640, h=480):
    np.testing.assert_allclose(c.K, K_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.dist[: len(d)], d, rtol=0, atol=1e-12)
    assert (c.width, c.height) == (w, h)


def test_ros_camera_info(tmp_path):
    p = write_ros_camera_info(_cam(), tmp_path / "left.yaml")
    _same(load_camera(p))
    np.testing.assert_allclose(load_camera(p, rectified=True).K, K)       # P = [K | 0]
    from surgipose.camera_io import is_stereo

    assert not is_stereo(p)          # one camera: `track --stereo` uses it as it is


def test_resized_camera_sees_the_same_rays():
    """A resized stream's camera: every point lands at the same place relative to the pixel grid
    ((u + 0.5) s - 0.5), with the distortion kept; another aspect ratio scales each axis."""
    cam = Camera(np.array([[910.0, 0.5, 322.0], [0, 905.0, 241.0], [0, 0, 1]]), 640, 480,
                 np.array([-0.2, 0.1, 0.001, -0.002, 0.0]))
    small = cam.resized(320, 240)
    assert (small.width, small.height) == (320, 240)
    np.testing.assert_array_equal(small.dist, cam.dist)
    pts = np.array([[0.01, -0.02, 0.1], [-0.03, 0.01, 0.12], [0.0, 0.0, 0.08]])
    np.testing.assert_allclose(small.project(pts), (cam.project(pts) + 0.5) * 0.5 - 0.5, atol=1e-9)
    np.testing.assert_allclose(cam.resized(640, 480).K, cam.K)
    wide = cam.resized(1280, 720)
    np.testing.assert_allclose(wide.project(pts, distort=False),
                               (cam.project(pts, distort=False) + 0.5) * [2.0, 1.5] - 0.5, atol=1e-9)


def test_ros2_camera_info_dump(tmp_path):
    p = tmp_path / "info.yaml"
    p.write_text("header: {frame_id: left}\nheight: 480\nwidth: 640\ndistortion_model: plumb_bob\n"
                 f"d: {DIST.tolist()}\nk: {K.ravel().tolist()}\nr: {np.eye(3).ravel().tolist()}\n"
                 f"p: {P.ravel().tolist()}\n")
    _same(load_camera(p))
    c = load_camera(p, rectified=True)
    _same(c, P[:, :3], np.zeros(5))


@pytest.mark.parametrize("ext", ["xml", "yaml"])
def test_opencv_filestorage(tmp_path, ext):
    p = write_opencv_camera(_cam(), tmp_path / f"calib.{ext}", P=P)
    head = p.read_text()[:40]
    assert head.startswith("<?xml") if ext == "xml" else head.startswith("%YAML")   # OpenCV 4: %YAML:1.0, 5: %YAML 1.2
    _same(load_camera(p))
    _same(load_camera(p, rectified=True), P[:, :3], np.zeros(5))


def test_opencv_classic_yaml_by_hand(tmp_path):
    """The %YAML:1.0 form OpenCV 4's calibration sample writes (PyYAML cannot read it)."""
    p = tmp_path / "out_camera_data.yml"
    p.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
                 "   rows: 3\n   cols: 3\n   dt: d\n   data: [ " + ", ".join(repr(float(x)) for x in K.ravel()) + " ]\n"
                 "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
                 "   data: [ " + ", ".join(repr(float(x)) for x in DIST) + " ]\n")
    _same(load_camera(p))


def test_opencv_stereo_names(tmp_path):
    import cv2

    p = tmp_path / "stereo.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("imageSize", np.array([[720], [576]], dtype=np.float64))
    for s, k in (("1", K), ("2", K * np.array([[1.01], [1.01], [1]]))):
        fs.write("M" + s, k)
        fs.write("D" + s, DIST.reshape(1, 5))
    fs.release()
    _same(load_camera(p), w=720, h=576)
    right = load_camera(p, camera="right")
    assert right.fx == pytest.approx(K[0, 0] * 1.01) and right.name.endswith("_right")


@pytest.mark.parametrize("form", ["json_K", "json_fx", "yaml_plain"])
def test_plain_files(tmp_path, form):
    if form == "json_K":
        p = write_camera_json(_cam(), tmp_path / "cam.json", P=P)
    elif form == "json_fx":
        p = tmp_path / "cam.json"
        p.write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "dist": DIST.tolist(),
                                 "image_size": [640, 480]}))
    else:
        p = tmp_path / "cam.yaml"
        p.write_text(f"K: {K.tolist()}\nD: {DIST.tolist()}\nwidth: 640\nheight: 480\n")
    _same(load_camera(p))


def test_camera_file_errors(tmp_path):
    p = tmp_path / "nok.yaml"
    p.write_text("image_width: 640\nimage_height: 480\ndistortion_coefficients: {data: [0,0,0,0,0]}\n")
    with pytest.raises(CameraError, match="no intrinsics"):
        load_camera(p)
    p.write_text(f"K: {K.tolist()}\n")
    with pytest.raises(CameraError, match="image size missing"):
        load_camera(p)
    assert load_camera(p, width=640, height=480).width == 640
    with pytest.raises(CameraError, match="no projection matrix"):
        load_camera(p, rectified=True, width=640, height=480)
    p.write_text(f"K: {K.tolist()}\nwidth: 640\nheight: 480\ndistortion_model: equidistant\nD: [0.1, 0, 0, 0]\n")
    with pytest.raises(CameraError, match="fisheye"):
        load_camera(p)
    p.write_text("K: [[1, 2], [3]\n")
    with pytest.raises(CameraError, match="invalid YAML"):
        load_camera(p)
    with pytest.raises(CameraError, match="not found"):
        load_camera(tmp_path / "missing.yaml")


def test_cli_one_line_for_a_camera_without_K(tmp_path):
    import subprocess
    import sys

    p = tmp_path / "nok.json"
    p.write_text(json.dumps({"width": 640, "height": 480}))
    code = ("import sys\nfrom surgipose.errors import SurgiposeError\nfrom surgipose.camera_io import load_camera\n"
            "try:\n    load_camera(sys.argv[1])\nexcept SurgiposeError as e:\n    print(e, file=sys.stderr); sys.exit(2)\n")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip() == f"{p}: camera file has no intrinsics (camera_matrix / K missing)"


def test_real_opencv_xml_from_the_2016_tool_tracking_data():
    p = need_shared(BENCH / "ye2016-davinci-tooltrack/original/out_camera_data.xml")
    left = load_camera(p)
    assert (left.width, left.height) == (720, 576)
    assert left.fx == pytest.approx(854.73544723081682) and left.fy == pytest.approx(935.12673390478210)
    assert left.cx == pytest.approx(319.27085947812736) and left.cy == pytest.approx(254.39946155923977)
    np.testing.assert_allclose(left.dist, [-0.23338846774464198, 0.1480334274934392, -0.0058272881006412982,
                                           0.001001121490976874, 0.0])
    right = load_camera(p, camera="right")
    assert right.fx == pytest.approx(846.53089466434074)
    from surgipose.camera_io import is_stereo

    assert is_stereo(p)


# ----------------------------------------------------------------------------- hand-eye

T_CB = np_transform(rotvec_to_matrix([0.3, -1.2, 0.4]), [0.05, -0.02, 0.18])


def test_dvrk_registration_json_forms(tmp_path):
    ocv = tmp_path / "PSM1-registration-open-cv.json"
    ocv.write_text(json.dumps({"base-frame": {"reference-frame": "/left", "transform": T_CB.tolist()}}))
    np.testing.assert_allclose(load_hand_eye(ocv), T_CB, atol=1e-12)
    # the -dVRK file is a '"base-frame": {...}' fragment in the dVRK camera axes (x, y flipped)
    dv = tmp_path / "PSM1-registration-dVRK.json"
    flipped = np.diag([-1.0, -1, 1, 1]) @ T_CB
    dv.write_text('"base-frame": ' + json.dumps({"reference-frame": "/left", "transform": flipped.tolist()}) + "\n")
    np.testing.assert_allclose(load_hand_eye(dv), T_CB, atol=1e-12)
    suj = tmp_path / "suj.json"
    suj.write_text(json.dumps({"name": "PSM1", "measured_cp": T_CB.tolist()}))
    with pytest.raises(HandEyeError, match="relative to the ECM"):
        load_hand_eye(suj)


def test_named_matrices_units_and_errors(tmp_path):
    p = tmp_path / "he.json"
    p.write_text(json.dumps({"T_base_camera": np_invert(T_CB).tolist()}))
    np.testing.assert_allclose(load_hand_eye(p), T_CB, atol=1e-12)
    mm = T_CB.copy()
    mm[:3, 3] *= 1000
    p.write_text(json.dumps({"T_camera_base": mm.ravel().tolist()}))
    with pytest.raises(HandEyeError, match="millimetres"):
        load_hand_eye(p)
    np.testing.assert_allclose(load_hand_eye(p, units="mm"), T_CB, atol=1e-12)
    p.write_text(json.dumps(T_CB.tolist()))
    with pytest.raises(HandEyeError, match="does not say its direction"):
        load_hand_eye(p)
    bad = T_CB.copy()
    bad[:3, :3] *= 1.2
    p.write_text(json.dumps({"T_camera_base": bad.tolist()}))
    with pytest.raises(HandEyeError, match="not a proper rotation"):
        load_hand_eye(p)


def test_table_to_base_frame(tmp_path, builtin_tool):
    from runs_helpers import make_table

    tab = make_table(builtin_tool, 8)
    base = table_to_base_frame(tab, T_CB)
    np.testing.assert_allclose(T_CB @ base.T_camera_tooltip[3], tab.T_camera_tooltip[3], atol=1e-12)
    np.testing.assert_allclose(T_CB @ base.T_camera_shaft[5], tab.T_camera_shaft[5], atol=1e-12)
    np.testing.assert_array_equal(base.q, tab.q)
    base.write_csv(tmp_path / "base.csv")          # still a kinematics table
    from surgipose.table import read_csv

    np.testing.assert_allclose(read_csv(tmp_path / "base.csv").T_camera_tooltip, base.T_camera_tooltip, atol=1e-12)


def test_real_opencv_handeye_xml():
    p = need_shared(BENCH / "ye2016-davinci-tooltrack/original/out_handeye_data.xml")
    with pytest.raises(HandEyeError, match="pass the arm"):
        load_hand_eye(p)
    T = load_hand_eye(p, arm="psm1", units="mm")      # bHc_psm1: base_H_camera, millimetres
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(np.linalg.norm([1.6302822675776323, 92.473718431250703,
                                                                      -57.359375063515081]) / 1000, rel=1e-6)


def test_track_cli_camera_without_K(tmp_path, capsys):
    """A camera file missing K stops `surgipose track` with one line and exit code 2."""
    from surgipose.cli import main

    p = tmp_path / "cam.yaml"
    p.write_text("image_width: 640\nimage_height: 480\n")
    rc = main(["track", str(tmp_path / "v.mp4"), "--camera", str(p), "--masks", str(tmp_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == f"surgipose track: error: {p}: camera file has no intrinsics (camera_matrix / K missing)"


def test_distort_pixels_matches_opencv_and_inverts_undistortion():
    import cv2

    K = np.array([[450.0, 0, 160.0], [0, 455.0, 118.0], [0, 0, 1]])
    d = np.array([-0.3, 0.08, 0.001, -0.002, 0.0])
    cam = Camera(K, 320, 240, d)
    uv = np.array([[10.0, 12.0], [160.0, 118.0], [300.5, 200.25], [40.0, 230.0]])
    got = cam.distort_pixels(uv)
    rays = np.linalg.solve(K, np.vstack([uv.T, np.ones(len(uv))])).T
    ref = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)[0][:, 0]
    np.testing.assert_allclose(got, ref, atol=1e-9)
    back = cv2.undistortPoints(got.reshape(-1, 1, 2), K, d, P=K)[:, 0]
    np.testing.assert_allclose(back, uv, atol=1e-3)
    np.testing.assert_array_equal(Camera(K, 320, 240).distort_pixels(uv), uv)     # no distortion: unchanged
