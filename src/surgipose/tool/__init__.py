"""Tool models: URDF loading, the built-in LND, differentiable FK."""
from .builtin import builtin_lnd, write_urdf
from .model import PARTS, Joint, JointMapping, Link, ToolModel, ToolModelError, ToolSpec, Visual, decimate
from .urdf import SPEC, load_spec, load_urdf


def is_builtin(tool: str | None) -> bool:
    """Whether ``tool`` (a ``--tool`` value) names the built-in LND."""
    return tool in (None, "", "builtin", "builtin:lnd")


def parse_shaft_length(text, auto: bool = False):
    """A ``--shaft-length`` value -> ``"spec"``, None (``mesh``: the meshes as they are), metres, or
    ``"auto"`` (where ``auto`` is allowed)."""
    t = str(text).strip().lower()
    if t == SPEC or (auto and t == "auto"):
        return t
    if t == "mesh":
        return None
    try:
        v = float(t)
    except ValueError:
        v = float("nan")
    if not v > 0:
        raise ToolModelError(f"--shaft-length {text}: expected metres > 0, {'auto, ' if auto else ''}spec or mesh")
    return v


def load_tool(tool: str | None = None, shaft_length: float | None | str = SPEC) -> ToolModel:
    """``None`` / ``"builtin"`` -> the built-in LND; otherwise a URDF path.  ``shaft_length`` (URDFs):
    metres of shaft behind the wrist-pitch axis, None: the meshes as they are, ``"spec"``: the tool
    spec's (0.30 m for the dvrk_model presets; see :func:`load_urdf`)."""
    if is_builtin(tool):
        if shaft_length != SPEC:
            raise ToolModelError("the built-in tool's shaft is part of its model (0.30 m behind the pitch axis); "
                                 "a shaft length applies to URDF tools")
        return builtin_lnd()
    return load_urdf(tool, shaft_length=shaft_length)


__all__ = ["PARTS", "Joint", "JointMapping", "Link", "ToolModel", "ToolModelError", "ToolSpec", "Visual",
           "builtin_lnd", "decimate", "is_builtin", "load_spec", "load_tool", "load_urdf", "parse_shaft_length",
           "write_urdf"]
