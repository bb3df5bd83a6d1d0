"""Hand-made inline SVG charts (no JavaScript, no external files): readable offline and printable.

Every function returns one ``<svg>`` element as a string; all text is XML-escaped. Colours per quality
come from :func:`quality_colours` so every chart and table of a report agrees.

Why not matplotlib's SVG backend (a dependency already): each chart carries what a farm manager reads
on the page, and matplotlib emits none of it: a ``<title>`` tooltip on every bar segment, trend point
and strip bin ("row-03: red 12", tested in ``tests/report/test_render.py``) and an accessible title
(``role='img'``). Text stays text in the page's font (matplotlib draws it as paths unless
``svg.fonttype = "none"``). They are also small and fast: a
20-row stacked bar chart is 9.0 KB built in 0.2 ms, its matplotlib equivalent (``svg.fonttype =
"none"``) 30.6 KB in 0.57 s after a 1.4 s import (``benchmarks/bench_charts.py`` on the shared 2-core
machine under load), and a report draws two charts per row.
"""

from __future__ import annotations

import datetime as dt
import math
from html import escape
from typing import Sequence

from pepperq.types import quality_colours

__all__ = [
    "bar_chart",
    "nice_ticks",
    "quality_colours",
    "stacked_bars",
    "strip_chart",
    "trend_chart",
]

_FONT = "font-family='DejaVu Sans, Arial, sans-serif'"
_GRID = "#d9d9d9"
_TEXT = "#222222"
_NOT_COUNTED = "#9e9e9e"


def _e(text: object) -> str:
    return escape(str(text), quote=True)


