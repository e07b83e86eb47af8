"""Camera files: read and write intrinsics + distortion.

Read (:func:`load_camera` dispatches on content, not on the file name):

* **ROS camera_info YAML** (``camera_calibration`` output: ``camera_matrix``, ``distortion_coefficients``,
  ``projection_matrix``, ``image_width``/``image_height``) and ROS 2 ``CameraInfo`` dumps
  (``k``, ``d``, ``p``, ``width``, ``height``);
* **OpenCV FileStorage** YAML (``%YAML:1.0`` with ``!!opencv-matrix``) or XML (``<opencv_storage>``):
  ``camera_matrix`` / ``cameraMatrix`` / ``K`` / ``M1`` / ``M2`` and ``distortion_coefficients`` /
  ``distCoeffs`` / ``D`` / ``D1`` / ``D2``; stereo files (``M1``/``M2``) give the left camera unless
  ``camera='right'``; size from ``image_width``/``image_Width``/``imageSize``/...;
* **plain JSON or YAML**: ``K`` (3x3 or 9 numbers) or ``fx, fy, cx, cy``; ``dist``/``D``/``distortion``;
  ``width``/``height`` (or ``image_size: [w, h]``).

Rectified streams: ``rectified=True`` uses ``P[:, :3]`` (the projection matrix) as K with zero
distortion (images from ``image_rect`` topics / ``cv2.remap`` with the rectification maps).
Missing intrinsics, an unsupported distortion model (fisheye/equidistant) or a missing image size
(unless given) raise :class:`~surgipose.camera.CameraError` with one clear line.

Write: :func:`write_ros_camera_info`, :func:`write_opencv_camera` (.yaml/.xml FileStorage),
:func:`write_camera_json`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import yaml

from .camera import Camera, CameraError

K_KEYS = ("camera_matrix", "cameraMatrix", "Camera_Matrix", "K", "k", "intrinsic_matrix", "intrinsics", "M", "mtx")
D_KEYS = ("distortion_coefficients", "distCoeffs", "dist_coeffs", "Distortion_Coefficients", "D", "d",
          "dist", "distortion", "distortion_coeffs")
P_KEYS = ("projection_matrix", "P", "p", "projection")
W_KEYS = ("image_width", "image_Width", "imageWidth", "width", "img_width")
H_KEYS = ("image_height", "image_Height", "imageHeight", "height", "img_height")
SIZE_KEYS = ("image_size", "imageSize", "image_Size", "resolution", "size")
STEREO = {"left": "1", "right": "2"}


# ----------------------------------------------------------------------------- writers


def write_ros_camera_info(cam: Camera, path: str | os.PathLike) -> Path:
    """ROS camera_info YAML (as written by camera_calibration): plumb_bob distortion, P = [K | 0]."""
    path = Path(path)
    d = list(map(float, cam.dist[:5])) + [0.0] * max(0, 5 - len(cam.dist))
    if len(cam.dist) > 5:
        d = list(map(float, cam.dist[:8])) + [0.0] * max(0, 8 - len(cam.dist))
    P = np.zeros((3, 4))
    P[:, :3] = cam.K
    doc = {
        "image_width": int(cam.width),
        "image_height": int(cam.height),
        "camera_name": cam.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in cam.K.ravel()]},
        "distortion_model": "plumb_bob" if len(cam.dist) <= 5 else "rational_polynomial",
        "distortion_coefficients": {"rows": 1, "cols": len(d), "data": d},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in np.eye(3).ravel()]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(x) for x in P.ravel()]},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def write_opencv_camera(cam: Camera, path: str | os.PathLike, P: np.ndarray | None = None) -> Path:
    """OpenCV FileStorage (.xml, or .yaml/.yml with the %YAML:1.0 header), as OpenCV's calibration sample."""
    import cv2

    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CameraError(f"{path}: cannot write camera file")
    fs.write("image_width", int(cam.width))
    fs.write("image_height", int(cam.height))
    fs.write("camera_matrix", np.asarray(cam.K, dtype=np.float64))
    fs.write("distortion_coefficients", np.asarray(cam.dist, dtype=np.float64).reshape(-1, 1))
    if P is not None:
        fs.write("projection_matrix", np.asarray(P, dtype=np.float64).reshape(3, 4))
    fs.release()
    return path


