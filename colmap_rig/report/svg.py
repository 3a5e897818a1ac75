"""The report's drawing layer: figures as SVG markup, axes with ticks, lines, bars, arrows, dots, rasters.

report.html embeds its figures inline as SVG drawn here. matplotlib drew them before: on the 400-image
Maltese block its import (0.6 s) and six figures (about 3 s) took longer than pycolmap's whole read,
bundle adjustment and write (issue 12, docs/performance.md). Each series is one ``<path>`` built by
vectorised string operations over its points; an axes' data area is a nested ``<svg>`` viewport, which
clips what it holds without an id (inline figures share the page's id namespace).

Coordinates are CSS pixels, y down, in the figure; data coordinates map into an axes' box linearly (or
log₁₀ on a log axis). Raster images (heat maps) are PNG data written by :func:`png_bytes`.
"""

from __future__ import annotations

import base64
import math
import struct
import zlib

import numpy as np

FONT = "Helvetica,Arial,sans-serif"
BLUE, ORANGE, RED, GREEN, GREY, GOLD = "#1f77b4", "#ff7f0e", "#d62728", "#2ca02c", "#808080", "#ffd700"

# colour maps sampled at 17 evenly spaced points (viridis: CC0, van der Walt & Smith; RdBu: ColorBrewer)
_MAPS = {
    "viridis": (0x440154, 0x48186a, 0x472d7b, 0x424086, 0x3b528b, 0x33638d, 0x2c728e, 0x26828e, 0x21918c,
                0x1fa088, 0x28ae80, 0x3fbc73, 0x5ec962, 0x84d44b, 0xaddc30, 0xd8e219, 0xfde725),
    "RdBu_r": (0x053061, 0x175290, 0x2a71b2, 0x3f8ec0, 0x6bacd1, 0x9bc9e0, 0xc2ddec, 0xe0ecf3, 0xf7f6f6,
               0xfbe5d8, 0xfbccb4, 0xf5aa89, 0xe48066, 0xd05548, 0xba2832, 0x930e26, 0x67001f),
}


