"""MuJoCo scene of any :class:`~surgipose.tool.ToolModel` in front of a fixed endoscope camera.

The MuJoCo world frame **is** the endoscope's OpenCV camera frame (x right, y down, z forward).  The
scene holds

* the tool: one body per link, placed exactly like :meth:`ToolModel.fk` (each joint's origin as the
  child body's pose, a hinge / slide joint about the joint axis for every revolute / prismatic joint),
  every link visual as a mesh geom with its exact triangles and colour; the root body has a free joint,
  so a frame is posed by ``T_camera_shaft`` and the three SurgiPose joints;
* a fixed camera at the origin whose projection equals the pinhole ``K`` to the pixel, including an
  off-centre principal point and ``fx != fy`` (the OpenGL frustum is set from ``K``; see
  :func:`frustum_from_K`);
* endoscope-like lighting: a spot light beside the lens pointing along +z, with 1/d^2 falloff and an
  angular fall-off (vignetting), plus a little ambient;
* optionally a procedural tissue surface behind the tool (:mod:`surgipose.synth.tissue`).

Masks come from MuJoCo's segmentation pass (no anti-aliasing), so a pixel is "tool" exactly when its
centre is covered by a tool triangle -- the same rule as rasterising ``Camera.project`` of the mesh.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, replace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from ..camera import Camera
from ..errors import SurgiposeError
from ..geometry import np_invert, quat_xyzw_from_matrix
from ..tool.model import PARTS, ToolModel

NEAR = 0.002      # m, OpenGL near plane
FAR = 3.0         # m, far plane
PART_IDS = {p: i + 1 for i, p in enumerate(PARTS)}   # part mask values; 0 = background


class SynthError(SurgiposeError):
    """Bad input to the synthetic-data generator (message names the file / option and the problem)."""


@dataclass
class Lighting:
    """Endoscope lighting: a spot light at the lens (camera frame), falloff with distance and angle.

    ``intensity`` scales the diffuse light; ``falloff`` in [0, 1] blends no attenuation (0) and pure
    inverse-square attenuation normalised at ``ref_distance`` (1; a scene with tissue and no explicit
    lighting sets it to the tissue's depth, like an endoscope's auto exposure); ``exponent`` and ``cutoff_deg`` shape
    the angular fall-off (vignetting).  ``specular`` scales highlights on the tool and tissue."""

    intensity: float = 1.0
    color: tuple[float, float, float] = (1.0, 0.96, 0.90)
    ambient: float = 0.10
    specular: float = 0.5
    falloff: float = 1.0
    ref_distance: float = 0.09
    position: tuple[float, float, float] = (0.0, -0.003, 0.0)
    exponent: float = 12.0
    cutoff_deg: float = 75.0
    shadows: bool = False

    def __post_init__(self):
        if not (0.0 <= self.falloff <= 1.0):
            raise SynthError(f"lighting: falloff must be in [0, 1], got {self.falloff}")
        if self.intensity < 0 or self.ambient < 0 or self.ref_distance <= 0:
            raise SynthError("lighting: intensity, ambient must be >= 0 and ref_distance > 0")


@dataclass
class Material:
    """Tool surface appearance (applied to every tool geom; colours come from the model unless overridden)."""

    specular: float = 0.6
    shininess: float = 0.55


@dataclass
class Frame:
    """One rendered frame: ``rgb`` (H,W,3) uint8, ``mask`` (H,W) bool (visible tool), ``parts`` (H,W)
    uint8 (0 background, else ``PART_IDS[part]``: 1 shaft, 2 wrist, 3 jaw_1, 4 jaw_2), ``depth`` (H,W)
    float32 metres along the camera z axis (``inf`` where nothing was hit) or None."""

    rgb: np.ndarray | None
    mask: np.ndarray
    parts: np.ndarray
    depth: np.ndarray | None = None


def frustum_from_K(K: np.ndarray, width: int, height: int, near: float) -> dict:
    """OpenGL frustum (MuJoCo ``mjvGLCamera`` fields) that reproduces the pinhole ``K`` exactly.

    OpenCV pixel centres are at integers, so image column u spans [u-0.5, u+0.5]; the left image edge is
    at u = -0.5.  Horizontally ``left = -near (cx+0.5)/fx``, ``right = near (W-0.5-cx)/fx``.  MuJoCo's
    offscreen image is read bottom-up and flipped by the renderer, which makes its ``frustum_top`` the
    edge at v = -0.5: ``top = near (cy+0.5)/fy``, ``bottom = -near (H-0.5-cy)/fy`` (verified to the pixel
    by tests/test_synth.py)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return dict(
        frustum_near=near,
        frustum_center=near * (width / 2.0 - cx - 0.5) / fx,
        frustum_width=near * width / (2.0 * fx),
        frustum_top=near * (cy + 0.5) / fy,
        frustum_bottom=-near * (height - 0.5 - cy) / fy,
    )


