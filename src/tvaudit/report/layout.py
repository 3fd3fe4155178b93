"""Text that does not collide: label placement next to points, and the check that nothing overlaps.

Both measure text as matplotlib draws it (the Agg renderer's window extents, in pixels), so what
they decide holds for the saved PNG, PDF and SVG alike (the same figure size and fonts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from matplotlib.figure import Figure
from matplotlib.text import Annotation, Text
from matplotlib.transforms import Bbox

# candidate offsets (points) around a marker, nearest first; the far ones get a leader line
_RINGS = (7, 13, 20, 28, 38, 50, 65)
_ANGLES = (30, -30, 150, -150, 90, -90, 0, 180, 60, -60, 120, -120, 15, -15, 165, -165, 45, -45, 135, -135, 75, -75,
           105, -105)


def _renderer(fig: Figure):
    return fig.canvas.get_renderer()


def text_boxes(fig: Figure) -> list[tuple[Text, Bbox]]:
    """Every drawn, non-empty text of the figure (titles, tick labels, legends, annotations) with its box."""
    renderer = _renderer(fig)
    fig.draw_without_rendering()  # tick labels and layouts are final only after a draw
    hidden = _undrawn_tick_labels(fig)
    return [(t, _box(t, renderer)) for t in fig.findobj(Text)
            if t.get_visible() and t.get_text().strip() and (t.axes is None or t.axes.get_visible())
            and id(t) not in hidden]


def _box(text: Text, renderer) -> Bbox:
    """The text's own box (an annotation's extent would include its leader line)."""
    if isinstance(text, Annotation):
        text.update_positions(renderer)  # where its offset puts it, before measuring the text alone
    return Text.get_window_extent(text, renderer)


def _undrawn_tick_labels(fig: Figure) -> set[int]:
    """Tick labels matplotlib keeps but does not draw: those of ticks outside their axis' view."""
    out = set()
    for ax in fig.axes:
        for axis in ax._axis_map.values():
            lo, hi = sorted(axis.get_view_interval())
            tol = 1e-9 * max(1.0, abs(hi - lo))
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not lo - tol <= tick.get_loc() <= hi + tol:
                    out.update((id(tick.label1), id(tick.label2)))
    return out


def overlapping_texts(fig: Figure, pad: float = 0.0) -> list[tuple[str, str]]:
    """Pairs of texts whose boxes intersect (a text inside its own legend frame is fine)."""
    boxes = text_boxes(fig)
    found = []
    for i, (a, ba) in enumerate(boxes):
        for b, bb in boxes[i + 1:]:
            if _intersect(ba, bb, pad):
                found.append((a.get_text(), b.get_text()))
    return found


def _intersect(a: Bbox, b: Bbox, pad: float = 0.0) -> bool:
    return a.x0 < b.x1 + pad and b.x0 < a.x1 + pad and a.y0 < b.y1 + pad and b.y0 < a.y1 + pad


def place_labels(ax, points: Sequence[tuple[float, float, str]], obstacles: Sequence[Bbox] = (),
                 **text_kw) -> list[Text]:
    """Annotate each (x, y, label) next to its point where the label hits no other label, no marker of
    `points` and none of `obstacles` (pixel boxes), and stays inside the axes; labels that must go
    further out get a thin leader line. Deterministic: points are placed in the order given."""
    fig = ax.figure
    renderer = _renderer(fig)
    fig.draw_without_rendering()
    to_px = ax.transData.transform
    marker_r = 4.0 * fig.dpi / 72.0
    markers = [Bbox.from_extents(px - marker_r, py - marker_r, px + marker_r, py + marker_r)
               for px, py in (to_px((x, y)) for x, y, _ in points)]
    frame = ax.get_window_extent(renderer)
    taken: list[Bbox] = [*markers, *obstacles]
    placed = []
    for x, y, label in points:
        text = None
        for ring in _RINGS:
            for angle in _ANGLES:
                dx, dy = ring * math.cos(math.radians(angle)), ring * math.sin(math.radians(angle))
                ha = "left" if dx > 1 else "right" if dx < -1 else "center"
                va = "bottom" if dy > 1 else "top" if dy < -1 else "center"
                arrow = {"arrowprops": {"arrowstyle": "-", "color": "0.5", "linewidth": 0.5,
                                        "shrinkA": 0, "shrinkB": 3}} if ring > _RINGS[1] else {}
                candidate = ax.annotate(label, (x, y), xytext=(dx, dy), textcoords="offset points", ha=ha, va=va,
                                        annotation_clip=False, **arrow, **text_kw)
                box = _box(candidate, renderer)
                inside = frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1
                if inside and not any(_intersect(box, t) for t in taken):
                    text = candidate
                    taken.append(box)
                    break
                candidate.remove()
            if text is not None:
                break
        if text is None:  # nowhere free: the last resort is the nearest spot, drawn, and the test will say so
            text = ax.annotate(label, (x, y), xytext=(_RINGS[0], _RINGS[0]), textcoords="offset points", **text_kw)
            taken.append(_box(text, renderer))
        placed.append(text)
    return placed