def nice_ticks(vmax: float, target: int = 5) -> list[float]:
    """Round tick values 0..>=vmax (1, 2, 5 x 10^n steps)."""
    if not vmax > 0 or not math.isfinite(vmax):
        return [0.0, 1.0]
    raw = vmax / max(target, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    n = math.ceil(vmax / step - 1e-9)
    return [round(i * step, 10) for i in range(n + 1)]


def _fmt_tick(v: float) -> str:
    return f"{v:,.0f}" if abs(v - round(v)) < 1e-9 else f"{v:,.1f}"


def _svg_open(width: int, height: int, title: str) -> str:
    return (
        f"<svg xmlns='http://www.w3.org/2000/svg' role='img' width='{width}' height='{height}' "
        f"viewBox='0 0 {width} {height}' {_FONT} font-size='12'><title>{_e(title)}</title>"
    )


def _legend(x: float, y: float, names: Sequence[str], colours: Sequence[str]) -> str:
    parts = []
    for name, colour in zip(names, colours):
        parts.append(
            f"<rect x='{x:.1f}' y='{y - 9:.1f}' width='12' height='12' fill='{colour}'/>"
            f"<text x='{x + 16:.1f}' y='{y + 1:.1f}' fill='{_TEXT}'>{_e(name)}</text>"
        )
        x += 24 + 7.2 * len(name)
    return "".join(parts)


def stacked_bars(
    labels: Sequence[str],
    values: Sequence[Sequence[float]],
    series: Sequence[str],
    colours: Sequence[str],
    title: str,
    unit: str = "fruit",
    width: int = 720,
) -> str:
    """Horizontal stacked bars, one per label (given order), segments per series.

    Args:
        labels: bar labels (e.g. row names), drawn top to bottom.
        values: per label, one value per series.
        series: series names (legend).
        colours: one colour per series.
        title: accessible title.
        unit: axis unit.
    """
    bar_h, gap, left, right, top = 22, 8, 110, 70, 34
    n = len(labels)
    height = top + max(n, 1) * (bar_h + gap) + 44
    totals = [sum(v) for v in values]
    ticks = nice_ticks(max(totals, default=0.0))
    scale = (width - left - right) / ticks[-1]
    parts = [_svg_open(width, height, title), _legend(left, 16, series, colours)]
    y_axis = top + n * (bar_h + gap)
    for t in ticks:
        x = left + t * scale
        parts.append(f"<line x1='{x:.1f}' y1='{top - 4}' x2='{x:.1f}' y2='{y_axis}' stroke='{_GRID}'/>")
        parts.append(f"<text x='{x:.1f}' y='{y_axis + 16}' text-anchor='middle' fill='{_TEXT}'>{_fmt_tick(t)}</text>")
    parts.append(
        f"<text x='{width - right}' y='{y_axis + 32}' text-anchor='end' fill='{_TEXT}'>{_e(unit)}</text>"
    )
    if n == 0:
        parts.append(f"<text x='{left}' y='{top + 16}' fill='{_TEXT}'>No fruit counted.</text>")
    for i, (label, vals) in enumerate(zip(labels, values)):
        y = top + i * (bar_h + gap)
        parts.append(
            f"<text x='{left - 8}' y='{y + bar_h / 2 + 4:.1f}' text-anchor='end' fill='{_TEXT}'>{_e(label)}</text>"
        )
        x = float(left)
        for name, v, colour in zip(series, vals, colours):
            w = v * scale
            if w > 0:
                parts.append(
                    f"<rect x='{x:.1f}' y='{y}' width='{w:.1f}' height='{bar_h}' fill='{colour}'>"
                    f"<title>{_e(label)}: {_e(name)} {_fmt_tick(v)}</title></rect>"
                )
            x += w
        parts.append(
            f"<text x='{x + 6:.1f}' y='{y + bar_h / 2 + 4:.1f}' fill='{_TEXT}'>{_fmt_tick(sum(vals))}</text>"
        )
    parts.append("</svg>")
    return "".join(parts)


def bar_chart(
    labels: Sequence[str],
    values: Sequence[float],
    colour: str,
    title: str,
    y_label: str,
    band: Sequence[tuple[float, float] | None] | None = None,
    width: int = 720,
    height: int = 240,
) -> str:
    """Vertical bars with value labels and an optional error whisker per bar (``band``: (low, high))."""
    left, right, top, bottom = 56, 16, 22, 40
    n = max(len(values), 1)
    vmax = max([v for v in values] + [b[1] for b in (band or []) if b] + [0.0])
    ticks = nice_ticks(vmax)
    plot_h = height - top - bottom
    scale = plot_h / ticks[-1]
    slot = (width - left - right) / n
    parts = [_svg_open(width, height, title)]
    for t in ticks:
        y = top + plot_h - t * scale
        parts.append(f"<line x1='{left}' y1='{y:.1f}' x2='{width - right}' y2='{y:.1f}' stroke='{_GRID}'/>")
        parts.append(f"<text x='{left - 6}' y='{y + 4:.1f}' text-anchor='end' fill='{_TEXT}'>{_fmt_tick(t)}</text>")
    parts.append(
        f"<text x='14' y='{top + plot_h / 2:.1f}' fill='{_TEXT}' text-anchor='middle' "
        f"transform='rotate(-90 14 {top + plot_h / 2:.1f})'>{_e(y_label)}</text>"
    )
    for i, (label, v) in enumerate(zip(labels, values)):
        x = left + i * slot + slot * 0.15
        w = slot * 0.7
        h = v * scale
        parts.append(
            f"<rect x='{x:.1f}' y='{top + plot_h - h:.1f}' width='{w:.1f}' height='{h:.1f}' fill='{colour}'>"
            f"<title>{_e(label)}: {v:,.0f}</title></rect>"
        )
        b = band[i] if band else None
        if b:
            cx = x + w / 2
            y_lo, y_hi = top + plot_h - b[0] * scale, top + plot_h - b[1] * scale
            parts.append(
                f"<path d='M{cx:.1f} {y_lo:.1f}V{y_hi:.1f}M{cx - 5:.1f} {y_lo:.1f}h10M{cx - 5:.1f} {y_hi:.1f}h10' "
                f"stroke='{_TEXT}' fill='none'/>"
            )
        label_y = top + plot_h - max(h, b[1] * scale if b else 0.0) - 4  # above the whisker, never on it
        parts.append(
            f"<text x='{x + w / 2:.1f}' y='{label_y:.1f}' text-anchor='middle' fill='{_TEXT}' "
            f"font-size='11'>{v:,.0f}</text>"
        )
        parts.append(
            f"<text x='{x + w / 2:.1f}' y='{height - bottom + 16}' text-anchor='middle' fill='{_TEXT}'>{_e(label)}</text>"
        )
    parts.append("</svg>")
    return "".join(parts)


def trend_chart(
    dates: Sequence[dt.date],
    series_values: Sequence[Sequence[float]],
    series: Sequence[str],
    colours: Sequence[str],
    title: str,
    total_band_pct: float | None = None,
    highlight: dt.date | None = None,
    partial: Sequence[dt.date] = (),
    width: int = 720,
    height: int = 260,
) -> str:
    """Counts per night: one line per series plus the total, over calendar dates.

    Args:
        dates: nights, ascending.
        series_values: per date, one value per series.
        series: series names.
        colours: series colours.
        title: accessible title.
        total_band_pct: if given, a shaded band of +- this percent around the total line.
        highlight: a date to mark (tonight).
        partial: nights when some sub-regions were not counted: drawn as hollow points, labelled "partial".
    """
    left, right, top, bottom = 56, 36, 28, 40
    plot_w, plot_h = width - left - right, height - top - bottom
    parts = [_svg_open(width, height, title)]
    names = list(series) + ["all fruit"]
    partial = set(partial or ())
    parts.append(_legend(left, 14, names, list(colours) + [_TEXT]))
    if not dates:
        parts.append(f"<text x='{left}' y='{top + 30}' fill='{_TEXT}'>No nights counted yet.</text></svg>")
        return "".join(parts)
    totals = [sum(v) for v in series_values]
    band_hi = [t * (1 + (total_band_pct or 0) / 100) for t in totals]
    ticks = nice_ticks(max(band_hi + [0.0]))
    y_scale = plot_h / ticks[-1]
    d0, d1 = dates[0], dates[-1]
    span = max((d1 - d0).days, 1)

    def xy(day: dt.date, v: float) -> tuple[float, float]:
        x = left + ((day - d0).days / span) * plot_w if len(dates) > 1 else left + plot_w / 2
        return x, top + plot_h - v * y_scale

    for t in ticks:
        y = top + plot_h - t * y_scale
        parts.append(f"<line x1='{left}' y1='{y:.1f}' x2='{width - right}' y2='{y:.1f}' stroke='{_GRID}'/>")
        parts.append(f"<text x='{left - 6}' y='{y + 4:.1f}' text-anchor='end' fill='{_TEXT}'>{_fmt_tick(t)}</text>")
    label_every = max(1, math.ceil(len(dates) / 8))
    for i, day in enumerate(dates):
        x, _ = xy(day, 0)
        if i % label_every == 0 or i == len(dates) - 1:
            parts.append(
                f"<text x='{x:.1f}' y='{height - bottom + 16}' text-anchor='middle' fill='{_TEXT}'>"
                f"{_e(day.strftime('%-d %b'))}</text>"
            )
        if day in partial:
            parts.append(
                f"<text x='{x:.1f}' y='{height - bottom + 30}' text-anchor='middle' fill='#8a4b00' "
                f"font-size='11'>partial</text>"
            )
    if highlight is not None and d0 <= highlight <= d1:
        x, _ = xy(highlight, 0)
        parts.append(
            f"<line x1='{x:.1f}' y1='{top}' x2='{x:.1f}' y2='{top + plot_h}' stroke='#555' stroke-dasharray='3 3'/>"
        )
    if total_band_pct is not None:
        upper = [xy(d, t * (1 + total_band_pct / 100)) for d, t in zip(dates, totals)]
        lower = [xy(d, max(0.0, t * (1 - total_band_pct / 100))) for d, t in zip(dates, totals)]
        if len(dates) == 1:
            (x, y_hi), (_, y_lo) = upper[0], lower[0]
            parts.append(f"<rect x='{x - 8:.1f}' y='{y_hi:.1f}' width='16' height='{y_lo - y_hi:.1f}' fill='#000' "
                         "fill-opacity='0.12'/>")
        else:
            pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in upper + lower[::-1])
            parts.append(f"<polygon points='{pts}' fill='#000' fill-opacity='0.12'/>")
    lines = [[v[j] for v in series_values] for j in range(len(series))] + [totals]
    for vals, colour, name in zip(lines, list(colours) + [_TEXT], names):
        pts = [xy(d, v) for d, v in zip(dates, vals)]
        if len(pts) > 1:
            parts.append(
                f"<polyline points='{' '.join(f'{x:.1f},{y:.1f}' for x, y in pts)}' fill='none' "
                f"stroke='{colour}' stroke-width='{3 if name == 'all fruit' else 2}'/>"
            )
        for (x, y), d, v in zip(pts, dates, vals):
            fill = "#ffffff" if d in partial else colour
            parts.append(
                f"<circle cx='{x:.1f}' cy='{y:.1f}' r='3.5' fill='{fill}' stroke='{colour}' stroke-width='1.5'>"
                f"<title>{_e(d.isoformat())} {_e(name)}: {_fmt_tick(v)}</title></circle>"
            )
    parts.append("</svg>")
    return "".join(parts)


