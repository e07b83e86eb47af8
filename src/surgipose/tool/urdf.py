"""Load any URDF with meshes (OBJ / STL / DAE; mesh ``scale`` honoured) into a :class:`ToolModel`.

The tool spec (joint mapping with per-joint sign/offset, shaft frame, tool tip) comes from, in order:
an explicit ``spec`` argument, a sidecar ``<urdf>.surgipose.yaml`` file, a preset registered for the
URDF's ``<robot name>`` (:mod:`surgipose.tool.presets`), or the defaults (joints named
``wrist_pitch``/``jaw_1``/``jaw_2``, shaft frame = root link, tool tip derived from ``jaw_1_tip_link``).
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh
import yaml

from ..geometry import np_transform, rpy_to_matrix
from ..joints import JointLimits
from .model import Joint, JointMapping, Link, ToolModel, ToolModelError, ToolSpec, Visual


def _origin(el) -> np.ndarray:
    if el is None:
        return np.eye(4)
    xyz = [float(x) for x in el.get("xyz", "0 0 0").split()]
    rpy = [float(x) for x in el.get("rpy", "0 0 0").split()]
    return np_transform(rpy_to_matrix(rpy), xyz)


def _resolve_mesh(filename: str, urdf_dir: Path, urdf_path: Path) -> Path:
    fn = filename
    for prefix in ("package://", "file://"):
        if fn.startswith(prefix):
            fn = fn[len(prefix):]
    cands = [urdf_dir / fn, Path(fn)]
    if filename.startswith("package://"):
        # package://pkg/rest -> try rest relative to the URDF and its parents
        rest = fn.split("/", 1)[1] if "/" in fn else fn
        for up in [urdf_dir, *urdf_dir.parents][:4]:
            cands += [up / rest, up / fn]
    for c in cands:
        if c.is_file():
            return c
    raise ToolModelError(f"{urdf_path}: mesh '{filename}' not found (looked in {urdf_dir})")


def _load_mesh(path: Path, urdf_path: Path) -> trimesh.Trimesh:
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types
        raise ToolModelError(f"{path}: unreadable mesh ({type(e).__name__}: {e}) referenced by {urdf_path}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ToolModelError(f"{path}: mesh has no triangles (referenced by {urdf_path})")
    return trimesh.Trimesh(np.asarray(loaded.vertices, float), np.asarray(loaded.faces), process=True)


SPEC = "spec"     # load_urdf(shaft_length=SPEC): the spec's shaft length


def load_urdf(path: str | os.PathLike, spec: ToolSpec | None = None, load_meshes: bool = True,
              shaft_length: float | None | str = SPEC) -> ToolModel:
    """``shaft_length``: metres of shaft behind the wrist-pitch axis (a shorter shaft mesh is extended),
    None: the meshes as they are, ``"spec"``: the spec's (:class:`ToolSpec`)."""
    path = Path(path)
    if not path.is_file():
        raise ToolModelError(f"{path}: URDF file not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ToolModelError(f"{path}: not valid XML ({e})") from None
    except OSError as e:
        raise ToolModelError(f"{path}: unreadable URDF ({e.strerror or e})") from None
    if root.tag != "robot":
        raise ToolModelError(f"{path}: not a URDF (root element is <{root.tag}>, expected <robot>)")
    where = "<robot>"  # element being parsed, for error messages
    try:
        name = root.get("name", path.stem)
        materials = {}
        for m in root.findall("material"):
            where = f"material '{m.get('name')}'"
            c = m.find("color")
            if c is not None and m.get("name"):
                materials[m.get("name")] = tuple(float(x) for x in c.get("rgba", "0.7 0.7 0.7 1").split())

        links = []
        for le in root.findall("link"):
            where = f"link '{le.get('name')}'"
            link = Link(le.get("name"))
            for ve in le.findall("visual"):
                g = ve.find("geometry")
                if g is None:
                    continue
                T = _origin(ve.find("origin"))
                rgba = (0.7, 0.7, 0.7, 1.0)
                me = ve.find("material")
                if me is not None:
                    c = me.find("color")
                    if c is not None:
                        rgba = tuple(float(x) for x in c.get("rgba").split())
                    elif me.get("name") in materials:
                        rgba = materials[me.get("name")]
                if not load_meshes:
                    continue
                mesh = None
                if (e := g.find("mesh")) is not None:
                    mp = _resolve_mesh(e.get("filename", ""), path.parent, path)
                    mesh = _load_mesh(mp, path)
                    scale = [float(s) for s in e.get("scale", "1 1 1").split()]
                    if len(scale) == 1:
                        scale = scale * 3
                    mesh.apply_scale(scale) if len(set(scale)) == 1 else mesh.apply_transform(np.diag(scale + [1.0]))
                elif (e := g.find("cylinder")) is not None:
                    mesh = trimesh.creation.cylinder(radius=float(e.get("radius")), height=float(e.get("length")), sections=32)
                elif (e := g.find("box")) is not None:
                    mesh = trimesh.creation.box([float(s) for s in e.get("size").split()])
                elif (e := g.find("sphere")) is not None:
                    mesh = trimesh.creation.icosphere(radius=float(e.get("radius")), subdivisions=2)
                if mesh is not None:
                    mesh.apply_transform(T)
                    link.visuals.append(Visual(mesh, rgba))
            links.append(link)

        joints = []
        for je in root.findall("joint"):
            where = f"joint '{je.get('name')}'"
            jtype = je.get("type", "fixed")
            pe, ce = je.find("parent"), je.find("child")
            if pe is None or ce is None:
                raise ToolModelError(f"{path}: joint '{je.get('name')}' lacks <parent> or <child>")
            ax = je.find("axis")
            axis = np.array([float(x) for x in ax.get("xyz").split()]) if ax is not None else np.array([1.0, 0, 0])
            if jtype not in ("fixed", "floating") and not np.linalg.norm(axis) > 0:
                raise ToolModelError(f"{path}: joint '{je.get('name')}' has a zero-length <axis>")
            lim = je.find("limit")
            lo = float(lim.get("lower", "-inf")) if lim is not None else -np.inf
            hi = float(lim.get("upper", "inf")) if lim is not None else np.inf
            if jtype == "continuous":
                lo, hi = -np.inf, np.inf
            joints.append(Joint(je.get("name"), "fixed" if jtype == "floating" else jtype,
                                pe.get("link"), ce.get("link"), _origin(je.find("origin")), axis, lo, hi))
    except ToolModelError:
        raise
    except (ValueError, TypeError, AttributeError, IndexError) as e:
        raise ToolModelError(f"{path}: malformed URDF at {where} ({type(e).__name__}: {e})") from None

    if spec is None:
        spec = _find_spec(path, name, joints)
    if shaft_length != SPEC:
        if shaft_length is not None and not float(shaft_length) > 0:
            raise ToolModelError(f"{path}: shaft length must be > 0 m (None: the meshes as they are), not {shaft_length}")
        spec = replace(spec, shaft_length=None if shaft_length is None else float(shaft_length))
    return ToolModel(name, links, joints, spec, source=str(path))


def _find_spec(path: Path, robot_name: str, joints: list[Joint]) -> ToolSpec:
    from .presets import PRESETS

    side = path.with_suffix(".surgipose.yaml")
    if side.is_file():
        return load_spec(side)
    if robot_name in PRESETS:
        return PRESETS[robot_name]()
    return default_spec(joints, path)


def default_spec(joints: list[Joint], path) -> ToolSpec:
    """Joints named as SurgiPose's, shaft = root, tool tip = ``jaw_1_tip`` offset (if present)."""
    by_name = {j.name: j for j in joints}
    spec = ToolSpec()
    if "jaw_1" in by_name:
        j1 = by_name["jaw_1"]
        tip = [j for j in joints if j.parent == j1.child and j.type == "fixed" and "tip" in j.name]
        if tip:
            spec.T_yaw_tooltip = tip[0].origin
    return spec


def load_spec(path: str | os.PathLike) -> ToolSpec:
    """Read a tool spec YAML: joint_map {wrist_pitch: {urdf_joint, sign, offset}, ...},
    T_root_shaft (4x4), T_yaw_tooltip (4x4, tip in the jaw_1 joint frame at jaw_1 = jaw_2), limits, shaft_radius, shaft_length."""
    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise ToolModelError(f"{path}: unreadable tool spec ({' '.join(str(e).split())})") from None
    if not isinstance(d, dict):
        raise ToolModelError(f"{path}: bad tool spec (expected a mapping of joint_map, T_root_shaft, ...)")
    spec = ToolSpec()
    try:
        if "joint_map" in d:
            spec.joint_map = {k: JointMapping(**v) if isinstance(v, dict) else JointMapping(str(v))
                              for k, v in d["joint_map"].items()}
        for key in ("T_root_shaft", "T_yaw_tooltip"):
            if key in d:
                setattr(spec, key, np.asarray(d[key], dtype=float).reshape(4, 4))
        if "limits" in d:
            spec.limits = JointLimits(**{k: tuple(v) for k, v in d["limits"].items()})
        if "shaft_radius" in d:
            spec.shaft_radius = float(d["shaft_radius"])
        if "shaft_length" in d:
            spec.shaft_length = None if d["shaft_length"] is None else float(d["shaft_length"])
    except (TypeError, ValueError, AttributeError) as e:
        raise ToolModelError(f"{path}: bad tool spec ({e})") from None
    return spec
