"""Headless figures: matplotlib ``Figure`` objects with the Agg canvas, never pyplot.

Using :class:`matplotlib.figure.Figure` directly keeps these modules free of global pyplot state
and of any GUI backend, so they work on servers and in threads without ``matplotlib.use``.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Tuple, Union

from ..io._atomic import atomic_path

PathLike = Union[str, os.PathLike]


def new_axes(ax=None, figsize: Tuple[float, float] = (7.0, 4.5)):
    """``(figure, axes)``: the given axes and its figure, or a new Agg figure with one axes."""
    if ax is not None:
        return ax.figure, ax
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def save_figure(fig, path: PathLike, *, dpi: int = 150) -> None:
    """Save ``fig`` to ``path`` atomically; the extension (``.png``, ``.pdf``, ``.svg``) picks
    the format."""
    ext = Path(path).suffix.lower().lstrip(".")
    if ext not in ("png", "pdf", "svg", "jpg", "jpeg"):
        raise ValueError(f"save_figure: {os.fspath(path)!r}: extension {ext!r} is not one of "
                         "png, pdf, svg, jpg")
    buf = io.BytesIO()
    fig.savefig(buf, format=ext, dpi=dpi)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(buf.getvalue())
