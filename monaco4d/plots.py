"""Plotting helpers shared by the evaluation reports and the dataset reports (stats, validate --deep).

matplotlib is imported inside the functions, so importing this module stays cheap (``monaco4d --help``
must not load it).
"""

from __future__ import annotations

import re

import numpy as np


def safe_name(s: str) -> str:
    """``s`` with every run of characters outside ``[A-Za-z0-9._-]`` replaced by ``_`` (a file name part)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s)


def agg_figure(figsize: tuple[float, float]):
    """A matplotlib ``Figure`` on its own Agg canvas: no pyplot, so no global backend switch or figure
    registry in the caller's process. Save it with ``fig.savefig(path, dpi=...)``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def heat_map(values: np.ndarray, vmax: float, cmap: str = "inferno",
             undefined: tuple[int, int, int] = (48, 48, 48)) -> np.ndarray:
    """Colour-map ``values [H, W]`` (0..vmax, larger values saturate) to ``uint8 [H, W, 3]`` RGB;
    NaN pixels get the ``undefined`` colour."""
    import matplotlib

    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    x = np.clip(np.where(finite, v, 0.0) / vmax, 0.0, 1.0)
    rgb = (matplotlib.colormaps[cmap](x)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~finite] = undefined
    return rgb
