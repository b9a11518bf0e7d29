"""PNG charts drawn with Pillow (no matplotlib needed): log-log lines and horizontal bars."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
W, H = 900, 560
MARGIN = {"left": 90, "right": 220, "top": 50, "bottom": 70}


def _font(size: int):
    for name in ("DejaVuSans.ttf", "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"):
        try:
            return ImageFont.truetype(name, size)
        except OSError:
            continue
    return ImageFont.load_default()


def _fmt(v: float) -> str:
    if v >= 1e5 or v < 0.01:
        return f"{v:.0e}".replace("e+0", "e").replace("e-0", "e-")
    return f"{v:g}"


def _log_ticks(lo: float, hi: float) -> list[float]:
    ticks = []
    for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1):
        for m in (1, 2, 5):
            v = m * 10.0**e
            if lo <= v <= hi:
                ticks.append(v)
    return ticks


def loglog_chart(
    path: Path, title: str, x_label: str, y_label: str, series: dict[str, tuple[Sequence[float], Sequence[float]]],
    reference_slopes: Sequence[float] = (1.0,),
) -> None:
    """Lines with markers on log-log axes; dashed reference lines of the given slopes."""
    pts = [(x, y) for xs, ys in series.values() for x, y in zip(xs, ys) if x > 0 and y > 0 and math.isfinite(y)]
    if not pts:
        return
    x_lo, x_hi = min(p[0] for p in pts) / 1.3, max(p[0] for p in pts) * 1.3
    y_lo, y_hi = min(p[1] for p in pts) / 1.6, max(p[1] for p in pts) * 1.6
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    f, fs, ft = _font(15), _font(13), _font(18)
    L, R, T, B = MARGIN["left"], W - MARGIN["right"], MARGIN["top"], H - MARGIN["bottom"]

    def px(x: float, y: float) -> tuple[float, float]:
        u = (math.log10(x) - math.log10(x_lo)) / (math.log10(x_hi) - math.log10(x_lo))
        v = (math.log10(y) - math.log10(y_lo)) / (math.log10(y_hi) - math.log10(y_lo))
        return L + u * (R - L), B - v * (B - T)

    for x in _log_ticks(x_lo, x_hi):
        u, _ = px(x, y_lo)
        d.line([(u, T), (u, B)], fill=(230, 230, 230))
        d.text((u, B + 6), _fmt(x), fill="black", font=fs, anchor="ma")
    for y in _log_ticks(y_lo, y_hi):
        _, v = px(x_lo, y)
        d.line([(L, v), (R, v)], fill=(230, 230, 230))
        d.text((L - 6, v), _fmt(y), fill="black", font=fs, anchor="rm")
    d.rectangle([L, T, R, B], outline="black")
    # reference slopes through the first point of the first series
    first = next(iter(series.values()))
    if first[0]:
        x0, y0 = first[0][0], first[1][0]
        for k, s in enumerate(reference_slopes):
            a, b = px(x_lo, y0 * (x_lo / x0) ** s), px(x_hi, y0 * (x_hi / x0) ** s)
            _dashed(d, a, b, (170, 170, 170), (L, T, R, B))
            d.text((R - 4, T + 4 + 16 * k), f"dashed: slope {s:g}", fill=(120, 120, 120), font=fs, anchor="ra")
    for k, (name, (xs, ys)) in enumerate(series.items()):
        col = PALETTE[k % len(PALETTE)]
        xy = [px(x, y) for x, y in zip(xs, ys) if x > 0 and y > 0 and math.isfinite(y)]
        if len(xy) > 1:
            d.line(xy, fill=col, width=3)
        for u, v in xy:
            d.ellipse([u - 4, v - 4, u + 4, v + 4], fill=col)
        ly = T + 10 + 24 * k
        d.line([(R + 15, ly), (R + 45, ly)], fill=col, width=3)
        d.text((R + 52, ly), name, fill="black", font=f, anchor="lm")
    d.text((W / 2, 14), title, fill="black", font=ft, anchor="ma")
    d.text(((L + R) / 2, H - 28), x_label, fill="black", font=f, anchor="ma")
    _vertical_text(img, y_label, (18, (T + B) / 2), f)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)


def _dashed(d: ImageDraw.ImageDraw, a, b, colour, box) -> None:
    L, T, R, B = box
    n = 60
    for k in range(0, n, 2):
        p = (a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n)
        q = (a[0] + (b[0] - a[0]) * (k + 1) / n, a[1] + (b[1] - a[1]) * (k + 1) / n)
        if all(L <= x <= R and T <= y <= B for x, y in (p, q)):
            d.line([p, q], fill=colour, width=1)


def _vertical_text(img: Image.Image, text: str, centre: tuple[float, float], font) -> None:
    tmp = Image.new("RGBA", (len(text) * 10 + 20, 24), (255, 255, 255, 0))
    ImageDraw.Draw(tmp).text((tmp.width / 2, 12), text, fill="black", font=font, anchor="mm")
    rot = tmp.rotate(90, expand=True)
    img.paste(rot, (int(centre[0] - rot.width / 2), int(centre[1] - rot.height / 2)), rot)


def bar_chart(path: Path, title: str, x_label: str, bars: Sequence[tuple[str, float]], highlight: str | None = None,
              log_x: bool = True) -> None:
    """Horizontal bars (one per method), smallest first is the reader's job: order is kept."""
    vals = [(n, v) for n, v in bars if v is not None and math.isfinite(v) and v > 0]
    if not vals:
        return
    h = 70 + 30 * len(vals) + 50
    img = Image.new("RGB", (W, h), "white")
    d = ImageDraw.Draw(img)
    f, fs, ft = _font(14), _font(12), _font(18)
    L, R, T = 300, W - 90, 50
    lo, hi = min(v for _, v in vals), max(v for _, v in vals)
    if log_x:
        lo_l, hi_l = math.log10(lo / 2), math.log10(hi * 1.2)

        def xpos(v):
            return L + (math.log10(v) - lo_l) / (hi_l - lo_l) * (R - L)
    else:
        def xpos(v):
            return L + v / (hi * 1.1) * (R - L)
    for k, (name, v) in enumerate(vals):
        y = T + 30 * k
        col = PALETTE[3] if name == highlight else PALETTE[0]
        d.rectangle([L, y + 4, xpos(v), y + 24], fill=col)
        d.text((L - 8, y + 14), name, fill="black", font=f, anchor="rm")
        d.text((xpos(v) + 6, y + 14), f"{v:.3g}", fill="black", font=fs, anchor="lm")
    d.line([(L, T), (L, T + 30 * len(vals))], fill="black")
    d.text((W / 2, 14), title, fill="black", font=ft, anchor="ma")
    d.text(((L + R) / 2, T + 30 * len(vals) + 16), x_label + (" (log scale)" if log_x else ""), fill="black", font=f, anchor="ma")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)
