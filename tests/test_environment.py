"""surgipose.environment: the versions a run records (summary.json "versions", the benchmarks' headers)."""
import subprocess
import sys

import numpy as np

import surgipose
from surgipose import environment


def test_versions_are_the_installed_ones():
    import scipy
    import torch

    v = environment.versions()
    assert v["surgipose"] == surgipose.__version__
    assert v["python"] == ".".join(map(str, sys.version_info[:3]))
    assert (v["numpy"], v["torch"], v["scipy"]) == (np.__version__, torch.__version__, scipy.__version__)
    assert v["cuda"] == (torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)


def test_a_package_from_its_first_installed_distribution_or_none(monkeypatch):
    monkeypatch.setattr(environment, "PACKAGES", {"x": ("no-such-distribution-xyz", "numpy"),
                                                  "y": ("no-such-distribution-xyz",)})
    v = environment.versions()
    assert v["x"] == np.__version__ and v["y"] is None
    line = environment.versions_line()
    parts = dict(p.split(" ", 1) for p in line.split(", "))
    assert parts["x"] == np.__version__ and "y" not in parts and parts["surgipose"] == surgipose.__version__


def test_asking_imports_no_heavy_library():
    code = ("import sys, surgipose.environment as e; e.versions(); "
            "print(','.join(m for m in ('torch', 'mujoco', 'cv2', 'numba', 'scipy', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
