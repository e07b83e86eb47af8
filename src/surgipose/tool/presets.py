"""Tool specs for known URDFs, looked up by the URDF's ``<robot name>``.

Each entry is data, not a code path: per-joint sign/offset, the shaft frame in the root link, and
the dVRK tool tip in the jaw frame.  Add a preset here, or put ``<urdf>.surgipose.yaml`` beside a
URDF (same fields, see :func:`surgipose.tool.urdf.load_spec`).
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import np_transform, rpy_to_matrix
from .model import JointMapping, ToolSpec

# dVRK tool-tip rotation (README of dvrk_lnd): columns are the tool-tip axes in the jaw frame
R_TOOLTIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
YAW_TO_TIP = 0.0102      # m, dVRK LND tool-tip distance from the yaw axis
PITCH_TO_YAW = 0.0091    # m, dVRK DH
SHAFT_LENGTH = 0.30      # m of shaft modelled behind the pitch axis (the dvrk_model files clip it to ~40 mm)


def lnd_2026() -> ToolSpec:
    """jhu-dvrk/dvrk_model main 2026 (roll 4670, wrist 0091, tip 006): DH-exact frames."""
    return ToolSpec(T_yaw_tooltip=np_transform(R_TOOLTIP, [0.0, YAW_TO_TIP, 0.0]), shaft_length=SHAFT_LENGTH)


def lnd_2024() -> ToolSpec:
    """jhu-dvrk/dvrk_model Si P420006 (2024): pitch axis is -y (so dVRK pitch = -URDF pitch),
    root frame 9 mm proximal to the pitch axis, jaws along +z of the jaw frame about +x."""
    return ToolSpec(
        joint_map={"wrist_pitch": JointMapping("wrist_pitch", sign=-1.0),
                   "jaw_1": JointMapping("jaw_1"), "jaw_2": JointMapping("jaw_2")},
        T_root_shaft=np_transform(np.eye(3), [0.0, 0.0, 0.009]),
        T_yaw_tooltip=np_transform(rpy_to_matrix([0.0, 0.0, math.pi]), [0.0, 0.0, YAW_TO_TIP]),
        shaft_length=SHAFT_LENGTH,
    )


PRESETS = {
    "dvrk_lnd_006_ee": lnd_2026,
    "dvrk_lnd_420006_ee_2024": lnd_2024,
    "surgipose_builtin_lnd": lnd_2026,
}
