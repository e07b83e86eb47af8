"""Small file helpers shared by the package."""
from __future__ import annotations

import json
import os
from pathlib import Path


def write_json(path, obj, indent: int | None = None) -> None:
    """``obj`` as JSON at ``path``, atomically (a temporary file beside it renamed over it): a reader never
    sees it half-written."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent))
    os.replace(tmp, path)
