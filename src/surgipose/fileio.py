"""Small file helpers shared by the package."""
from __future__ import annotations

import json
import os
from pathlib import Path


def write_text(path, text: str) -> None:
    """``text`` at ``path``, atomically (a temporary file beside it renamed over it): a reader never sees it
    half-written."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:      # (newline="": the text's own line ends, e.g. csv's \r\n)
        f.write(text)
    os.replace(tmp, path)


def write_json(path, obj, indent: int | None = None) -> None:
    """``obj`` as JSON at ``path``, atomically (:func:`write_text`)."""
    write_text(path, json.dumps(obj, indent=indent))
