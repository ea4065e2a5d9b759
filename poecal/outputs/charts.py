"""Charts as SVG text: the report's figures, drawn in milliseconds and embedded in the page as they are.

matplotlib laid out and rasterised the calibration report's six figures in about 1.5 s (its import 0.4 s more), longer
than the calibration of a 120 s walk. A report's figures are lines, markers, bars and bands on linear or log axes;
this module writes exactly those as SVG elements in data coordinates mapped to pixels, and the browser draws them
(text stays text: sharp at any zoom, searchable, and every label is escaped, so URDF names are never markup).

A :class:`Figure` holds a grid of :class:`Axes`; each axes collects what is drawn on it and is laid out when the
figure is written (margins from its tick labels' estimated widths). Colours are CSS colours.

>>> fig = Figure(400, 200, title="a & b")
>>> ax = fig.axes[0]
>>> ax.line([0, 1, 2], [0, 1, 4], color="#2ca02c", label="y = x^2")
>>> ax.set(xlabel="x", ylabel="y", legend_loc="upper left")
>>> svg = fig.to_svg()
>>> svg.startswith("<svg") and "a &amp; b" in svg and "y = x^2" in svg
True
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Figure", "Axes", "nice_ticks", "log_ticks", "text_width_px", "tick_label"]

#: Widths of a sans-serif font's characters in em (DejaVu Sans / Helvetica-like), for laying out labels; the
#: browser draws the text, so an estimate within ~10 % only moves a margin.
_NARROW = set("il.,:;'|!I[]()ftj ")
_WIDE = set("mwMW@%")


def text_width_px(text: str, size_px: float) -> float:
    """Estimated width of ``text`` in a sans-serif font of ``size_px`` pixels.

    >>> round(text_width_px("mm", 10), 1), round(text_width_px("ii", 10), 1)
    (17.0, 6.0)
    """
    em = sum(0.3 if c in _NARROW else 0.85 if c in _WIDE else 0.6 if c.isupper() or c.isdigit() else 0.55
             for c in text)
    return em * size_px


def nice_ticks(lo: float, hi: float, target: int = 6) -> np.ndarray:
    """Round tick values (steps 1, 2, 2.5 or 5 times a power of ten) covering ``[lo, hi]``, about ``target``.

    >>> nice_ticks(0.0, 1.0).tolist()
    [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    >>> nice_ticks(-3.2, 41.0).tolist()
    [0.0, 10.0, 20.0, 30.0, 40.0]
    """
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        return np.array([lo])
    e = math.floor(math.log10((hi - lo) / max(target - 1, 1)))

    def count(step):
        return math.floor(hi / step + 1e-9) - math.ceil(lo / step - 1e-9) + 1

    # of the round steps near the range's size, the one whose tick count is nearest the target (coarser on ties)
    steps = [m * 10.0**k for k in (e - 1, e, e + 1) for m in (1.0, 2.0, 2.5, 5.0)]
    step = min((st for st in steps if count(st) >= 3), key=lambda st: (abs(count(st) - target), -st),
               default=steps[0])
    first = math.ceil(lo / step - 1e-9) * step
    ticks = first + step * np.arange(count(step))
    return np.round(ticks, max(0, 1 - math.floor(math.log10(step)))) + 0.0


def log_ticks(lo: float, hi: float) -> np.ndarray:
    """Tick values of a log axis over ``[lo, hi]`` (both > 0): the decades, and 2 and 5 times them when the range
    spans fewer than three decades (every other decade beyond eight).

    >>> log_ticks(0.03, 0.4).tolist()
    [0.05, 0.1, 0.2]
    >>> log_ticks(1e-6, 10.0).tolist()
    [1e-06, 1e-05, 0.0001, 0.001, 0.01, 0.1, 1.0, 10.0]
    """
    a, b = math.floor(math.log10(lo) + 1e-9), math.ceil(math.log10(hi) - 1e-9)
    subs = (1.0, 2.0, 5.0) if math.log10(hi / lo) < 3 else (1.0,)
    every = 2 if b - a > 8 else 1
    vals = [m * 10.0**e for e in range(a, b + 1) if (e - a) % every == 0 for m in subs]
    return np.array([float(f"{v:.12g}") for v in vals if lo * (1 - 1e-9) <= v <= hi * (1 + 1e-9)])


def tick_label(v: float, ticks: np.ndarray) -> str:
    """A tick's label, with the fewest decimals that write every one of ``ticks`` exactly.

    >>> [tick_label(v, np.array([0.0, 0.25, 0.5])) for v in (0.0, 0.25, 0.5)]
    ['0', '0.25', '0.50']
    >>> tick_label(2e-5, np.array([1e-5, 2e-5]))
    '2e-05'
    """
    t = np.asarray(ticks, float)
    t = t[np.isfinite(t)]
    big = float(np.abs(t).max()) if t.size else abs(v)
    nonzero = np.abs(t[t != 0])
    if big >= 1e6 or (nonzero.size and nonzero.min() < 1e-3):
        return f"{v:.3g}"
    digits = next((k for k in range(0, 7) if np.all(np.abs(np.round(t, k) - t) <= 1e-9 * max(big, 1e-12))), 6)
    s = f"{v:.{digits}f}"
    return "0" if float(s) == 0 else s


def _esc(text: str) -> str:
    return html.escape(str(text), quote=True)


def _fmt(v: float) -> str:
    return f"{v:.1f}".rstrip("0").rstrip(".")


@dataclass
class _Item:
    kind: str  # line, markers, hbars, vbars, xerr, hline, vline, vspan, text
    data: dict


@dataclass
class Axes:
    """One panel: what is drawn in data coordinates, its scales, ticks, labels and legend."""

    title: str = ""
    xlabel: str = ""
    ylabel: str = ""
    log_x: bool = False
    log_y: bool = False
    xlim: tuple[float | None, float | None] = (None, None)
    ylim: tuple[float | None, float | None] = (None, None)
    legend_loc: str | None = None  # "upper left", "upper right", "lower left", "lower right"
    legend_cols: int = 1
    xticks: tuple[np.ndarray, list[str]] | None = None
    yticks: tuple[np.ndarray, list[str]] | None = None
    rotate_xticks: bool = False
    integer_x: bool = False
    tick_font_px: float = 10.0
    items: list[_Item] = field(default_factory=list)
    legend: list[tuple[str, dict]] = field(default_factory=list)

    def set(self, **kw) -> None:
        """Set fields by name (``title``, ``xlabel``, ``log_y``, ``ylim``, ``legend_loc``, ...)."""
        for k, v in kw.items():
            if not hasattr(self, k):
                raise TypeError(f"Axes has no setting {k!r}")
            setattr(self, k, v)

    def _label(self, label, **style):
        if label:
            self.legend.append((str(label), style))

    def line(self, x, y, color: str = "black", width: float = 1.5, dash: str | None = None,
             marker: str | None = None, marker_px: float = 5.0, label: str | None = None, step: bool = False) -> None:
        """A polyline through ``(x, y)`` (``step``: held until the next x), optionally with markers ``o``/``x``."""
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        if step and x.size > 1:
            x, y = np.repeat(x, 2)[1:], np.repeat(y, 2)[:-1]
        self.items.append(_Item("line", dict(x=x, y=y, color=color, width=width, dash=dash)))
        if marker:
            self.items.append(_Item("markers", dict(x=x, y=y, color=color, marker=marker, size=marker_px)))
        self._label(label, kind="line", color=color, width=width, dash=dash, marker=marker)

    def markers(self, x, y, color: str = "black", marker: str = "o", size_px: float = 5.0,
                label: str | None = None, hollow: bool = False) -> None:
        """Markers (``o`` filled or ``hollow``, ``x``) at ``(x, y)``."""
        self.items.append(_Item("markers", dict(x=np.asarray(x, float).ravel(), y=np.asarray(y, float).ravel(),
                                                color=color, marker=marker, size=size_px, hollow=hollow)))
        self._label(label, kind="marker", color=color, marker=marker, hollow=hollow)

    def hbars(self, y, left, width, height: float = 0.6, color: str = "black", opacity: float = 1.0,
              label: str | None = None) -> None:
        """Horizontal bars from ``left`` to ``left + width`` at each ``y``."""
        self.items.append(_Item("hbars", dict(y=np.asarray(y, float), left=np.asarray(left, float),
                                              width=np.asarray(width, float), height=height, color=color,
                                              opacity=opacity)))
        self._label(label, kind="patch", color=color, opacity=opacity)

    def vbars(self, x, heights, width: float = 0.8, colors=None, outlines=None, color: str = "black") -> None:
        """Vertical bars from 0 to ``heights`` at each ``x``; per-bar ``colors`` and ``outlines`` (None: none)."""
        x = np.asarray(x, float)
        n = x.size
        self.items.append(_Item("vbars", dict(x=x, h=np.asarray(heights, float), width=width,
                                              colors=list(colors) if colors is not None else [color] * n,
                                              outlines=list(outlines) if outlines is not None else [None] * n)))

    def patch_label(self, label: str, color: str, opacity: float = 1.0) -> None:
        """A legend entry for a filled patch of ``color``."""
        self._label(label, kind="patch", color=color, opacity=opacity)

    def xerrorbars(self, x, y, xerr, color: str = "black", label: str | None = None) -> None:
        """Points at ``(x, y)`` with horizontal bars ``x +- xerr`` and caps."""
        self.items.append(_Item("xerr", dict(x=np.asarray(x, float), y=np.asarray(y, float),
                                             e=np.asarray(xerr, float), color=color)))
        self.items.append(_Item("markers", dict(x=np.asarray(x, float), y=np.asarray(y, float), color=color,
                                                marker="o", size=5.0)))
        self._label(label, kind="line", color=color, width=1.2, dash=None, marker="o")

    def hline(self, y: float, color: str = "black", width: float = 1.0, dash: str | None = None,
              label: str | None = None) -> None:
        self.items.append(_Item("hline", dict(v=float(y), color=color, width=width, dash=dash)))
        self._label(label, kind="line", color=color, width=width, dash=dash, marker=None)

    def vline(self, x: float, color: str = "black", width: float = 1.0, dash: str | None = None,
              label: str | None = None) -> None:
        self.items.append(_Item("vline", dict(v=float(x), color=color, width=width, dash=dash)))
        self._label(label, kind="line", color=color, width=width, dash=dash, marker=None)

    def vspan(self, x0: float, x1: float, color: str = "black", opacity: float = 0.2,
              label: str | None = None) -> None:
        self.items.append(_Item("vspan", dict(a=float(x0), b=float(x1), color=color, opacity=opacity)))
        self._label(label, kind="patch", color=color, opacity=opacity)

    def text(self, x: float, y: float, text: str, size_px: float = 10.0, color: str = "black") -> None:
        """``text`` with its lower left corner at data ``(x, y)``."""
        self.items.append(_Item("text", dict(x=float(x), y=float(y), s=str(text), size=size_px, color=color)))

    # ---- layout -------------------------------------------------------------------------------------------
    def _extent(self, axis: str) -> tuple[float, float]:
        vals = []
        for it in self.items:
            d, k = it.data, it.kind
            if axis == "x":
                if k in ("line", "markers", "xerr"):
                    vals.append(d["x"] - d["e"] if k == "xerr" else d["x"])
                    if k == "xerr":
                        vals.append(d["x"] + d["e"])
                elif k == "hbars":
                    vals += [d["left"], d["left"] + d["width"]]
                elif k == "vbars":
                    vals += [d["x"] - d["width"] / 2, d["x"] + d["width"] / 2]
                elif k == "vline":
                    vals.append(np.array([d["v"]]))
                elif k == "vspan":
                    vals.append(np.array([d["a"], d["b"]]))
            else:
                if k in ("line", "markers", "xerr"):
                    vals.append(d["y"])
                elif k == "hbars":
                    vals += [d["y"] - d["height"] / 2, d["y"] + d["height"] / 2]
                elif k == "vbars":
                    vals += [np.zeros(1), d["h"]]
                elif k == "hline":
                    vals.append(np.array([d["v"]]))
        v = np.concatenate([np.ravel(a) for a in vals]) if vals else np.array([0.0, 1.0])
        v = v[np.isfinite(v)]
        if axis == "x" and self.log_x or axis == "y" and self.log_y:
            v = v[v > 0]
        if not v.size:
            return (1.0, 10.0) if (self.log_x if axis == "x" else self.log_y) else (0.0, 1.0)
        return float(v.min()), float(v.max())

    def _limits(self, axis: str) -> tuple[float, float]:
        log = self.log_x if axis == "x" else self.log_y
        lo, hi = self._extent(axis)
        fixed = self.xlim if axis == "x" else self.ylim
        if log:
            a, b = math.log10(lo), math.log10(hi)
            pad = max(0.05 * (b - a), 0.05)
            lo, hi = 10 ** (a - pad), 10 ** (b + pad)
        else:
            if hi == lo:
                lo, hi = lo - (abs(lo) or 1.0) * 0.5, hi + (abs(hi) or 1.0) * 0.5
            pad = 0.05 * (hi - lo)
            lo, hi = lo - pad, hi + pad
        lo = fixed[0] if fixed[0] is not None else lo
        hi = fixed[1] if fixed[1] is not None else hi
        return lo, hi

    def _ticks(self, axis: str, lo: float, hi: float) -> tuple[np.ndarray, list[str]]:
        given = self.xticks if axis == "x" else self.yticks
        if given is not None:
            return np.asarray(given[0], float), [str(s) for s in given[1]]
        if self.log_x if axis == "x" else self.log_y:
            t = log_ticks(lo, hi)
        else:
            t = nice_ticks(lo, hi)
            if axis == "x" and self.integer_x:
                t = np.unique(np.round(t))
            t = t[(t >= lo - 1e-12 * abs(hi - lo)) & (t <= hi + 1e-12 * abs(hi - lo))]
        return t, [tick_label(v, t) for v in t]


class Figure:
    """A grid of :class:`Axes` (``nrows`` x ``ncols``; ``height_ratios`` per row), ``width_px`` x ``height_px``,
    with an optional title over all; :meth:`to_svg` writes it. Figures on one page need distinct ``id``."""

    def __init__(self, width_px: float, height_px: float, nrows: int = 1, ncols: int = 1,
                 height_ratios=None, title: str = "", font_px: float = 11.0, id: str = "chart"):
        self.width, self.height = float(width_px), float(height_px)
        self.nrows, self.ncols = nrows, ncols
        self.height_ratios = list(height_ratios) if height_ratios is not None else [1.0] * nrows
        self.title, self.font = title, font_px
        self.axes = [Axes() for _ in range(nrows * ncols)]
        self.id = id  # prefixes the clip paths' ids: unique per figure on a page

    def to_svg(self) -> str:
        f = self.font
        top = 0.0
        out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_fmt(self.width)}" height="{_fmt(self.height)}" '
               f'viewBox="0 0 {_fmt(self.width)} {_fmt(self.height)}" font-family="DejaVu Sans, Helvetica, Arial, '
               f'sans-serif" font-size="{_fmt(f)}" role="img">', f'<rect width="100%" height="100%" fill="white"/>']
        if self.title:
            lines = self.title.split("\n")
            for k, line in enumerate(lines):
                out.append(f'<text x="{_fmt(self.width / 2)}" y="{_fmt(6 + (k + 1) * 1.25 * (f + 2))}" '
                           f'text-anchor="middle" font-size="{_fmt(f + 2)}">{_esc(line)}</text>')
            top = 10 + len(lines) * 1.25 * (f + 2)
        ratios = np.asarray(self.height_ratios, float)
        rows_h = (self.height - top) * ratios / ratios.sum()
        y0 = top + np.r_[0.0, np.cumsum(rows_h)[:-1]]
        cw = self.width / self.ncols
        for i, ax in enumerate(self.axes):
            r, c = divmod(i, self.ncols)
            out.append(self._axes_svg(ax, c * cw, float(y0[r]), cw, float(rows_h[r]), f"{self.id}a{i}"))
        out.append("</svg>")
        return "\n".join(out)

    def _axes_svg(self, ax: Axes, X: float, Y: float, W: float, H: float, cid: str) -> str:
        f, tf = self.font, ax.tick_font_px
        (xlo, xhi), (ylo, yhi) = ax._limits("x"), ax._limits("y")
        xt, xl = ax._ticks("x", xlo, xhi)
        yt, yl = ax._ticks("y", ylo, yhi)
        ytw = max((text_width_px(s, tf) for s in yl), default=0.0)
        xth = max((text_width_px(s, tf) for s in xl), default=0.0) if ax.rotate_xticks else tf
        left = X + 10 + (1.4 * f if ax.ylabel else 0) + ytw + 6
        right = X + W - 12
        top = Y + 8 + (1.5 * f if ax.title else 0)
        bottom = Y + H - 8 - (1.5 * f if ax.xlabel else 0) - xth - 6
        if right - left < 20 or bottom - top < 20:
            left, right, top, bottom = X + 2, X + W - 2, Y + 2, Y + H - 2

        def tx(v):
            v = np.asarray(v, float)
            if ax.log_x:
                with np.errstate(divide="ignore", invalid="ignore"):
                    return left + (np.log10(v) - math.log10(xlo)) / (math.log10(xhi) - math.log10(xlo)) * (right - left)
            return left + (v - xlo) / (xhi - xlo) * (right - left)

        def ty(v):
            v = np.asarray(v, float)
            if ax.log_y:
                with np.errstate(divide="ignore", invalid="ignore"):
                    return bottom - (np.log10(v) - math.log10(ylo)) / (math.log10(yhi) - math.log10(ylo)) * (bottom - top)
            return bottom - (v - ylo) / (yhi - ylo) * (bottom - top)

        o = [f'<g><clipPath id="{cid}"><rect x="{_fmt(left)}" y="{_fmt(top)}" width="{_fmt(right - left)}" '
             f'height="{_fmt(bottom - top)}"/></clipPath>']
        # grid and ticks
        grid = []
        for v, s in zip(xt, xl):
            px = float(tx(v))
            if left - 0.5 <= px <= right + 0.5:
                grid.append(f"M{_fmt(px)},{_fmt(top)}V{_fmt(bottom)}")
                if ax.rotate_xticks:
                    o.append(f'<text transform="translate({_fmt(px + tf / 3)},{_fmt(bottom + 4)}) rotate(-90)" '
                             f'text-anchor="end" font-size="{_fmt(tf)}">{_esc(s)}</text>')
                else:
                    o.append(f'<text x="{_fmt(px)}" y="{_fmt(bottom + tf + 3)}" text-anchor="middle" '
                             f'font-size="{_fmt(tf)}">{_esc(s)}</text>')
        for v, s in zip(yt, yl):
            py = float(ty(v))
            if top - 0.5 <= py <= bottom + 0.5:
                grid.append(f"M{_fmt(left)},{_fmt(py)}H{_fmt(right)}")
                o.append(f'<text x="{_fmt(left - 4)}" y="{_fmt(py + tf / 3)}" text-anchor="end" '
                         f'font-size="{_fmt(tf)}">{_esc(s)}</text>')
        if grid:
            o.append(f'<path d="{"".join(grid)}" stroke="#b0b0b0" stroke-opacity="0.45" stroke-width="0.8" fill="none"/>')
        o.append(f'<g clip-path="url(#{cid})">')
        for it in ax.items:
            o.append(self._item_svg(it, tx, ty, left, right, top, bottom))
        o.append("</g>")
        o.append(f'<rect x="{_fmt(left)}" y="{_fmt(top)}" width="{_fmt(right - left)}" height="{_fmt(bottom - top)}" '
                 'fill="none" stroke="#333" stroke-width="0.8"/>')
        if ax.title:
            o.append(f'<text x="{_fmt((left + right) / 2)}" y="{_fmt(top - 6)}" text-anchor="middle" '
                     f'font-size="{_fmt(f + 1)}">{_esc(ax.title)}</text>')
        if ax.xlabel:
            o.append(f'<text x="{_fmt((left + right) / 2)}" y="{_fmt(bottom + xth + 8 + f)}" text-anchor="middle">'
                     f"{_esc(ax.xlabel)}</text>")
        if ax.ylabel:
            cy = (top + bottom) / 2
            o.append(f'<text transform="translate({_fmt(X + 8 + f)},{_fmt(cy)}) rotate(-90)" text-anchor="middle">'
                     f"{_esc(ax.ylabel)}</text>")
        if ax.legend and ax.legend_loc:
            o.append(self._legend_svg(ax, left, right, top, bottom))
        o.append("</g>")
        return "\n".join(o)

    @staticmethod
    def _dash(d):
        return {None: "", "--": ' stroke-dasharray="5,3"', ":": ' stroke-dasharray="1.5,2.5"'}.get(d, f' stroke-dasharray="{d}"')

    def _item_svg(self, it: _Item, tx, ty, left, right, top, bottom) -> str:
        d, k = it.data, it.kind
        if k == "line":
            px, py = tx(d["x"]), ty(d["y"])
            ok = np.isfinite(px) & np.isfinite(py)
            # a gap where a value is missing (or not positive on a log axis): one subpath per run
            parts, run = [], []
            for a, b, good in zip(px, py, ok):
                if good:
                    run.append(f"{a:.1f},{b:.1f}")
                elif run:
                    parts.append(run)
                    run = []
            if run:
                parts.append(run)
            path = "".join("M" + "L".join(r) for r in parts if r)
            if not path:
                return ""
            return (f'<path d="{path}" fill="none" stroke="{_esc(d["color"])}" stroke-width="{_fmt(d["width"])}" '
                    f'stroke-linejoin="round"{self._dash(d["dash"])}/>')
        if k == "markers":
            px, py = tx(d["x"]), ty(d["y"])
            ok = np.isfinite(px) & np.isfinite(py)
            px, py, s = px[ok], py[ok], d["size"]
            if not px.size:
                return ""
            if d["marker"] == "x":
                h = s / 2
                path = "".join(f"M{a - h:.1f},{b - h:.1f}l{s:.1f},{s:.1f}m0,{-s:.1f}l{-s:.1f},{s:.1f}" for a, b in zip(px, py))
                return f'<path d="{path}" stroke="{_esc(d["color"])}" stroke-width="2" fill="none"/>'
            path = "".join(f"M{a:.1f},{b:.1f}h0" for a, b in zip(px, py))
            if d.get("hollow"):  # a ring: a wide round dot with a white one inside
                return (f'<path d="{path}" stroke="{_esc(d["color"])}" stroke-width="{_fmt(s + 2)}" '
                        f'stroke-linecap="round"/><path d="{path}" stroke="white" stroke-width="{_fmt(s - 1)}" '
                        'stroke-linecap="round"/>')
            # each marker a zero-length segment with round caps: one element for thousands of points
            return f'<path d="{path}" stroke="{_esc(d["color"])}" stroke-width="{_fmt(s)}" stroke-linecap="round"/>'
        if k == "hbars":
            out = []
            for y, l, w in zip(np.broadcast_to(d["y"], d["left"].shape), d["left"], np.broadcast_to(d["width"], d["left"].shape)):
                if not (np.isfinite(l) and np.isfinite(w)):
                    continue
                x0, x1 = float(tx(l)), float(tx(l + w))
                y0, y1 = float(ty(y + d["height"] / 2)), float(ty(y - d["height"] / 2))
                out.append(f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{max(x1 - x0, 0):.1f}" height="{y1 - y0:.1f}"/>')
            return (f'<g fill="{_esc(d["color"])}" fill-opacity="{d["opacity"]:g}">' + "".join(out) + "</g>") if out else ""
        if k == "vbars":
            out = []
            for x, h, c, e in zip(d["x"], d["h"], d["colors"], d["outlines"]):
                if not np.isfinite(h):
                    continue
                x0, x1 = float(tx(x - d["width"] / 2)), float(tx(x + d["width"] / 2))
                y0, y1 = float(ty(max(h, 0.0))), float(ty(min(h, 0.0)))
                stroke = f' stroke="{_esc(e)}" stroke-width="1.2"' if e else ""
                out.append(f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{max(x1 - x0, 0.5):.1f}" height="{y1 - y0:.1f}" '
                           f'fill="{_esc(c)}"{stroke}/>')
            return "".join(out)
        if k == "xerr":
            px, py = tx(d["x"]), ty(d["y"])
            lo, hi = tx(d["x"] - d["e"]), tx(d["x"] + d["e"])
            path = "".join(f"M{a:.1f},{y:.1f}H{b:.1f}M{a:.1f},{y - 3:.1f}v6M{b:.1f},{y - 3:.1f}v6"
                           for a, b, y in zip(lo, hi, py) if np.isfinite(a) and np.isfinite(b) and np.isfinite(y))
            return f'<path d="{path}" stroke="{_esc(d["color"])}" stroke-width="1.2" fill="none"/>' if path else ""
        if k in ("hline", "vline"):
            if k == "hline":
                p = float(ty(d["v"]))
                path = f"M{left:.1f},{p:.1f}H{right:.1f}"
            else:
                p = float(tx(d["v"]))
                path = f"M{p:.1f},{top:.1f}V{bottom:.1f}"
            if not np.isfinite(p):
                return ""
            return (f'<path d="{path}" stroke="{_esc(d["color"])}" stroke-width="{_fmt(d["width"])}"'
                    f'{self._dash(d["dash"])}/>')
        if k == "vspan":
            a, b = sorted((float(tx(d["a"])), float(tx(d["b"]))))
            return (f'<rect x="{a:.1f}" y="{top:.1f}" width="{max(b - a, 0.5):.1f}" height="{bottom - top:.1f}" '
                    f'fill="{_esc(d["color"])}" fill-opacity="{d["opacity"]:g}"/>')
        if k == "text":
            return (f'<text x="{float(tx(d["x"])):.1f}" y="{float(ty(d["y"])):.1f}" font-size="{_fmt(d["size"])}" '
                    f'fill="{_esc(d["color"])}">{_esc(d["s"])}</text>')
        raise ValueError(f"unknown chart item {k!r}")

    def _legend_svg(self, ax: Axes, left, right, top, bottom) -> str:
        fs = max(self.font - 2, 8.0)
        row_h, sample = fs * 1.45, 22.0
        cols = max(1, min(ax.legend_cols, len(ax.legend)))
        col_w = [0.0] * cols
        for i, (lbl, _) in enumerate(ax.legend):
            col_w[i % cols] = max(col_w[i % cols], sample + 6 + text_width_px(lbl, fs) + 10)
        w, rows = sum(col_w) + 6, math.ceil(len(ax.legend) / cols)
        h = rows * row_h + 6
        loc = ax.legend_loc
        x0 = left + 6 if "left" in loc else right - 6 - w
        y0 = top + 6 if "upper" in loc else bottom - 6 - h
        o = [f'<g font-size="{_fmt(fs)}"><rect x="{x0:.1f}" y="{y0:.1f}" width="{w:.1f}" height="{h:.1f}" rx="3" '
             'fill="white" fill-opacity="0.85" stroke="#ccc"/>']
        for i, (lbl, st) in enumerate(ax.legend):
            r, c = divmod(i, cols)
            ex = x0 + 6 + sum(col_w[:c])
            ey = y0 + 3 + r * row_h + row_h / 2
            color = _esc(st["color"])
            if st["kind"] == "patch":
                o.append(f'<rect x="{ex:.1f}" y="{ey - 5:.1f}" width="{sample:.1f}" height="10" fill="{color}" '
                         f'fill-opacity="{max(st.get("opacity", 1.0), 0.25):g}"/>')
            if st["kind"] == "line":
                o.append(f'<path d="M{ex:.1f},{ey:.1f}h{sample:.1f}" stroke="{color}" '
                         f'stroke-width="{_fmt(st["width"])}"{self._dash(st["dash"])}/>')
            m = st.get("marker")
            if m == "x":
                o.append(f'<path d="M{ex + 8:.1f},{ey - 3:.1f}l6,6m0,-6l-6,6" stroke="{color}" stroke-width="2"/>')
            elif m == "o":
                ring = st.get("hollow")
                o.append(f'<circle cx="{ex + sample / 2:.1f}" cy="{ey:.1f}" r="3" fill="{"white" if ring else color}" '
                         f'stroke="{color}"/>')
            o.append(f'<text x="{ex + sample + 6:.1f}" y="{ey + fs / 3:.1f}">{_esc(lbl)}</text>')
        o.append("</g>")
        return "".join(o)
