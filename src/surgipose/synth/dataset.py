"""Multi-view training set for the point / Gaussian tool model (``surgipose synth dataset``).

Two kinds of samples, as in the seed paper (defaults: 500 canonical, 10,000 configurations x 12 views):

* **canonical**: the tool at neutral joints (q = 0), one random viewpoint per sample;
* **configs**: pose-conditioned configurations, joint angles drawn uniformly in the coupled dVRK limit
  box (pitch, yaw, jaw) and rejected if self-colliding (:func:`self_collision`), each seen from
  ``views`` random viewpoints.

A viewpoint is (azimuth, elevation, distance, roll) about a look-at target at the centre of the wrist
and jaws' geometry: ``eye = target + distance (cos el cos az, cos el sin az, sin el)`` in the shaft
(= world) frame, whose +z is the shaft axis towards the tip (elevation > 0 looks from the tip side),
image "up" is the +z direction turned by ``roll`` about the optical axis.  The endoscope light rides with
the camera.  World frame = shaft frame, so ``T_camera_world`` is the tool pose ``T_camera_shaft``.

Layout (``out_dir``)::

    manifest.json                 settings, intrinsics, counts, layout, part legend, timing
    samples.csv                   one row per complete sample (written at the end)
    canonical/III/NNNNNN_rgb.png  RGB (uint8), III = NNNNNN // 1000
    canonical/III/NNNNNN_mask.png tool mask (0 / 255)
    canonical/III/NNNNNN.npz      q, q_dvrk, T_camera_world, T_world_camera, K, width, height,
                                  points (P,3) float32 camera frame (tool pixels' depth back-projected,
                                  at most max_points, seeded subset), points_uv (P,2), parts (H,W) uint8,
                                  azimuth, elevation, distance, roll (rad / m), kind, config, view
    configs/CCCCCC/VV_rgb.png, VV_mask.png, VV.npz   (the same per view of configuration CCCCCC)

Each file is written to a temporary name and renamed; the ``.npz`` is written last, so a sample is
complete exactly when its ``.npz`` exists.  Re-running the same command skips complete samples
(resume); every sample is a pure function of (seed, kind, index, view), so a resumed set equals an
uninterrupted one.  Rendering uses ``workers`` processes, each with its own MuJoCo renderer.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..geometry import look_at, np_invert
from ..joints import q_dvrk_to_model, q_model_to_dvrk
from .scene import Lighting, SynthError, SynthScene

CANON_PER_TASK = 12


@dataclass
class DatasetConfig:
    n_canonical: int = 500
    n_configs: int = 10000
    views: int = 12
    seed: int = 0
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    elevation_deg: tuple[float, float] = (-45.0, 75.0)
    distance_m: tuple[float, float] = (0.06, 0.15)
    roll_deg: tuple[float, float] = (-30.0, 30.0)
    max_points: int = 4096
    min_jaw: float = 0.0
    background_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        for k in ("azimuth_deg", "elevation_deg", "distance_m", "roll_deg"):
            lo, hi = getattr(self, k)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise SynthError(f"dataset: {k} range must be finite with min <= max, got ({lo}, {hi})")
        if self.distance_m[0] <= 0.01:
            raise SynthError(f"dataset: camera distance must be > 0.01 m, got {self.distance_m[0]}")
        if not (-85.0 <= self.elevation_deg[0] and self.elevation_deg[1] <= 85.0):
            # near +-90 deg the view runs along the shaft axis (and the camera can sit inside the shaft)
            raise SynthError(f"dataset: elevation must lie within [-85, 85] deg, got {self.elevation_deg}")
        if self.max_points < 0:
            raise SynthError(f"dataset: max_points must be >= 0, got {self.max_points}")

    def identity(self) -> dict:
        """Settings that define the samples (counts excluded: a set can be grown by resuming)."""
        d = asdict(self)
        for k in ("n_canonical", "n_configs"):
            d.pop(k)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# ----------------------------------------------------------------------------- sampling


def shaft_cylinder(model) -> tuple[float, float]:
    """(radius, z of the distal end) of the shaft's full-radius tube, in the shaft frame at q = 0."""
    import trimesh

    r = model.shaft_radius
    T0 = model.fk_numpy(np.zeros(3))
    zs = []
    for ln in model.geometry_links:
        if model.link_parts[ln] != "shaft":
            continue
        v = trimesh.transform_points(model.link_mesh(ln).vertices, T0[ln])
        rad = np.linalg.norm(v[:, :2], axis=1)
        v = v[rad >= 0.9 * r]
        if len(v):
            zs.append(v[:, 2].max())
    return r, (max(zs) if zs else 0.0)


