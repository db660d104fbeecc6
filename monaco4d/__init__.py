"""Monaco4D: dataset toolkit for the multi-view Formula 1 4D reconstruction benchmark.

Heavy submodules are imported lazily so that ``import monaco4d`` and ``monaco4d --help`` stay fast.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"
FORMAT_VERSION = "1.0"

_LAZY = {
    "Dataset": "monaco4d.dataset",
    "Sequence": "monaco4d.dataset",
    "Camera": "monaco4d.cameras",
    "project_scene_flow": "monaco4d.dataset",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'monaco4d' has no attribute {name!r}")
