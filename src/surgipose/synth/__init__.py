"""Synthetic ground truth with MuJoCo: test videos and the multi-view training set.

Library entry points (all seeded and deterministic; MuJoCo renders offscreen, ``MUJOCO_GL=egl``):

* :func:`render_video` -- a video of a tool model moving along a trajectory in front of a fixed
  endoscope, with exact masks, SAM2-like noisy masks, part masks, ``camera.yaml`` and ``gt.csv``;
* :class:`Trajectory` / :func:`make_trajectory` -- per-frame ``T_camera_shaft`` (N,4,4) and joints
  ``q`` (N,3): ``tissue_lift``, ``needle_pickup``, ``random``, ``replay`` (recorded dVRK motion);
* :func:`render_frame` -- one image (rgb, mask, part mask, optional depth) for a given
  (T_camera_shaft, q), with lighting / colour / material / noise options for robustness tests;
  :class:`SynthScene` renders many frames of one scene;
* :func:`generate_dataset` -- the seed paper's multi-view training set (resumable, multi-process).
"""
import importlib

# name -> submodule; imported on first use, so that ``import surgipose.synth`` (and the command line that
# lists its subcommands) does not load MuJoCo and torch
_WHERE = {
    **dict.fromkeys(("CollisionChecker", "DatasetConfig", "generate_dataset"), "dataset"),
    **dict.fromkeys(("MaskNoise", "SensorNoise", "noisy_mask"), "noise"),
    **dict.fromkeys(("PART_IDS", "Frame", "Lighting", "Material", "SynthError", "SynthScene", "frustum_from_K",
                     "render_frame"), "scene"),
    **dict.fromkeys(("Tissue", "tissue_texture"), "tissue"),
    **dict.fromkeys(("TRAJECTORIES", "Trajectory", "load_dvrk_recording", "make_trajectory", "needle_pickup",
                     "random_motion", "replay", "tissue_lift"), "trajectories"),
    "render_video": "video",
}

__all__ = ["CollisionChecker", "DatasetConfig", "Frame", "Lighting", "MaskNoise", "Material", "PART_IDS",
           "SensorNoise", "SynthError", "SynthScene", "TRAJECTORIES", "Tissue", "Trajectory", "frustum_from_K",
           "generate_dataset", "load_dvrk_recording", "make_trajectory", "needle_pickup", "noisy_mask",
           "random_motion", "render_frame", "render_video", "replay", "tissue_lift", "tissue_texture"]


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
