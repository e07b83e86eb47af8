"""What produced a result: the versions of surgipose, Python and the packages its numbers depend on
(the renderer of the synthetic videos, the kernels, the solver), and the CUDA device torch sees.

``surgipose track`` writes :func:`versions` into ``summary.json`` ("versions") and the benchmarks print
it, so that two runs' figures can be compared knowing whether the software under them was the same:
a new MuJoCo renders the synthetic videos slightly differently, and the tracker's decisions (a
search won or lost by a few per cent) then move some rows."""
from __future__ import annotations

import platform
import sys
from importlib import metadata

from . import __version__

# the packages a run's numbers depend on: name -> the distributions (as pip names them) that provide it
PACKAGES = {"torch": ("torch",), "numpy": ("numpy",), "scipy": ("scipy",), "numba": ("numba",), "mujoco": ("mujoco",),
            "opencv": ("opencv-python-headless", "opencv-python", "opencv-contrib-python-headless",
                       "opencv-contrib-python"),
            "av": ("av",), "trimesh": ("trimesh",)}


def versions() -> dict:
    """{"surgipose", "python", each of :data:`PACKAGES` (None where it is not installed), "cuda"}: "cuda" is
    the first CUDA device's name where torch is already imported and sees one, else None (this function
    imports nothing heavy itself)."""
    out = {"surgipose": __version__, "python": platform.python_version()}
    for name, dists in PACKAGES.items():
        out[name] = None
        for dist in dists:
            try:
                out[name] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    torch = sys.modules.get("torch")
    out["cuda"] = torch.cuda.get_device_name(0) if torch is not None and torch.cuda.is_available() else None
    return out


def versions_line() -> str:
    """:func:`versions` on one line, for a benchmark's header: ``surgipose 0.1.0, python 3.11.2, torch ...``."""
    return ", ".join(f"{k} {v}" for k, v in versions().items() if v is not None)
