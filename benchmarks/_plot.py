"""Small Pillow plotting helpers for the benchmarks (matplotlib is not a dependency).

Same look as :func:`md_classic.reference.compare.write_loss_plot`: white background, light grey
grid, black frame, lines with dots at the points, a legend (here below each panel). Log-log
panels only, which is what scaling curves need.
"""
from __future__ import annotations

import math
import os

COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189)]
GRID, FRAME, MUTED = (235, 235, 235), (0, 0, 0), (120, 120, 120)


def font(size: int = 13):
    """Pillow's default font, scalable where FreeType is available."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed bitmap font
        return ImageFont.load_default()


def log_ticks(lo: float, hi: float) -> list[float]:
    """Tick values in [lo, hi] at 1, 2, 5 x 10^k, else every integer multiple of 10^k, else (a
    range much narrower than a decade) evenly spaced round values; at least 3 where possible."""
    for mults in ((1, 2, 5), tuple(range(1, 10))):
        out = [m * 10.0 ** k for k in range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 1)
               for m in mults if lo <= m * 10.0 ** k <= hi]
        if len(out) >= 3:
            return out
    raw = (hi - lo) / 4
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return [k * step for k in range(math.ceil(lo / step), math.floor(hi / step) + 1)]


def slope(xs, ys) -> float:
    """Least-squares slope of log y against log x (the scaling exponent); nan if < 2 points."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y is not None and y > 0]
    if len(pts) < 2:
        return float("nan")
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx > 0 else float("nan")


def _text_width(draw, text, fnt) -> float:
    return draw.textlength(text, font=fnt)


def loglog_panel(draw, box, series, *, title: str = "", xlabel: str = "", ylabel: str = "",
                 xticks=None, fnt=None) -> None:
    """Draw a log-log panel into ``box`` = (x0, y0, x1, y1) of an ImageDraw.

    series: [(label, xs, ys, colour, dashed)]; points with y None or <= 0 are skipped.
    xticks: [(x, label)] to label the x axis at given values (default: 1-2-5 ticks).
    """
    fnt = fnt or font()
    X0, Y0, X1, Y1 = box
    labelled = [s for s in series if s[0]]
    left, right, top, bottom = 62, 10, 24, 44 + 16 * len(labelled)  # legend below the x label
    px0, py0, px1, py1 = X0 + left, Y0 + top, X1 - right, Y1 - bottom
    xs = [x for _, sx, sy, _, _ in series for x, y in zip(sx, sy) if x > 0 and y is not None and y > 0]
    ys = [y for _, sx, sy, _, _ in series for x, y in zip(sx, sy) if x > 0 and y is not None and y > 0]
    draw.text((X0 + left, Y0 + 4), title, fill=FRAME, font=fnt)
    if not xs:
        draw.rectangle([px0, py0, px1, py1], outline=FRAME)
        draw.text((px0 + 10, py0 + 10), "no data", fill=MUTED, font=fnt)
        return
    lx0, lx1 = math.log10(min(xs)), math.log10(max(xs))
    ly0, ly1 = math.log10(min(ys)), math.log10(max(ys))
    padx = 0.06 * (lx1 - lx0 or 1.0)
    lx0, lx1 = lx0 - padx, lx1 + padx
    if ly1 - ly0 < 0.3:  # at least half a decade tall, so flat curves look flat
        mid = 0.5 * (ly0 + ly1)
        ly0, ly1 = mid - 0.15, mid + 0.15
    pady = 0.08 * (ly1 - ly0)
    ly0, ly1 = ly0 - pady, ly1 + pady

    def X(x):
        return px0 + (math.log10(x) - lx0) / (lx1 - lx0) * (px1 - px0)

    def Y(y):
        return py1 - (math.log10(y) - ly0) / (ly1 - ly0) * (py1 - py0)

    ticks = xticks if xticks is not None else [(t, f"{t:g}") for t in log_ticks(10 ** lx0, 10 ** lx1)]
    for t, label in ticks:
        draw.line([(X(t), py0), (X(t), py1)], fill=GRID)
        draw.text((X(t) - _text_width(draw, label, fnt) / 2, py1 + 4), label, fill=FRAME, font=fnt)
    for t in log_ticks(10 ** ly0, 10 ** ly1):
        draw.line([(px0, Y(t)), (px1, Y(t))], fill=GRID)
        label = f"{t:g}"
        draw.text((px0 - 6 - _text_width(draw, label, fnt), Y(t) - 7), label, fill=FRAME, font=fnt)
    draw.rectangle([px0, py0, px1, py1], outline=FRAME)
    draw.text(((px0 + px1 - _text_width(draw, xlabel, fnt)) / 2, py1 + 20), xlabel, fill=FRAME, font=fnt)
    draw.text((X0 + 4, Y0 + 4), ylabel, fill=FRAME, font=fnt)
    for label, sx, sy, colour, dashed in series:
        pts = [(X(x), Y(y)) for x, y in zip(sx, sy) if x > 0 and y is not None and y > 0]
        for a, b in zip(pts, pts[1:]):
            if dashed:
                _dashed(draw, a, b, colour)
            else:
                draw.line([a, b], fill=colour, width=2)
        for x, y in pts:
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
    # legend below the x axis label
    if labelled:
        lx, ly = px0, py1 + 38
        for label, _, _, colour, dashed in labelled:
            a, b = (lx + 5, ly + 10), (lx + 28, ly + 10)
            _dashed(draw, a, b, colour) if dashed else draw.line([a, b], fill=colour, width=2)
            draw.text((lx + 33, ly + 3), label, fill=FRAME, font=fnt)
            ly += 16


def _dashed(draw, a, b, colour, dash: float = 6.0) -> None:
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    n = max(1, int(length / dash))
    for i in range(0, n, 2):
        t0, t1 = i / n, min(1.0, (i + 1) / n)
        draw.line([(a[0] + t0 * (b[0] - a[0]), a[1] + t0 * (b[1] - a[1])),
                   (a[0] + t1 * (b[0] - a[0]), a[1] + t1 * (b[1] - a[1]))], fill=colour, width=2)


def save_png(img, path) -> None:
    """Write ``img`` to ``path`` atomically (temporary file, then rename)."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    img.save(tmp, format="PNG")
    os.replace(tmp, path)