def check_camera(camera: Camera) -> None:
    if abs(camera.K[0, 1]) > 1e-9:
        raise SynthError(f"camera '{camera.name}': skewed intrinsics (K[0,1] = {camera.K[0,1]}) are not supported by the renderer")
    if camera.has_distortion:
        raise SynthError(f"camera '{camera.name}': the synthetic renderer makes undistorted pinhole images; "
                         "pass a camera without distortion coefficients")
    if camera.width > 8192 or camera.height > 8192:
        raise SynthError(f"camera '{camera.name}': image size {camera.width}x{camera.height} too large (max 8192)")


def _quat_wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = quat_xyzw_from_matrix(R)
    return [float(w), float(x), float(y), float(z)]


def _mesh_name(i: int) -> str:
    return f"m{i}"


class SynthScene:
    """A compiled MuJoCo scene plus an offscreen renderer for one (tool, camera, background).

    >>> scene = SynthScene(load_tool(None), Camera.default())
    >>> fr = scene.render(T_camera_shaft, q)          # Frame(rgb, mask, parts, depth=None)

    Lighting and colours can be changed between renders (:meth:`set_lighting`, :meth:`set_colors`)
    without recompiling.  One scene owns one OpenGL context: use it from one thread, ``close()`` it
    (or use it as a context manager) when done.
    """

    def __init__(self, model: ToolModel, camera: Camera, *, tissue=None, lighting: Lighting | None = None,
                 material: Material | None = None, background_rgb=(0.0, 0.0, 0.0), msaa: int = 4):
        import mujoco

        check_camera(camera)
        self.model = model
        self.camera = camera
        self.tissue = tissue
        if lighting is None:
            # auto exposure: the inverse-square falloff is normalised at the tissue's depth
            lighting = Lighting(ref_distance=tissue.center_depth) if tissue is not None else Lighting()
        self.lighting = lighting
        self.material = material or Material()
        self.background_rgb = tuple(float(c) for c in background_rgb)
        W, H = camera.width, camera.height

        spec = mujoco.MjSpec()
        spec.modelname = "surgipose_synth"
        spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
        spec.option.gravity = [0.0, 0.0, 0.0]
        spec.stat.extent = 1.0
        spec.stat.center = [0.0, 0.0, 0.1]
        vis = spec.visual
        vis.global_.offwidth = W
        vis.global_.offheight = H
        vis.map.znear = NEAR
        vis.map.zfar = FAR
        vis.quality.offsamples = int(msaa)
        vis.quality.shadowsize = 2048
        vis.headlight.active = 1
        vis.headlight.diffuse = [0.0, 0.0, 0.0]
        vis.headlight.specular = [0.0, 0.0, 0.0]

        world = spec.worldbody
        cam = world.add_camera()
        cam.name = "endoscope"
        cam.pos = [0.0, 0.0, 0.0]
        cam.quat = [0.0, 1.0, 0.0, 0.0]        # MuJoCo camera looks along -z with y up: rotate pi about x
        cam.fovy = 45.0                         # replaced by the exact frustum at render time

        light = world.add_light()
        light.name = "endoscope_light"
        light.type = mujoco.mjtLightType.mjLIGHT_SPOT
        light.pos = list(self.lighting.position)
        light.dir = [0.0, 0.0, 1.0]

        # ---------------------------------------------------------------- tool bodies and geoms
        T_shaft_root = np_invert(model.spec.T_root_shaft)
        self._T_shaft_root = T_shaft_root
        root = world.add_body()
        root.name = "L_" + model.root
        root.add_freejoint().name = "tool_free"
        bodies = {model.root: root}
        self._geom_links: list[tuple[str, str, int]] = []   # (geom name, link, visual index)
        self._driven: list[str] = []
        for j in model.joint_order:
            b = bodies[j.parent].add_body()
            b.name = "L_" + j.child
            b.pos = [float(x) for x in j.origin[:3, 3]]
            b.quat = _quat_wxyz(j.origin[:3, :3])
            if j.type in ("revolute", "continuous", "prismatic"):
                jt = b.add_joint()
                jt.name = "J_" + j.name
                jt.type = mujoco.mjtJoint.mjJNT_SLIDE if j.type == "prismatic" else mujoco.mjtJoint.mjJNT_HINGE
                jt.axis = [float(x) for x in j.axis / np.linalg.norm(j.axis)]
                jt.limited = mujoco.mjtLimited.mjLIMITED_FALSE
                self._driven.append(j.name)
            bodies[j.child] = b
        mesh_i = 0
        for ln, body in bodies.items():
            body.explicitinertial = True
            body.mass = 1e-3
            body.inertia = [1e-9, 1e-9, 1e-9]
            for vi, v in enumerate(model.links[ln].visuals):
                if len(v.mesh.faces) == 0:
                    continue
                mname = _mesh_name(mesh_i)
                mesh_i += 1
                me = spec.add_mesh()
                me.name = mname
                me.uservert = np.asarray(v.mesh.vertices, dtype=np.float64).ravel().tolist()
                me.userface = np.asarray(v.mesh.faces, dtype=np.int64).ravel().tolist()
                me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
                mat = spec.add_material()
                mat.name = "mat_" + mname
                mat.rgba = [float(c) for c in v.rgba]
                g = body.add_geom()
                g.name = "G_" + mname
                g.type = mujoco.mjtGeom.mjGEOM_MESH
                g.meshname = mname
                g.material = mat.name
                g.rgba = [float(c) for c in v.rgba]
                g.contype = 0
                g.conaffinity = 0
                g.group = 1
                self._geom_links.append((g.name, ln, vi))
        if not self._geom_links:
            raise SynthError(f"{model.source}: tool model '{model.name}' has no visual geometry to render")

        # ---------------------------------------------------------------- tissue / backdrop
        if tissue is not None:
            tissue.add_to_spec(spec)
        if any(c > 0 for c in self.background_rgb):
            # an unlit far quad, so that anti-aliased tool edges blend into the background colour
            bmat = spec.add_material()
            bmat.name = "mat_backdrop"
            bmat.rgba = [*self.background_rgb, 1.0]
            bmat.emission = 1.0
            bmat.specular = 0.0
            bg = world.add_geom()
            bg.name = "backdrop"
            bg.type = mujoco.mjtGeom.mjGEOM_BOX
            bg.size = [50.0, 50.0, 0.01]
            bg.pos = [0.0, 0.0, 0.8 * FAR]
            bg.material = "mat_backdrop"
            bg.rgba = [*self.background_rgb, 1.0]
            bg.contype = 0
            bg.conaffinity = 0

        try:
            self.mj = spec.compile()
        except Exception as e:  # mujoco raises ValueError with the compiler message
            raise SynthError(f"{model.source}: MuJoCo could not compile the scene ({' '.join(str(e).split())})") from None
        self.data = mujoco.MjData(self.mj)
        self._mujoco = mujoco
        self._cam_id = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope")
        self._light_id = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_LIGHT, "endoscope_light")
        self._qadr = {n: int(self.mj.jnt_qposadr[mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_JOINT, "J_" + n)])
                      for n in self._driven}
        self._free_adr = int(self.mj.jnt_qposadr[mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_JOINT, "tool_free")])
        # geom id -> part id lookup (index 0 = "no geom" after the +1 shift)
        parts = model.link_parts
        self._geom_ids = {}
        lut = np.zeros(self.mj.ngeom + 1, dtype=np.uint8)
        for gname, ln, vi in self._geom_links:
            gid = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_GEOM, gname)
            self._geom_ids[gname] = (gid, ln, vi)
            lut[gid + 1] = PART_IDS[parts[ln]]
        self._part_lut = lut
        self._backdrop_gid = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_GEOM, "backdrop")
        try:
            self._renderer = mujoco.Renderer(self.mj, H, W)
        except Exception as e:
            raise SynthError(f"cannot create an offscreen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')}; "
                             f"without a display use MUJOCO_GL=egl with libEGL/Mesa installed): {' '.join(str(e).split())}") from None
        self._frustum = frustum_from_K(camera.K, W, H, NEAR)
        self._opt = mujoco.MjvOption()
        self.set_lighting(self.lighting)
        self.set_material(self.material)

    # ------------------------------------------------------------------ appearance
    def set_lighting(self, lighting: Lighting) -> None:
        """Change the endoscope light (takes effect at the next render; no recompilation)."""
        m, li = self.mj, self._light_id
        self.lighting = lighting
        col = np.asarray(lighting.color, dtype=float)
        m.light_diffuse[li] = col * lighting.intensity
        m.light_specular[li] = col * lighting.specular
        m.light_ambient[li] = 0.0
        a = lighting.falloff
        m.light_attenuation[li] = [1.0 - a, 0.0, a / lighting.ref_distance ** 2]
        m.light_cutoff[li] = lighting.cutoff_deg
        m.light_exponent[li] = lighting.exponent
        m.light_castshadow[li] = bool(lighting.shadows)
        m.light_pos[li] = lighting.position
        m.light_pos0[li] = lighting.position
        m.vis.headlight.ambient[:] = lighting.ambient

    def set_material(self, material: Material) -> None:
        """Tool specular strength / shininess for every tool geom."""
        self.material = material
        for gid, _, _ in self._geom_ids.values():
            mid = self.mj.geom_matid[gid]
            self.mj.mat_specular[mid] = material.specular
            self.mj.mat_shininess[mid] = material.shininess

    def set_colors(self, colors: dict | None = None) -> None:
        """Override tool colours: ``{link name or part name: rgba or rgb}``; None restores the model's."""
        colors = colors or {}
        parts = self.model.link_parts
        for gid, ln, vi in self._geom_ids.values():
            rgba = self.model.links[ln].visuals[vi].rgba
            c = colors.get(ln, colors.get(parts[ln]))
            if c is not None:
                c = tuple(float(x) for x in c)
                rgba = c + (1.0,) if len(c) == 3 else c
            self.mj.geom_rgba[gid] = rgba
            self.mj.mat_rgba[self.mj.geom_matid[gid]] = rgba

    # ------------------------------------------------------------------ posing and rendering
    def set_state(self, T_camera_shaft: np.ndarray, q) -> None:
        mujoco = self._mujoco
        T = np.asarray(T_camera_shaft, dtype=float).reshape(4, 4)
        q = np.asarray(q, dtype=float).reshape(3)
        if not (np.isfinite(T).all() and np.isfinite(q).all()):
            raise SynthError("render: T_camera_shaft and q must be finite")
        T_cam_root = T @ self._T_shaft_root
        a = self._free_adr
        qpos = self.data.qpos
        qpos[:] = 0.0
        qpos[a:a + 3] = T_cam_root[:3, 3]
        qpos[a + 3:a + 7] = _quat_wxyz(T_cam_root[:3, :3])
        import torch

        vals = self.model.urdf_joint_values(torch.as_tensor(q))
        for name, v in vals.items():
            if name in self._qadr:
                qpos[self._qadr[name]] = float(v)
        mujoco.mj_kinematics(self.mj, self.data)
        mujoco.mj_camlight(self.mj, self.data)

    def _update(self):
        r = self._renderer
        r.update_scene(self.data, camera=self._cam_id, scene_option=self._opt)
        # open meshes (e.g. a clipped shaft tube) show their inner faces: never cull back faces
        r.scene.flags[self._mujoco.mjtRndFlag.mjRND_CULL_FACE] = False
        for c in r.scene.camera:
            for k, v in self._frustum.items():
                setattr(c, k, float(v))

    def render(self, T_camera_shaft: np.ndarray, q, *, rgb: bool = True, depth: bool = False) -> Frame:
        """Render one frame (exact segmentation + optional RGB and metric depth)."""
        self.set_state(T_camera_shaft, q)
        r = self._renderer
        self._update()
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        ids = seg[..., 0].astype(np.int64)
        is_geom = seg[..., 1] == int(self._mujoco.mjtObj.mjOBJ_GEOM)
        parts = np.where(is_geom, self._part_lut[np.clip(ids + 1, 0, len(self._part_lut) - 1)], 0).astype(np.uint8)
        img = None
        if rgb:
            img = r.render().copy()
        dep = None
        if depth:
            r.enable_depth_rendering()
            dep = r.render().astype(np.float32)
            r.disable_depth_rendering()
            bg_ids = [self._backdrop_gid] if self._backdrop_gid >= 0 else []
            dep[(~is_geom) | np.isin(ids, bg_ids) | (dep >= FAR * 0.999)] = np.inf
        return Frame(img, parts > 0, parts, dep)

    def close(self) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def render_frame(model: ToolModel, camera: Camera, T_camera_shaft, q, *, tissue=None,
                 lighting: Lighting | None = None, material: Material | None = None,
                 colors: dict | None = None, background_rgb=(0.0, 0.0, 0.0), depth: bool = False,
                 noise=None, seed: int = 0) -> Frame:
    """Render one image of ``model`` at (``T_camera_shaft``, ``q``) seen by ``camera``.

    ``tissue``: None (plain ``background_rgb``), ``True`` / ``"auto"`` (a seeded procedural tissue placed
    just behind the tool) or a :class:`~surgipose.synth.tissue.Tissue`.  ``lighting`` / ``material`` /
    ``colors`` change the appearance (robustness tests); ``noise`` is a
    :class:`~surgipose.synth.noise.SensorNoise` (or True for the default) applied to the RGB.
    Builds (and frees) a scene per call; use :class:`SynthScene` to render many frames.
    """
    from .noise import SensorNoise
    from .tissue import Tissue

    T = np.asarray(T_camera_shaft, dtype=float).reshape(1, 4, 4)
    qq = np.asarray(q, dtype=float).reshape(1, 3)
    if tissue is True or tissue == "auto":
        tissue = Tissue.behind(model, camera, T, qq, seed=seed)
    with SynthScene(model, camera, tissue=tissue, lighting=lighting, material=material,
                    background_rgb=background_rgb) as sc:
        if colors:
            sc.set_colors(colors)
        fr = sc.render(T[0], qq[0], depth=depth)
    if noise:
        nz = SensorNoise() if noise is True else noise
        fr = replace(fr, rgb=nz.apply(fr.rgb, np.random.default_rng([int(seed), 11])))
    return fr