class CollisionChecker:
    """Self-collision test for sampled joints.

    * the jaws must not interpenetrate: ``jaw = jaw_1 - jaw_2 >= min_jaw`` (the dvrk_model jaws touch at
      jaw = 0 and overlap when jaw_1 < jaw_2);
    * no jaw may enter the shaft: no jaw-mesh vertex lies inside the shaft's cylinder (radius r, up to the
      distal end of its full-radius tube, :func:`shaft_cylinder`).  The shaft is a rigid tube, so any jaw
      point inside it is a physical impossibility whatever the wrist joints.
    """

    def __init__(self, model, min_jaw: float = 0.0, per_link: int = 600):
        self.model = model
        self.min_jaw = float(min_jaw)
        self.radius, self.z_end = shaft_cylinder(model)
        self.jaw_pts = {}
        for ln in model.geometry_links:
            if model.link_parts[ln] in ("jaw_1", "jaw_2"):
                v = np.asarray(model.link_mesh(ln).vertices)
                if len(v) > per_link:
                    v = v[np.linspace(0, len(v) - 1, per_link).astype(int)]
                self.jaw_pts[ln] = np.concatenate([v, np.ones((len(v), 1))], 1)

    def __call__(self, q) -> bool:
        """True when ``q`` (3,) self-collides."""
        q = np.asarray(q, float)
        if q[1] - q[2] < self.min_jaw - 1e-12:
            return True
        fk = self.model.fk_numpy(q)
        for ln, vh in self.jaw_pts.items():
            p = vh @ fk[ln].T
            inside = (p[:, 2] < self.z_end) & (np.linalg.norm(p[:, :2], axis=1) < self.radius)
            if inside.any():
                return True
        return False


def sample_config(model, cfg: DatasetConfig, index: int, checker: CollisionChecker) -> np.ndarray:
    """Joints of configuration ``index``: uniform in the dVRK limit box (jaw >= min_jaw), collision-free."""
    rng = np.random.default_rng([int(cfg.seed), 1, int(index)])
    L = model.spec.limits
    lo = np.array([L.pitch[0], L.yaw[0], max(L.jaw[0], cfg.min_jaw)])
    hi = np.array([L.pitch[1], L.yaw[1], L.jaw[1]])
    if hi[2] < lo[2]:
        raise SynthError(f"dataset: min_jaw {cfg.min_jaw} is above the jaw limit {L.jaw[1]}")
    for _ in range(1000):
        q = q_dvrk_to_model(lo + (hi - lo) * rng.random(3))
        if L.contains(q) and not checker(q):
            return q
    raise SynthError(f"dataset: no collision-free configuration found for index {index} in 1000 draws")


def look_target(model, q) -> np.ndarray:
    """Centre (shaft frame) of the wrist and jaw geometry's bounding box at joints q."""
    fk = model.fk_numpy(np.asarray(q, float))
    pts = []
    for ln in model.geometry_links:
        if model.link_parts[ln] == "shaft":
            continue
        v = np.asarray(model.link_mesh(ln).vertices)
        pts.append(v @ fk[ln][:3, :3].T + fk[ln][:3, 3])
    if not pts:
        return np.zeros(3)
    p = np.concatenate(pts)
    return 0.5 * (p.min(0) + p.max(0))


def sample_view(cfg: DatasetConfig, target: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """T_world_camera and the view parameters (radians, metres)."""
    az = math.radians(rng.uniform(*cfg.azimuth_deg))
    el = math.radians(rng.uniform(*cfg.elevation_deg))
    dist = rng.uniform(*cfg.distance_m)
    roll = math.radians(rng.uniform(*cfg.roll_deg))
    eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    T_wc = look_at(eye, target, up=(0.0, 0.0, 1.0))
    c, s = math.cos(roll), math.sin(roll)
    Rz = np.eye(4)
    Rz[:2, :2] = [[c, -s], [s, c]]
    return T_wc @ Rz, dict(azimuth=az, elevation=el, distance=dist, roll=roll)


# ----------------------------------------------------------------------------- files


def sample_paths(out: Path, kind: str, index: int, view: int = 0) -> dict[str, Path]:
    if kind == "canonical":
        d, stem = out / "canonical" / f"{index // 1000:03d}", f"{index:06d}"
    else:
        d, stem = out / "configs" / f"{index:06d}", f"{view:02d}"
    return {"dir": d, "rgb": d / f"{stem}_rgb.png", "mask": d / f"{stem}_mask.png", "npz": d / f"{stem}.npz"}


def _atomic_png(path: Path, img: np.ndarray) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise SynthError(f"{path}: PNG encoding failed")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)