def esc(text) -> str:
    """``text`` escaped for SVG/XML character data and attribute values."""
    return str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def colormap(name: str, t: np.ndarray) -> np.ndarray:
    """RGB uint8 (..., 3) of the colour map ``name`` at t (...) in [0, 1] (clipped; NaN → white),
    ``_COLOURS_AT_ONCE`` values at a time (a 800 × 800 matches figure took 40 MB at once)."""
    anchors = np.array([[(c >> 16) & 255, (c >> 8) & 255, c & 255] for c in _MAPS[name]], dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    out = np.empty(t.shape + (3,), dtype=np.uint8)
    flat_t, flat_out = t.reshape(-1), out.reshape(-1, 3)
    for i in range(0, flat_t.size, _COLOURS_AT_ONCE):       # a loop over chunks of values
        ti = flat_t[i:i + _COLOURS_AT_ONCE]
        pos = np.clip(np.nan_to_num(ti, nan=0.0), 0.0, 1.0) * (len(anchors) - 1)
        lo = np.minimum(pos.astype(np.int64), len(anchors) - 2)
        frac = (pos - lo)[:, None]
        rgb = anchors[lo] * (1.0 - frac) + anchors[lo + 1] * frac
        rgb[np.isnan(ti)] = 255.0
        flat_out[i:i + _COLOURS_AT_ONCE] = np.round(rgb)
    return out


_COLOURS_AT_ONCE = 1 << 15


def hex_colours(rgb: np.ndarray) -> list[str]:
    """``#rrggbb`` per row of RGB uint8 (N, 3)."""
    v = np.asarray(rgb, dtype=np.int64).reshape(-1, 3)
    return [f"#{c:06x}" for c in (v[:, 0] << 16 | v[:, 1] << 8 | v[:, 2]).tolist()]


def png_bytes(rgb: np.ndarray) -> bytes:
    """A PNG file (8-bit RGB, no interlace) of the image rgb (H, W, 3) uint8."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{rgb.shape=} but expected (H,W,3)")
    h, w = rgb.shape[:2]
    rows = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, 3 * w)], axis=1)   # filter type 0

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) + chunk(b"IEND", b""))


def image_tag(left: float, top: float, width: float, height: float, rgb: np.ndarray) -> str:
    """An ``<image>`` of the raster rgb (H, W, 3) uint8 stretched over the box, pixels kept square-edged."""
    data = base64.b64encode(png_bytes(rgb)).decode("ascii")
    return (f'<image x="{left:.1f}" y="{top:.1f}" width="{width:.1f}" height="{height:.1f}" '
            f'preserveAspectRatio="none" style="image-rendering:pixelated" href="data:image/png;base64,{data}"/>')


def _fmt(a: np.ndarray) -> np.ndarray:
    """Coordinates (N,) as strings with one decimal (CSS px)."""
    return np.char.mod("%.1f", np.round(np.asarray(a, dtype=np.float64), 1) + 0.0)


def path_data(x: np.ndarray, y: np.ndarray) -> str:
    """SVG path data of the polyline through (x, y) (N,) px, broken where a coordinate is not finite."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        return ""
    start = ok & ~np.concatenate([[False], ok[:-1]])
    cmd = np.where(start[ok], "M", "L")
    return " ".join(np.char.add(np.char.add(np.char.add(cmd, _fmt(x[ok])), ","), _fmt(y[ok])).tolist())


def segments_data(x0, y0, x1, y1) -> str:
    """SVG path data of the separate segments (x0, y0) → (x1, y1) (N,) px."""
    parts = [_fmt(v) for v in (x0, y0, x1, y1)]
    if not len(parts[0]):
        return ""
    s = np.char.add(np.char.add(np.char.add("M", parts[0]), ","), parts[1])
    s = np.char.add(np.char.add(np.char.add(np.char.add(s, "L"), parts[2]), ","), parts[3])
    return " ".join(s.tolist())


def nice_step(span: float, target: int = 5) -> float:
    """A tick step of 1, 2, 2.5 or 5 × 10ⁿ that cuts ``span`` into about ``target`` parts."""
    raw = max(span, 1e-300) / target
    e = math.floor(math.log10(raw))
    m = raw / 10.0 ** e
    return (1.0 if m < 1.5 else 2.0 if m < 2.25 else 2.5 if m < 3.5 else 5.0 if m < 7.5 else 10.0) * 10.0 ** e


def linear_ticks(lo: float, hi: float, target: int = 5) -> tuple[np.ndarray, list[str]]:
    """Tick positions within [lo, hi] and their labels (as many decimals as the step needs)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.zeros(0), []
    step = nice_step(hi - lo, target)
    first = math.ceil(lo / step - 1e-9)
    ticks = np.arange(first, math.floor(hi / step + 1e-9) + 1) * step
    e = math.floor(math.log10(step) + 1e-9)
    decimals = max(0, -e + (1 if round(step / 10.0 ** e, 6) == 2.5 else 0))
    return ticks, [f"{t:.{decimals}f}".replace("-", "−") for t in ticks + 0.0]


def log_ticks(lo: float, hi: float) -> tuple[np.ndarray, list[str]]:
    """Ticks of a log axis over [lo, hi] > 0: the decades, with 2 and 5 between them when fewer than 3."""
    if not (lo > 0 and hi > lo and math.isfinite(hi)):
        return np.zeros(0), []
    e0, e1 = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    mult = (1.0,) if e1 - e0 >= 3 else (1.0, 2.0, 5.0)
    ticks = np.array([m * 10.0 ** e for e in range(e0, e1 + 1) for m in mult])
    ticks = ticks[(ticks >= lo * (1 - 1e-9)) & (ticks <= hi * (1 + 1e-9))]
    return ticks, [_power_label(t) for t in ticks]


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _power_label(t: float) -> str:
    """A log-axis label: plain from 0.001 to 10 000, else m·10ⁿ (10ⁿ for m = 1)."""
    if 1e-3 <= t <= 1e4:
        return f"{t:g}"
    e = math.floor(math.log10(t) + 1e-9)
    m = round(t / 10.0 ** e, 6)
    power = "10" + str(e).translate(_SUPERSCRIPT)
    return power if m == 1 else f"{m:g}·{power}"


class Figure:
    """An SVG figure of ``width`` × ``height`` px; axes, text and legends are added, :meth:`svg` returns it."""

    font_size = 12.0               # px; tick labels 2 px smaller, axis labels 1 px

    def __init__(self, width: float, height: float):
        self.width, self.height = float(width), float(height)
        self.items: list = []          # markup strings and Axes (rendered by str)

    def axes(self, left: float, top: float, width: float, height: float, xlim, ylim, **kw) -> "Axes":
        """An axes whose box is (left, top, width, height) px; keywords as :class:`Axes`."""
        return Axes(self, left, top, width, height, xlim, ylim, **kw)

    def text(self, x: float, y: float, s: str, *, size: float | None = None, anchor: str = "middle",
             colour: str = "#000", rotate: float = 0.0) -> None:
        """``s`` at (x, y) px (baseline), ``anchor`` start/middle/end, rotated by ``rotate`` degrees about (x, y)."""
        transform = f' transform="rotate({rotate:g} {x:.1f} {y:.1f})"' if rotate else ""
        self.items.append(f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size or self.font_size:g}" '
                          f'text-anchor="{anchor}" fill="{colour}"{transform}>{esc(s)}</text>')

    def legend(self, x: float, y: float, entries: list[tuple[str, str, str]], *, anchor: str = "start",
               columns: int = 1, size: float | None = None) -> None:
        """A legend box whose top-left (``anchor`` start) or top-right (end) corner is at (x, y) px; entries
        (label, kind, colour) with kind "line", "dash", "box", "dot" or "ring" (a hollow circle)."""
        size = size or self.font_size - 1
        rows = math.ceil(len(entries) / columns)
        col_w = 34 + 0.56 * size * max((len(e[0]) for e in entries), default=0)
        w, h = col_w * min(columns, len(entries)) + 8, rows * (size + 6) + 6
        x0 = x - w if anchor == "end" else x - w / 2 if anchor == "middle" else x
        parts = [f'<rect x="{x0:.1f}" y="{y:.1f}" width="{w:.1f}" height="{h:.1f}" fill="#fff" '
                 f'fill-opacity="0.85" stroke="#ccc"/>']
        for k, (label, kind, colour) in enumerate(entries):
            cx, cy = x0 + 6 + (k % columns) * col_w, y + 4 + (k // columns) * (size + 6) + size / 2 + 1
            if kind in ("line", "dash"):
                dash = ' stroke-dasharray="5,3"' if kind == "dash" else ""
                parts.append(f'<path d="M{cx:.1f},{cy:.1f}h22" stroke="{colour}" stroke-width="1.6"{dash}/>')
            elif kind in ("dot", "ring"):
                fill = f'fill="{colour}"' if kind == "dot" else f'fill="none" stroke="{colour}"'
                parts.append(f'<circle cx="{cx + 11:.1f}" cy="{cy:.1f}" r="3.5" {fill}/>')
            else:
                parts.append(f'<rect x="{cx + 4:.1f}" y="{cy - 5:.1f}" width="14" height="10" fill="{colour}" '
                             f'fill-opacity="0.45" stroke="{colour}"/>')
            parts.append(f'<text x="{cx + 28:.1f}" y="{cy + size * 0.35:.1f}" font-size="{size:g}">{esc(label)}</text>')
        self.items.append("".join(parts))

    def colourbar(self, left: float, top: float, height: float, cmap: str, lo: float, hi: float, label: str,
                  *, log: bool = False, width: float = 14.0) -> None:
        """A vertical colour bar of ``cmap`` over [lo, hi] (log₁₀ scale when ``log``) with ticks and a label."""
        steps = np.linspace(1.0, 0.0, 128)[:, None]
        bar = np.repeat(colormap(cmap, steps), 2, axis=1)
        self.items.append(image_tag(left, top, width, height, bar))
        self.items.append(f'<rect x="{left:.1f}" y="{top:.1f}" width="{width:.1f}" height="{height:.1f}" '
                          f'fill="none" stroke="#000" stroke-width="0.8"/>')
        if log:
            ticks, labels = log_ticks(lo, hi)
            frac = (np.log10(ticks) - math.log10(lo)) / max(math.log10(hi) - math.log10(lo), 1e-12)
        else:
            ticks, labels = linear_ticks(lo, hi)
            frac = (ticks - lo) / max(hi - lo, 1e-300)
        ys = top + height * (1.0 - frac)
        self.items.append(f'<path d="{segments_data(np.full(len(ys), left + width), ys, np.full(len(ys), left + width + 4), ys)}" '
                          'stroke="#000" stroke-width="0.8"/>')
        for yv, text in zip(ys, labels):
            self.text(left + width + 6, yv + 4, text, size=self.font_size - 2, anchor="start")
        self.text(left + width + 52, top + height / 2, label, size=self.font_size - 1, rotate=-90)

    def empty(self, left: float, top: float, width: float, height: float, text: str = "no observations") -> None:
        """An empty frame saying why it is empty."""
        self.items.append(f'<rect x="{left:.1f}" y="{top:.1f}" width="{width:.1f}" height="{height:.1f}" '
                          'fill="none" stroke="#999"/>')
        self.text(left + width / 2, top + height / 2, text, colour="#666")

    def svg(self) -> str:
        """The figure's SVG markup (an ``<svg>`` element that scales to its container's width)."""
        return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {self.width:.0f} {self.height:.0f}" '
                f'width="{self.width:.0f}" height="{self.height:.0f}" font-family="{FONT}" '
                f'font-size="{self.font_size:g}" role="img">' + "".join(map(str, self.items)) + "</svg>")


class Axes:
    """A plot box at (left, top, width, height) px of ``fig`` showing ``xlim`` × ``ylim`` (data units).

    ``ylog``: log₁₀ y axis; ``y_down``: y grows downwards (image coordinates); ``equal``: one data unit
    is as long in x as in y — the box shrinks about its centre to keep the limits.
    """

    def __init__(self, fig: Figure, left: float, top: float, width: float, height: float, xlim, ylim, *,
                 ylog: bool = False, y_down: bool = False, equal: bool = False):
        self.fig, self.ylog, self.y_down = fig, ylog, y_down
        self.xlim = (float(xlim[0]), float(xlim[1]) if xlim[1] > xlim[0] else float(xlim[0]) + 1.0)
        lo, hi = float(ylim[0]), float(ylim[1])
        if ylog:
            lo, hi = max(lo, 1e-300), max(hi, lo * 10.0) if hi <= lo else hi
        self.ylim = (lo, hi if hi > lo else lo + 1.0)
        if equal:
            dx, dy = self.xlim[1] - self.xlim[0], self.ylim[1] - self.ylim[0]
            scale = min(width / dx, height / dy)
            left, top = left + (width - dx * scale) / 2, top + (height - dy * scale) / 2
            width, height = dx * scale, dy * scale
        self.left, self.top, self.width, self.height = left, top, width, height
        self.items: list[str] = []
        self.decor: list[str] = []
        fig.items.append(self)     # rendered by str() when the figure is written
        self._frame()

    # ---- coordinates
    def px(self, x) -> np.ndarray:
        """Data x → px within the axes' box (N,)."""
        x0, x1 = self.xlim
        return (np.asarray(x, dtype=np.float64) - x0) / (x1 - x0) * self.width

    def py(self, y) -> np.ndarray:
        """Data y → px within the axes' box (N,)."""
        y = np.asarray(y, dtype=np.float64)
        y0, y1 = self.ylim
        if self.ylog:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (np.log10(y) - math.log10(y0)) / (math.log10(y1) - math.log10(y0))
        else:
            t = (y - y0) / (y1 - y0)
        return t * self.height if self.y_down else (1.0 - t) * self.height

    # ---- data (clipped to the box)
    def line(self, x, y, colour: str = BLUE, *, width: float = 1.5, dash: str | None = None) -> None:
        """A polyline through (x, y) (N,), broken at non-finite values."""
        d = path_data(self.px(x), self.py(y))
        if d:
            extra = f' stroke-dasharray="{dash}"' if dash else ""
            self.items.append(f'<path d="{d}" fill="none" stroke="{colour}" stroke-width="{width:g}" '
                              f'stroke-linejoin="round"{extra}/>')

    def step(self, edges, counts, colour: str = BLUE, *, width: float = 1.5) -> None:
        """A histogram outline: ``counts`` (B,) over ``edges`` (B+1,), from zero to zero."""
        edges, counts = np.asarray(edges, np.float64), np.asarray(counts, np.float64)
        x = np.concatenate([[edges[0]], np.repeat(edges, 2)[1:-1], [edges[-1]]])
        y = np.concatenate([[0.0], np.repeat(counts, 2), [0.0]])
        self.line(x, y, colour, width=width)

    def bars(self, x, height, width: float = 0.8, colour: str = BLUE) -> None:
        """Vertical bars centred at x (N,) of ``height`` (N,) data units from zero, ``width`` in x units."""
        x, h = np.asarray(x, np.float64), np.asarray(height, np.float64)
        if not len(x):
            return
        xl, xr = self.px(x - width / 2), self.px(x + width / 2)
        y0, y1 = self.py(np.zeros_like(h)), self.py(h)
        top, bottom = np.minimum(y0, y1), np.maximum(y0, y1)
        d = " ".join(np.char.add(np.char.add(np.char.add(np.char.add(np.char.add(np.char.add(
            np.char.add("M", _fmt(xl)), ","), _fmt(bottom)), "V"), _fmt(top)), "H"), np.char.add(
            np.char.add(_fmt(xr), "V"), np.char.add(_fmt(bottom), "Z"))).tolist())
        self.items.append(f'<path d="{d}" fill="{colour}"/>')

    def dots(self, x, y, colour: str = GREY, *, size: float = 2.0) -> None:
        """Round dots of ``size`` px diameter at (x, y) (N,)."""
        px, py = self.px(x), self.py(y)
        ok = np.isfinite(px) & np.isfinite(py)
        if ok.any():
            d = " ".join(np.char.add(np.char.add(np.char.add(np.char.add("M", _fmt(px[ok])), ","), _fmt(py[ok])),
                                     "h0").tolist())
            self.items.append(f'<path d="{d}" stroke="{colour}" stroke-width="{size:g}" stroke-linecap="round"/>')

    def arrows(self, x, y, dx, dy, colour: str = RED, *, width: float = 1.2, outline: str | None = None) -> None:
        """Arrows from (x, y) to (x + dx, y + dy) (N,) in data units, heads scaled to the shaft (≤ 6 px);
        ``outline``: a wider stroke of that colour beneath (white arrows on colour)."""
        x0, y0 = self.px(x), self.py(y)
        x1, y1 = self.px(np.asarray(x, np.float64) + dx), self.py(np.asarray(y, np.float64) + dy)
        ok = np.isfinite(x0) & np.isfinite(y0) & np.isfinite(x1) & np.isfinite(y1)
        x0, y0, x1, y1 = x0[ok], y0[ok], x1[ok], y1[ok]
        length = np.hypot(x1 - x0, y1 - y0)
        head = np.minimum(0.35 * length, 6.0)
        ang = np.arctan2(y1 - y0, x1 - x0)
        hx = [x1 - head * np.cos(ang + s) for s in (0.45, -0.45)]
        hy = [y1 - head * np.sin(ang + s) for s in (0.45, -0.45)]
        d = " ".join([segments_data(x0, y0, x1, y1), segments_data(hx[0], hy[0], x1, y1),
                      segments_data(hx[1], hy[1], x1, y1)]).strip()
        if not d:
            return
        if outline:
            self.items.append(f'<path d="{d}" stroke="{outline}" stroke-width="{width + 1.6:g}" stroke-linecap="round"/>')
        self.items.append(f'<path d="{d}" stroke="{colour}" stroke-width="{width:g}" stroke-linecap="round"/>')

    def fill_between(self, x, lo, hi, colour: str = BLUE, *, opacity: float = 0.25) -> None:
        """The band between lo and hi (N,) over x (N,), finite runs only."""
        x, lo, hi = (np.asarray(a, np.float64) for a in (x, lo, hi))
        ok = np.isfinite(x) & np.isfinite(lo) & np.isfinite(hi)
        runs = np.split(np.arange(len(x)), np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1)
        for run in runs:
            if len(run) > 1 and ok[run[0]]:
                px = np.concatenate([self.px(x[run]), self.px(x[run])[::-1]])
                py = np.concatenate([self.py(hi[run]), self.py(lo[run])[::-1]])
                self.items.append(f'<path d="{path_data(px, py)} Z" fill="{colour}" fill-opacity="{opacity:g}"/>')

    def hline(self, y: float, colour: str = "#b3b3b3", *, width: float = 0.8, dash: str | None = None) -> None:
        """A horizontal line across the box at data y."""
        self.line(self.xlim, [y, y], colour, width=width, dash=dash)

    def vline(self, x: float, colour: str = "#b3b3b3", *, width: float = 0.8, dash: str | None = None) -> None:
        """A vertical line across the box at data x."""
        self.line([x, x], self.ylim, colour, width=width, dash=dash)

    def raster(self, rgb: np.ndarray, extent) -> None:
        """The image rgb (H, W, 3) uint8 over the data box (x0, x1, y0, y1), row 0 at y0."""
        x0, x1, y0, y1 = (float(v) for v in extent)
        px, py = self.px([x0, x1]), self.py([y0, y1])
        flip = py[0] > py[1]                     # row 0 drawn at the bottom: flip rows
        self.items.append(image_tag(px.min(), py.min(), abs(px[1] - px[0]), abs(py[1] - py[0]),
                                    rgb[::-1] if flip else rgb))

    def markers(self, x, y, fills: list[str], *, shape: str = "o", size: float = 9.0) -> None:
        """One marker per point (N,): a circle ("o") or triangle ("^") of ``size`` px, filled per point
        (``fills``: colours or "none")."""
        px, py = self.px(x), self.py(y)
        r = size / 2
        for cx, cy, fill in zip(px.tolist(), py.tolist(), fills):
            if not (math.isfinite(cx) and math.isfinite(cy)):
                continue
            if shape == "^":
                self.items.append(f'<path d="M{cx:.1f},{cy - r:.1f}L{cx + r:.1f},{cy + 0.75 * r:.1f}'
                                  f'L{cx - r:.1f},{cy + 0.75 * r:.1f}Z" fill="{fill}" stroke="#000"/>')
            else:
                self.items.append(f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="{r:.1f}" fill="{fill}" stroke="#000"/>')

    def rect(self, x0: float, y0: float, x1: float, y1: float, *, colour: str = GOLD, width: float = 2.2) -> None:
        """An unfilled rectangle between the data corners (x0, y0) and (x1, y1)."""
        px, py = self.px([x0, x1]), self.py([y0, y1])
        self.items.append(f'<rect x="{px.min():.1f}" y="{py.min():.1f}" width="{abs(px[1] - px[0]):.1f}" '
                          f'height="{abs(py[1] - py[0]):.1f}" fill="none" stroke="{colour}" stroke-width="{width:g}"/>')

    def text(self, x: float, y: float, s: str, *, size: float | None = None, anchor: str = "middle",
             colour: str = "#000", dx: float = 0.0, dy: float = 0.0) -> None:
        """``s`` at the data point (x, y) (vertically centred), shifted by (dx, dy) px."""
        px, py = float(self.px(x)), float(self.py(y))
        if math.isfinite(px) and math.isfinite(py):
            size = size or self.fig.font_size - 2
            self.items.append(f'<text x="{px + dx:.1f}" y="{py + dy + 0.35 * size:.1f}" font-size="{size:g}" '
                              f'text-anchor="{anchor}" fill="{colour}">{esc(s)}</text>')

    # ---- decoration (outside the clip)
    def _frame(self) -> None:
        self.decor.append(f'<rect x="{self.left:.1f}" y="{self.top:.1f}" width="{self.width:.1f}" '
                          f'height="{self.height:.1f}" fill="none" stroke="#000" stroke-width="0.8"/>')

    def _strokes(self, x0, y0, x1, y1, *, opacity: float | None = None) -> None:
        """Thin black segments (x0, y0) → (x1, y1) in figure px (arrays or scalars, broadcast)."""
        x0, y0, x1, y1 = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (x0, y0, x1, y1)))
        extra = f' stroke-opacity="{opacity:g}"' if opacity else ""
        self.decor.append(f'<path d="{segments_data(x0, y0, x1, y1)}" stroke="#000"{extra} stroke-width="0.8"/>')

    def xticks(self, ticks=None, labels: list[str] | None = None, *, rotate: float = 0.0, size: float | None = None,
               grid: bool = False) -> None:
        """Ticks on the x axis: automatic (None) or at ``ticks`` with ``labels``; ``rotate`` 45 slants them."""
        if ticks is None:
            ticks, labels = linear_ticks(*self.xlim)
        xs = self.left + self.px(ticks)
        inside = (xs >= self.left - 0.5) & (xs <= self.left + self.width + 0.5)
        xs, labels = xs[inside], [lb for lb, k in zip(labels or [], inside) if k]
        bottom = self.top + self.height
        self._strokes(xs, bottom, xs, bottom + 4)
        if grid:
            self._strokes(xs, self.top, xs, bottom, opacity=0.15)
        size = size or self.fig.font_size - 2
        for xv, text in zip(xs, labels):
            if rotate:
                self.fig.text(xv + 3, bottom + 12, text, size=size, anchor="end", rotate=-rotate)
            else:
                self.fig.text(xv, bottom + 6 + size, text, size=size)

    def yticks(self, ticks=None, labels: list[str] | None = None, *, size: float | None = None,
               grid: bool = False) -> None:
        """Ticks on the y axis: automatic (None: linear or decades) or at ``ticks`` with ``labels``."""
        if ticks is None:
            lo, hi = self.ylim
            ticks, labels = log_ticks(lo, hi) if self.ylog else linear_ticks(lo, hi)
        ys = self.top + self.py(ticks)
        inside = (ys >= self.top - 0.5) & (ys <= self.top + self.height + 0.5)
        ys, labels = ys[inside], [lb for lb, k in zip(labels or [], inside) if k]
        self._strokes(self.left - 4, ys, self.left, ys)
        if grid:
            self._strokes(self.left, ys, self.left + self.width, ys, opacity=0.15)
        size = size or self.fig.font_size - 2
        for yv, text in zip(ys, labels):
            self.fig.text(self.left - 6, yv + 0.35 * size, text, size=size, anchor="end")

    def labels(self, xlabel: str | None = None, ylabel: str | None = None, title: str | None = None, *,
               xlabel_offset: float = 34.0, ylabel_offset: float = 48.0) -> None:
        """Axis labels and a title above the box."""
        f = self.fig
        if xlabel:
            f.text(self.left + self.width / 2, self.top + self.height + xlabel_offset, xlabel, size=f.font_size - 1)
        if ylabel:
            f.text(self.left - ylabel_offset, self.top + self.height / 2, ylabel, size=f.font_size - 1, rotate=-90)
        if title:
            f.text(self.left + self.width / 2, self.top - 8, title)

    def __str__(self) -> str:
        return (f'<svg x="{self.left:.1f}" y="{self.top:.1f}" width="{self.width:.1f}" height="{self.height:.1f}" '
                f'overflow="hidden">' + "".join(self.items) + "</svg>" + "".join(self.decor))