def write_camera_json(cam: Camera, path: str | os.PathLike, P: np.ndarray | None = None) -> Path:
    path = Path(path)
    doc = {"width": int(cam.width), "height": int(cam.height), "K": np.asarray(cam.K).tolist(),
           "dist": [float(x) for x in cam.dist], "name": cam.name}
    if P is not None:
        doc["P"] = np.asarray(P, dtype=float).reshape(3, 4).tolist()
    path.write_text(json.dumps(doc, indent=2))
    return path


# ----------------------------------------------------------------------------- reading


def _matrix(node, shape, path, key):
    if isinstance(node, dict):
        node = node.get("data", node)
    try:
        a = np.asarray(node, dtype=float)
        if a.size != int(np.prod(shape)):
            raise ValueError
        a = a.reshape(shape)
    except (TypeError, ValueError):
        raise CameraError(f"{path}: '{key}' is not a {shape[0]}x{shape[1]} matrix") from None
    if not np.all(np.isfinite(a)):
        raise CameraError(f"{path}: '{key}' has non-finite values")
    return a


def _vector(node, path, key):
    if isinstance(node, dict):
        node = node.get("data", node)
    try:
        a = np.asarray(node, dtype=float).ravel()
    except (TypeError, ValueError):
        raise CameraError(f"{path}: '{key}' is not a list of numbers") from None
    if a.size not in (0, 4, 5, 8, 12, 14):
        raise CameraError(f"{path}: '{key}' has {a.size} coefficients (OpenCV takes 4, 5, 8, 12 or 14)")
    return a


def _first(doc: dict, keys, suffix: str = ""):
    for k in keys:
        if k + suffix in doc and doc[k + suffix] is not None:
            return k + suffix, doc[k + suffix]
    return None, None


def _from_mapping(doc: dict, path: Path, *, rectified: bool, camera: str | None, width, height, name: str) -> Camera:
    """Shared by every format once it is a {key: value} mapping (matrices as arrays or nested lists)."""
    suffix = ""
    if camera is not None:
        if camera not in STEREO:
            raise CameraError(f"camera must be 'left' or 'right', not '{camera}'")
        suffix = STEREO[camera]
    elif _first(doc, ("M", "K", "camera_matrix", "cameraMatrix"), "")[0] is None and "M1" in doc:
        suffix = "1"                                   # stereo file: the left camera by default
    model = str(doc.get("distortion_model", "") or "").lower()
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        raise CameraError(f"{path}: distortion model '{model}' (fisheye) is not supported; "
                          "undistort the video first and pass the rectified camera")
    k_key, k_node = _first(doc, K_KEYS, suffix)
    if k_node is None and suffix == "":
        if all(k in doc for k in ("fx", "fy", "cx", "cy")):
            k_key, k_node = "fx,fy,cx,cy", [[doc["fx"], doc.get("skew", 0.0), doc["cx"]], [0, doc["fy"], doc["cy"]], [0, 0, 1]]
        elif isinstance(doc.get("intrinsics"), dict) and all(k in doc["intrinsics"] for k in ("fx", "fy", "cx", "cy")):
            i = doc["intrinsics"]
            k_key, k_node = "intrinsics", [[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1]]
    p_key, p_node = _first(doc, P_KEYS, suffix)
    if rectified:
        if p_node is None:
            raise CameraError(f"{path}: no projection matrix (P / projection_matrix) for a rectified camera")
        P = _matrix(p_node, (3, 4), path, p_key)
        K, dist = P[:, :3].copy(), np.zeros(5)
    else:
        if k_node is None:
            raise CameraError(f"{path}: camera file has no intrinsics (camera_matrix / K missing)")
        K = _matrix(k_node, (3, 3), path, k_key)
        d_key, d_node = _first(doc, D_KEYS, suffix)
        dist = _vector(d_node, path, d_key) if d_node is not None else np.zeros(5)
        if dist.size == 0:
            dist = np.zeros(5)
    w_key, w = _first(doc, W_KEYS)
    h_key, h = _first(doc, H_KEYS)
    if (w is None or h is None):
        s_key, s = _first(doc, SIZE_KEYS)
        if s is not None:
            s = np.asarray(s.get("data", s) if isinstance(s, dict) else s, dtype=float).ravel()
            if s.size == 2:
                w, h = s
    if w is None or h is None:
        w, h = width, height
    if w is None or h is None:
        raise CameraError(f"{path}: image size missing (image_width / image_height)")
    try:
        w, h = int(round(float(np.asarray(w).ravel()[0]))), int(round(float(np.asarray(h).ravel()[0])))
    except (TypeError, ValueError, IndexError):
        raise CameraError(f"{path}: image size is not a number") from None
    return Camera(K, w, h, dist, name)


