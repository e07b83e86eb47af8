"""Pinhole camera with OpenCV distortion, crops and scaling (exact intrinsics for a crop).

Camera frame: OpenCV (x right, y down, z forward); pixel centres at integer coordinates,
``u = fx * x / z + cx``.  Distortion ``dist`` is OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
Estimation works on undistorted geometry: points are projected with :meth:`Camera.project`
(distortion applied) and images/masks can be undistorted with :meth:`Camera.undistort_image`.
Camera files (ROS camera_info, OpenCV FileStorage, plain YAML/JSON) are read by
:mod:`surgipose.camera_io`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import SurgiposeError


class CameraError(SurgiposeError):
    pass


@dataclass
class Camera:
    K: np.ndarray                        # 3x3
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    name: str = "endoscope"

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=float).ravel()
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise CameraError(f"camera '{self.name}': focal lengths must be positive, got fx={self.K[0,0]}, fy={self.K[1,1]}")
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"camera '{self.name}': image size must be positive, got {self.width}x{self.height}")

    @property
    def fx(self):
        return float(self.K[0, 0])

    @property
    def fy(self):
        return float(self.K[1, 1])

    @property
    def cx(self):
        return float(self.K[0, 2])

    @property
    def cy(self):
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(np.abs(self.dist) > 0))

    def project(self, p_cam: np.ndarray, distort: bool = True) -> np.ndarray:
        """(N,3) camera-frame points -> (N,2) pixels (NaN for points with z <= 0)."""
        p = np.asarray(p_cam, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = p[:, 0] / z, p[:, 1] / z
        if distort and self.has_distortion:
            x, y = _distort(x, y, self.dist)
        uv = np.stack([self.fx * x + self.K[0, 1] * y + self.cx, self.fy * y + self.cy], 1)
        uv[z <= 0] = np.nan
        return uv

    def distort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of the undistorted image (same K) -> where they lie in this camera's raw image."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        if not self.has_distortion:
            return uv.copy()
        return self.project(np.linalg.solve(self.K, np.vstack([uv.T, np.ones(len(uv))])).T)

    def undistorted(self) -> "Camera":
        return Camera(self.K.copy(), self.width, self.height, np.zeros(5), self.name)

    def undistort_image(self, img: np.ndarray, interpolation: str = "linear") -> np.ndarray:
        """Remove lens distortion (same K); masks should use ``interpolation='nearest'``."""
        if not self.has_distortion:
            return img
        import cv2

        if not hasattr(self, "_maps"):
            self._maps = cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, (self.width, self.height), cv2.CV_32FC1)
        inter = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
        return cv2.remap(img, self._maps[0], self._maps[1], inter)

    def crop(self, x0: float, y0: float, w: float, h: float, out_size: int | tuple[int, int]) -> "Camera":
        """Intrinsics of the window [x0, x0+w) x [y0, y0+h) resampled to ``out_size`` pixels.

        A source pixel centre u maps to (u - x0 + 0.5) * s - 0.5 with s = out_w / w, which is exact
        for the pixel-centre convention (used by :func:`crop_image`)."""
        ow, oh = (out_size, out_size) if isinstance(out_size, int) else out_size
        sx, sy = ow / w, oh / h
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (self.cx - x0 + 0.5) * sx - 0.5
        K[1, 2] = (self.cy - y0 + 0.5) * sy - 0.5
        return Camera(K, ow, oh, np.zeros(5), self.name + "_crop")

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (its images resized, not cropped): K scaled about pixel
        centres as in :meth:`crop`, the distortion (in normalised coordinates) kept."""
        c = self.crop(0.0, 0.0, self.width, self.height, (int(width), int(height)))
        return Camera(c.K, int(width), int(height), self.dist.copy(), f"{self.name}_{int(width)}x{int(height)}")

    @classmethod
    def pinhole(cls, width: int, height: int, fx: float, fy: float | None = None, cx: float | None = None,
                cy: float | None = None, name: str = "pinhole") -> "Camera":
        """Distortion-free intrinsics; fy defaults to fx, the principal point to the image centre."""
        fy = fx if fy is None else fy
        cx = (width - 1) / 2.0 if cx is None else cx
        cy = (height - 1) / 2.0 if cy is None else cy
        return cls(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), width, height, np.zeros(5), name)

    @classmethod
    def default(cls) -> "Camera":
        """Realistic 640x480 endoscope intrinsics (fx = fy = 900, principal point near centre)."""
        return cls.pinhole(640, 480, 900.0, name="default_endoscope")


def _distort(x, y, d):
    d = np.concatenate([d, np.zeros(max(0, 8 - len(d)))])
    k1, k2, p1, p2, k3, k4, k5, k6 = d[:8]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def crop_image(img: np.ndarray, x0: float, y0: float, w: float, h: float, out_size, interpolation: str = "area"):
    """Resample the window of ``img`` that :meth:`Camera.crop` describes (zero outside the image)."""
    import cv2

    ow, oh = (out_size, out_size) if isinstance(out_size, int) else out_size
    sx, sy = ow / w, oh / h
    src = img.astype(np.float32) if img.dtype == bool else img
    if interpolation == "area" and min(sx, sy) < 1.0:
        # box-filter downsampling that keeps the pixel-centre convention exactly: sample k x k
        # sub-pixels per output pixel (linear) and average them (warpAffine has no true INTER_AREA,
        # and an approximate one shifts edges -- a depth bias for silhouettes)
        k = _supersampling(sx, sy)
        sub = crop_image(src, x0, y0, w, h, (ow * k, oh * k), "linear")
        # exact k x k box average (INTER_AREA is a plain box mean for an integer factor)
        return cv2.resize(sub, (ow, oh), interpolation=cv2.INTER_AREA)
    # dst = (src - x0 + 0.5) * s - 0.5  =>  affine dst = s * src + (0.5*s - 0.5 - s*x0)
    M = np.array([[sx, 0, 0.5 * sx - 0.5 - sx * x0], [0, sy, 0.5 * sy - 0.5 - sy * y0]], dtype=np.float64)
    inter = {"area": cv2.INTER_LINEAR, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}[interpolation]
    return cv2.warpAffine(src, M, (ow, oh), flags=inter, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _supersampling(sx: float, sy: float) -> int:
    return int(min(8, math.ceil(1.0 / min(sx, sy)))) if min(sx, sy) < 1.0 else 1


def crop_valid(image_hw, x0: float, y0: float, w: float, h: float, out_size) -> np.ndarray:
    """Pixels of the :func:`crop_image` ("area") crop whose samples all lie inside the image, computed
    per axis (equal to cropping an all-ones image and keeping the pixels > 0.999)."""
    H, W = image_hw
    ow, oh = (out_size, out_size) if isinstance(out_size, int) else out_size
    sx, sy = ow / w, oh / h
    k = _supersampling(sx, sy)

    def axis(n_out, s, o, n_src):
        sub = (np.arange(n_out * k) + 0.5) / (s * k) - 0.5 + o      # source coordinate of each sample
        ok = (sub >= -1e-6) & (sub <= n_src - 1 + 1e-6)
        return ok.reshape(n_out, k).all(1)

    return axis(oh, sy, y0, H)[:, None] & axis(ow, sx, x0, W)[None, :]
