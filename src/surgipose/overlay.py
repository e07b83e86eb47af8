"""Pictures of a tracking run: ``overlay.mp4`` (rendered silhouette contour, tool-tip axes and the
frame status over the video) and ``trajectory.png`` (3-D tool-tip path, per-axis position and joints
over time).  Both are made from ``kinematics.csv`` after tracking, so the tracking loop stays lean."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .camera import Camera
from .table import KinematicsTable

STATUS_BGR = {"tracked": (0, 220, 0), "reinitialised": (0, 200, 255), "lost": (0, 0, 255), "no_mask": (160, 160, 160)}


def write_overlay(video, table: KinematicsTable, model, renderer, camera: Camera, out_path, progress=None,
                  region: tuple[int, int, int, int] | None = None) -> Path:
    """Re-decode ``video`` and draw each frame's estimate; written to a temp file, then renamed.
    ``camera`` is the video's own (with its distortion): the estimate lives in undistorted geometry
    (same K), so its contour and axes are mapped through the distortion onto the raw frames.
    ``region``: the part of each frame the estimate belongs to (``iter_frames``; e.g. one stereo half)."""
    import av
    import cv2

    from .render.base import RenderSettings
    from .videoread import iter_frames

    out_path = Path(out_path)
    tmp = out_path.with_name(out_path.stem + ".partial" + out_path.suffix)
    rows = {int(f): i for i, f in enumerate(table.frame)}
    status = table.extras.get("status", np.array(["tracked"] * len(table), dtype=object))
    st = RenderSettings(want_rgb=False, want_parts=False, want_depth=False)
    fps = 30.0
    if len(table) > 1 and np.isfinite(table.time_s).all() and np.ptp(table.time_s) > 0:
        fps = float((len(table) - 1) / np.ptp(table.time_s))
    c = av.open(str(tmp), "w")
    s = c.add_stream("libx264", rate=int(round(fps)))
    s.width, s.height, s.pix_fmt = camera.width - camera.width % 2, camera.height - camera.height % 2, "yuv420p"
    s.options = {"preset": "veryfast", "crf": "23"}    # a preview: x264's default preset takes 3x longer
    try:
        for idx, rgb, _ in iter_frames(video, region=region):
            img = np.require(rgb, np.uint8, ['C', 'W'])           # drawn on in RGB (colours below are BGR)
            i = rows.get(idx)
            label, col = "no estimate", (160, 160, 160)
            if i is not None:
                label = str(status[i])
                col = STATUS_BGR.get(label, (255, 255, 255))[::-1]
                T, q = table.T_camera_shaft[i], table.q[i]
                if np.isfinite(T).all() and np.isfinite(q).all():
                    box = (renderer.footprint(T, q, camera.K, camera.height, camera.width)   # undistorted geometry
                           if hasattr(renderer, "footprint") else (0, 0, camera.width, camera.height))
                    if box is not None:          # render only the tool's box of the frame
                        x0, y0, x1, y1 = box
                        Kc = torch.tensor(camera.crop(x0, y0, x1 - x0, y1 - y0, (x1 - x0, y1 - y0)).K)
                        with torch.no_grad():            # float64 as given: the renderer reuses the footprint's FK
                            a = renderer.render(torch.tensor(T, dtype=torch.float64)[None],
                                                torch.tensor(q, dtype=torch.float64)[None], Kc,
                                                (y1 - y0, x1 - x0), st).alpha[0].numpy()
                        cs, _ = cv2.findContours((a > 0.5).astype(np.uint8), cv2.RETR_EXTERNAL,
                                                 cv2.CHAIN_APPROX_NONE, offset=(x0, y0))
                        if camera.has_distortion:
                            cs = [np.round(d).astype(np.int32)[:, None, :]
                                  for d in (camera.distort_pixels(c[:, 0, :]) for c in cs) if np.isfinite(d).all()]
                        cv2.drawContours(img, cs, -1, col, 2)
                    Tt = table.T_camera_tooltip[i]
                    axes = Tt[:3, 3] + 0.006 * Tt[:3, :3].T       # 6 mm x (red), y (green), z (blue) axes
                    uv = camera.project(np.vstack([Tt[:3, 3], axes]))
                    if np.isfinite(uv).all():
                        o = tuple(int(round(x)) for x in uv[0])
                        for k, rgb_c in enumerate([(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
                            cv2.line(img, o, tuple(int(round(x)) for x in uv[k + 1]), rgb_c, 2)
            cv2.putText(img, f"frame {idx}  {label}", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, col, 2)
            fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(img[: s.height, : s.width]), format="rgb24")
            for p in s.encode(fr):
                c.mux(p)
            if progress is not None:
                progress.update(1)
        for p in s.encode():
            c.mux(p)
    finally:
        c.close()
    os.replace(tmp, out_path)
    return out_path


def write_trajectory_plot(table: KinematicsTable, out_path) -> Path:
    """3-D tool-tip path, x/y/z over time (mm) and the dVRK joints over time (deg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_path = Path(out_path)
    p = table.T_camera_tooltip[:, :3, 3] * 1e3
    t = table.time_s if np.isfinite(table.time_s).all() else table.frame.astype(float)
    fig = plt.figure(figsize=(13, 4))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.plot(p[:, 0], p[:, 1], p[:, 2])
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.set_zlabel("z mm")
    ax.set_title("tool tip in the camera frame")
    ax2 = fig.add_subplot(1, 3, 2)
    for k, n in enumerate("xyz"):
        ax2.plot(t, p[:, k], label=n)
    ax2.set_xlabel("time s")
    ax2.set_ylabel("mm")
    ax2.legend()
    ax2.set_title("tool-tip position")
    ax3 = fig.add_subplot(1, 3, 3)
    d = np.degrees(table.dvrk)
    for k, n in enumerate(["wrist pitch", "wrist yaw", "jaw"]):
        ax3.plot(t, d[:, k], label=n)
    ax3.set_xlabel("time s")
    ax3.set_ylabel("deg")
    ax3.legend()
    ax3.set_title("joints")
    fig.tight_layout()
    tmp = out_path.with_name(out_path.stem + ".partial.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out_path)
    return out_path