def _read_filestorage(path: Path) -> dict:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
    except cv2.error as e:
        raise CameraError(f"{path}: unreadable OpenCV FileStorage ({str(e).strip().splitlines()[-1][:120]})") from None
    if not fs.isOpened():
        raise CameraError(f"{path}: unreadable OpenCV FileStorage")
    out = {}
    root = fs.root()
    for key in root.keys():
        node = root.getNode(key)
        if node.isMap() or node.isSeq():
            m = node.mat()
            if m is not None:
                out[key] = m
            elif node.isSeq():
                out[key] = [node.at(i).real() for i in range(node.size())]
        elif node.isInt() or node.isReal():
            out[key] = node.real()
        elif node.isString():
            out[key] = node.string()
    fs.release()
    return out


def read_camera_mapping(path: str | os.PathLike) -> dict:
    """The file's content as a {key: value} mapping (any supported format)."""
    path = Path(path)
    if not path.is_file():
        raise CameraError(f"{path}: camera file not found")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise CameraError(f"{path}: unreadable camera file ({e.strerror})") from None
    head = raw.lstrip()[:64]
    if head.startswith(b"%YAML") or head.startswith(b"<?xml") or head.startswith(b"<opencv_storage") \
            or b"!!opencv-" in raw:
        return _read_filestorage(path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise CameraError(f"{path}: not a text camera file") from None
    if head.startswith(b"{") or head.startswith(b"["):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise CameraError(f"{path}: invalid JSON (line {e.lineno}: {e.msg})") from None
    else:
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            raise CameraError(f"{path}: invalid YAML{where}") from None
    if not isinstance(doc, dict):
        raise CameraError(f"{path}: not a camera file (expected a mapping with camera_matrix / K)")
    if isinstance(doc.get("camera"), dict) and not any(k in doc for k in K_KEYS):
        doc = {**doc, **doc["camera"]}                 # {"camera": {...}} wrappers
    return doc


def is_stereo(path: str | os.PathLike) -> bool:
    """Whether a camera file holds a stereo pair (``M1``/``M2``, ``K1``/``K2``, ...: ``load_camera(camera=...)``
    picks a side)."""
    doc = read_camera_mapping(path)
    return any(_first(doc, keys, "2")[0] is not None for keys in (K_KEYS, P_KEYS))


def load_camera(path: str | os.PathLike, *, rectified: bool = False, camera: str | None = None,
                width: int | None = None, height: int | None = None) -> Camera:
    """Camera from any supported file (see the module doc); ``width``/``height`` fill a missing size."""
    path = Path(path)
    doc = read_camera_mapping(path)
    name = str(doc.get("camera_name", doc.get("name", path.stem)) or path.stem)
    if camera is not None:
        name = f"{name}_{camera}"
    return _from_mapping(doc, path, rectified=rectified, camera=camera, width=width, height=height, name=name)