def _atomic_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def depth_to_points(depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project masked depth pixels -> (camera-frame points (P,3), pixels (P,2) as (u, v))."""
    v, u = np.nonzero(mask & np.isfinite(depth))
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1), np.stack([u, v], 1)


# ----------------------------------------------------------------------------- rendering (one process)


class _Worker:
    def __init__(self, model, camera: Camera, cfg: DatasetConfig, out: Path, lighting: Lighting | None = None):
        import torch

        torch.set_num_threads(1)
        self.model, self.camera, self.cfg, self.out = model, camera, cfg, Path(out)
        self.scene = SynthScene(model, camera, lighting=lighting, background_rgb=cfg.background_rgb)
        self.checker = CollisionChecker(model, cfg.min_jaw)
        self._targets = {}

    def task(self, kind: str, index: int, views: list[int]) -> int:
        """Render the missing samples of one task; returns how many were written."""
        cfg, model = self.cfg, self.model
        done = 0
        if kind == "canonical":
            for i in views:
                q = np.zeros(3)
                rng = np.random.default_rng([int(cfg.seed), 0, int(i)])
                done += self._one("canonical", i, 0, q, rng)
        else:
            q = sample_config(model, cfg, index, self.checker)
            for v in views:
                rng = np.random.default_rng([int(cfg.seed), 2, int(index), int(v)])
                done += self._one("config", index, v, q, rng)
        return done

    def _one(self, kind, index, view, q, rng) -> int:
        cfg = self.cfg
        paths = sample_paths(self.out, "canonical" if kind == "canonical" else "configs", index, view)
        if paths["npz"].exists():
            return 0
        key = tuple(np.round(q, 12))
        if key not in self._targets:
            self._targets = {key: look_target(self.model, q)}
        T_wc, vp = sample_view(cfg, self._targets[key], rng)
        T_cw = np_invert(T_wc)
        fr = self.scene.render(T_cw, q, depth=True)
        pts, uv = depth_to_points(fr.depth, fr.mask, self.camera.K)
        if cfg.max_points and len(pts) > cfg.max_points:
            sel = np.sort(rng.choice(len(pts), cfg.max_points, replace=False))
            pts, uv = pts[sel], uv[sel]
        paths["dir"].mkdir(parents=True, exist_ok=True)
        _atomic_png(paths["rgb"], cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
        _atomic_png(paths["mask"], fr.mask.astype(np.uint8) * 255)
        _atomic_npz(paths["npz"], q=q, q_dvrk=q_model_to_dvrk(q), T_camera_world=T_cw, T_world_camera=T_wc,
                    K=self.camera.K, width=self.camera.width, height=self.camera.height,
                    points=pts.astype(np.float32), points_uv=uv.astype(np.int16), parts=fr.parts,
                    kind=kind, config=int(index), view=int(view), **{k: float(v) for k, v in vp.items()})
        return 1


_W: _Worker | None = None


def _init_worker(model, camera, cfg, out, lighting):
    global _W
    os.environ.setdefault("MUJOCO_GL", "egl")
    _W = _Worker(model, camera, cfg, out, lighting)


def _run_task(t):
    return _W.task(*t)


# ----------------------------------------------------------------------------- driver


def _tasks(out: Path, cfg: DatasetConfig) -> tuple[list, int, int]:
    """Tasks with their missing samples, and (missing, total) counts."""
    tasks, missing, total = [], 0, 0
    for start in range(0, cfg.n_canonical, CANON_PER_TASK):
        idx = list(range(start, min(cfg.n_canonical, start + CANON_PER_TASK)))
        todo = [i for i in idx if not sample_paths(out, "canonical", i)["npz"].exists()]
        total += len(idx)
        if todo:
            tasks.append(("canonical", start, todo))
            missing += len(todo)
    for c in range(cfg.n_configs):
        todo = [v for v in range(cfg.views) if not sample_paths(out, "configs", c, v)["npz"].exists()]
        total += cfg.views
        if todo:
            tasks.append(("config", c, todo))
            missing += len(todo)
    return tasks, missing, total


def _clean_tmp(out: Path) -> None:
    for sub in ("canonical", "configs"):
        base = out / sub
        if not base.is_dir():
            continue
        for root, _, files in os.walk(base):
            for f in files:
                if f.startswith(".tmp-"):
                    try:
                        os.remove(os.path.join(root, f))
                    except OSError:
                        pass


def _write_index(out: Path, cfg: DatasetConfig) -> int:
    rows = ["kind,config,view,npz,rgb,mask"]
    for i in range(cfg.n_canonical):
        p = sample_paths(out, "canonical", i)
        if p["npz"].exists():
            rows.append(f"canonical,{i},0,{p['npz'].relative_to(out)},{p['rgb'].relative_to(out)},{p['mask'].relative_to(out)}")
    for c in range(cfg.n_configs):
        for v in range(cfg.views):
            p = sample_paths(out, "configs", c, v)
            if p["npz"].exists():
                rows.append(f"config,{c},{v},{p['npz'].relative_to(out)},{p['rgb'].relative_to(out)},{p['mask'].relative_to(out)}")
    tmp = out / ".samples.csv.tmp"
    tmp.write_text("\n".join(rows) + "\n")
    os.replace(tmp, out / "samples.csv")
    return len(rows) - 1


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name("." + path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


DATASET_LIGHTING = Lighting(falloff=0.3)   # milder than the video default: no saturation at 60 mm


def generate_dataset(out_dir, model, camera: Camera | None = None, cfg: DatasetConfig | None = None, *,
                     workers: int = 2, progress: bool = True, lighting: Lighting | None = DATASET_LIGHTING) -> dict:
    """Render (or resume) the multi-view training set into ``out_dir``; see the module docstring.

    Returns {"manifest", "samples_csv", "rendered", "total", "seconds_per_sample"} (seconds of wall time
    per rendered sample, all workers together)."""
    camera = camera or Camera.default()
    cfg = cfg or DatasetConfig()
    for k in ("n_canonical", "n_configs", "views"):
        if getattr(cfg, k) < 0:
            raise SynthError(f"dataset: {k} must be >= 0, got {getattr(cfg, k)}")
    if cfg.views < 1 and cfg.n_configs:
        raise SynthError("dataset: views must be >= 1")
    if workers < 1:
        raise SynthError(f"dataset: workers must be >= 1, got {workers}")
    from .scene import check_camera

    check_camera(camera)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SynthError(f"{out}: output exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    man_path = out / "manifest.json"
    ident = {"settings": cfg.identity(), "tool": model.name, "K": camera.K.tolist(),
             "width": camera.width, "height": camera.height}
    if man_path.exists():
        try:
            old = json.loads(man_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SynthError(f"{man_path}: unreadable manifest ({e}); delete it or use another folder") from None
        for k, v in ident.items():
            if json.loads(json.dumps(old.get(k))) != json.loads(json.dumps(v)):
                raise SynthError(f"{man_path}: existing dataset was made with a different '{k}' "
                                 f"({old.get(k)!r} != {v!r}); use another folder to change settings")
    _clean_tmp(out)
    tasks, missing, total = _tasks(out, cfg)
    manifest = {**ident, "counts": {"canonical": cfg.n_canonical, "configs": cfg.n_configs, "views": cfg.views,
                                    "samples": total},
                "tool_source": model.source,
                "parts": {"0": "background", "1": "shaft", "2": "wrist", "3": "jaw_1", "4": "jaw_2"},
                "frames": "world = shaft frame; T_camera_world maps world points to the OpenCV camera frame",
                "layout": {"canonical": "canonical/III/NNNNNN{_rgb.png,_mask.png,.npz}",
                           "configs": "configs/CCCCCC/VV{_rgb.png,_mask.png,.npz}"},
                "complete": False}
    _write_json(man_path, manifest)
    t0 = time.perf_counter()
    done = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - missing, desc="synth dataset", unit="sample")
    try:
        if tasks and workers == 1:
            w = _Worker(model, camera, cfg, out, lighting)
            try:
                for t in tasks:
                    n = w.task(*t)
                    done += n
                    if bar:
                        bar.update(n)
            finally:
                w.scene.close()
        elif tasks:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed
            from concurrent.futures.process import BrokenProcessPool

            ex = ProcessPoolExecutor(min(workers, len(tasks)), mp_context=mp.get_context("spawn"),
                                     initializer=_init_worker, initargs=(model, camera, cfg, out, lighting))
            try:
                futs = [ex.submit(_run_task, t) for t in tasks]
                for f in as_completed(futs):
                    n = f.result()
                    done += n
                    if bar:
                        bar.update(n)
            except BrokenProcessPool:
                raise SynthError(f"{out}: a dataset worker process died (when calling generate_dataset from a "
                                 "script, guard the call with `if __name__ == '__main__':`; or use workers=1); "
                                 "completed samples are kept, rerun to resume") from None
            finally:
                ex.shutdown(wait=True, cancel_futures=True)
    finally:
        if bar:
            bar.close()
    dt = time.perf_counter() - t0
    n_index = _write_index(out, cfg)
    manifest["complete"] = n_index == total
    manifest["last_run"] = {"rendered": done, "seconds": dt, "seconds_per_sample": dt / done if done else None,
                            "workers": workers}
    _write_json(man_path, manifest)
    return {"manifest": man_path, "samples_csv": out / "samples.csv", "rendered": done, "total": total,
            "seconds_per_sample": dt / done if done else None}
