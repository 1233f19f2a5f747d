"""The drawing helpers every figure of the project uses (files, the HTML report, systems):
a headless figure, its PNG, sets drawn in a plane, and the step a figure of sets shows."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..sets import Polytope

__all__ = [
    "COLOURS",
    "new_figure",
    "png_bytes",
    "save_png",
    "note",
    "draw_box",
    "draw_polygon",
    "box_volumes",
    "representative_step",
]


COLOURS = ("#1f77b4", "#2ca02c", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
"""The agents' colours of the figures, in the run's agent order (a fleet larger than this is
drawn grey, its worst agent in the first colour)."""

def new_figure(figsize, dpi: int):
    """A matplotlib figure on the Agg canvas (no display, no pyplot state)."""
    # (heavy: matplotlib, only when a figure is drawn)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def save_png(fig, path, dpi: int) -> Path:
    """Write ``fig`` as a PNG with an adaptive 256-colour palette (a third of the RGBA size)."""
    from PIL import Image  # (heavy: Pillow, only when an image is written)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Image.open(io.BytesIO(png_bytes(fig, dpi))) as img:
        img.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(
            path, format="PNG", optimize=True
        )
    return path


def note(fig, text: str):
    """``fig`` with ``text`` in grey in its middle and no axes: what a figure that cannot be
    drawn from a run shows instead (one bad figure must not cost the rest of a report)."""
    ax = fig.add_subplot(1, 1, 1)
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.3")
    ax.set_axis_off()
    return fig


def draw_box(ax, lo, hi, **kw) -> None:
    """The axis-aligned rectangle ``[lo, hi]`` (2-D)."""
    from matplotlib.patches import Rectangle  # (heavy: matplotlib, only when a figure is drawn)

    ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **kw))


def draw_polygon(ax, H, b, **kw):
    """The polygon ``{x : H x <= b}``; its vertices in angular order, or None (and nothing
    drawn) when it is empty or degenerate."""
    from matplotlib.patches import Polygon  # (heavy: matplotlib, only when a figure is drawn)

    try:
        V = Polytope(H, b).vertices()
    except Exception:  # noqa: BLE001 - an empty or degenerate set is simply not drawn
        return None
    if len(V) < 3:
        return None
    c = V.mean(axis=0)
    V = V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]
    ax.add_patch(Polygon(V, closed=True, **kw))
    return V


def box_volumes(tightened_x_b: np.ndarray) -> np.ndarray:
    """Volumes ``(T,)`` of the boxes ``{e : [I; -I] e <= b}``, offsets ``(T, 2n)``; an empty or
    undefined (NaN) box counts 0."""
    b = np.nan_to_num(np.atleast_2d(np.asarray(tightened_x_b, float)), nan=0.0)
    n = b.shape[1] // 2
    return np.prod(np.clip(b[:, :n] + b[:, n:], 0.0, None), axis=1)


def representative_step(tightened_x_b: np.ndarray) -> int:
    """The step whose ``Ẽ_N`` volume is the median of the run (the paper shows one step)."""
    vol = box_volumes(tightened_x_b)
    return int(np.argsort(vol, kind="stable")[len(vol) // 2])