def strip_chart(
    row_length_m: float,
    lanes: Sequence[str],
    lane_colours: Sequence[str],
    points: Sequence[tuple[float, int]],
    not_counted: Sequence[tuple[float, float, str]],
    title: str,
    bin_m: float | None = None,
    counted_lanes: Sequence[int] = (0,),
    counted_label: str | None = None,
    width: int = 900,
) -> str:
    """Where the fruit are along a row: one lane of dots per quality plus a per-metre count bar.

    Args:
        row_length_m: x axis length, metres.
        lanes: lane names top to bottom (e.g. ripest first).
        lane_colours: colour per lane.
        points: (position_m, lane index) per fruit.
        not_counted: (start_m, end_m, label) stretches with no counts tonight, shaded.
        title: accessible title.
        bin_m: width of the count-per-stretch bars under the lanes, metres (counts the first lane);
            default: a round length giving about 25 bars along the row.
        counted_lanes: lanes whose fruit the bars count (default: the first, e.g. the harvest-ready class).
        counted_label: what the bars count, for their label (default: the first lane's name).
    """
    left, right, top = 110, 20, 10
    lane_h, hist_h = 26, 60
    plot_w = width - left - right
    n_lanes = len(lanes)
    height = top + n_lanes * lane_h + 12 + hist_h + 40
    length = max(float(row_length_m), max((p for p, _ in points), default=0.0), 1e-6)
    x_of = lambda m: left + (m / length) * plot_w  # noqa: E731
    if bin_m is None:
        bin_m = next((b for b in (0.05, 0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 50.0)
                      if b >= length / 25), 100.0)
    parts = [_svg_open(width, height, title)]
    y_hist_top = top + n_lanes * lane_h + 12
    for start, end, label in not_counted:
        x0, x1 = x_of(max(start, 0.0)), x_of(min(end, length))
        parts.append(
            f"<rect x='{x0:.1f}' y='{top}' width='{max(x1 - x0, 1):.1f}' height='{y_hist_top + hist_h - top}' "
            f"fill='{_NOT_COUNTED}' fill-opacity='0.35'><title>{_e(label)}</title></rect>"
            f"<text x='{(x0 + x1) / 2:.1f}' y='{y_hist_top + hist_h - 6:.1f}' text-anchor='middle' "
            f"fill='{_TEXT}' font-size='11'>{_e(label)}</text>"
        )
    for i, (name, colour) in enumerate(zip(lanes, lane_colours)):
        y = top + i * lane_h
        parts.append(
            f"<line x1='{left}' y1='{y + lane_h / 2}' x2='{left + plot_w}' y2='{y + lane_h / 2}' stroke='{_GRID}'/>"
            f"<text x='{left - 8}' y='{y + lane_h / 2 + 4}' text-anchor='end' fill='{_TEXT}'>{_e(name)}</text>"
        )
    for pos, lane in points:
        if 0 <= lane < n_lanes:
            y = top + lane * lane_h + lane_h / 2
            parts.append(
                f"<circle cx='{x_of(pos):.1f}' cy='{y:.1f}' r='4' fill='{lane_colours[lane]}' fill-opacity='0.8'/>"
            )
    # Per-stretch count of the first lane (the harvest-ready fruit), so a picker sees where to go.
    n_bins = max(1, math.ceil(length / bin_m - 1e-9))
    bins = [0] * n_bins
    counted = set(counted_lanes)
    for pos, lane in points:
        if lane in counted:
            bins[min(max(int(pos / bin_m), 0), n_bins - 1)] += 1
    b_max = max(bins + [1])
    for b, c in enumerate(bins):
        if c:
            h = hist_h * c / b_max
            x0 = x_of(b * bin_m)
            w = x_of(min((b + 1) * bin_m, length)) - x0
            parts.append(
                f"<rect x='{x0 + 0.5:.1f}' y='{y_hist_top + hist_h - h:.1f}' width='{max(w - 1, 0.5):.1f}' "
                f"height='{h:.1f}' fill='{lane_colours[0] if lane_colours else _TEXT}'>"
                f"<title>{b * bin_m:g}-{(b + 1) * bin_m:g} m: {c}</title></rect>"
            )
    parts.append(
        f"<text x='{left - 8}' y='{y_hist_top + hist_h / 2 - 4}' text-anchor='end' fill='{_TEXT}' font-size='11'>"
        f"{_e(counted_label if counted_label is not None else (lanes[0] if lanes else ''))} fruit</text>"
        f"<text x='{left - 8}' y='{y_hist_top + hist_h / 2 + 10}' text-anchor='end' fill='{_TEXT}' font-size='11'>"
        f"per {bin_m:g} m (top {b_max})</text>"
    )
    y_axis = y_hist_top + hist_h
    parts.append(f"<line x1='{left}' y1='{y_axis}' x2='{left + plot_w}' y2='{y_axis}' stroke='{_TEXT}'/>")
    for t in nice_ticks(length, target=10):
        if t <= length + 1e-9:
            x = x_of(t)
            parts.append(
                f"<line x1='{x:.1f}' y1='{y_axis}' x2='{x:.1f}' y2='{y_axis + 5}' stroke='{_TEXT}'/>"
                f"<text x='{x:.1f}' y='{y_axis + 18}' text-anchor='middle' fill='{_TEXT}'>{_fmt_tick(t)}</text>"
            )
    parts.append(
        f"<text x='{left + plot_w}' y='{y_axis + 34}' text-anchor='end' fill='{_TEXT}'>metres from the row start</text>"
    )
    parts.append("</svg>")
    return "".join(parts)
