"""Charts benchmark: the report's hand-made SVG stacked bars against the same chart drawn by matplotlib.

Draws a 20-row, 3-quality stacked bar chart (the farm page's "fruit per row") with
:func:`pepperq.report.charts.stacked_bars` and with matplotlib's SVG backend (``svg.fonttype = "none"``,
text kept as text), and prints each one's size, time per chart and number of ``<title>`` tooltips.
Why the report keeps its own charts: see :mod:`pepperq.report.charts`.

Run:  .venv/bin/python benchmarks/bench_charts.py [--repeat 20]
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pepperq.report import charts  # noqa: E402

LABELS = [f"row-{i:02d}" for i in range(20)]
VALUES = [(i * 3 % 17, i * 5 % 11, i * 7 % 13) for i in range(20)]
SERIES = ("green", "mixed", "red")


def hand_made() -> str:
    return charts.stacked_bars(LABELS, VALUES, SERIES, charts.quality_colours(3), title="Fruit per row")


def with_matplotlib(plt) -> str:
    fig, ax = plt.subplots(figsize=(7.2, (34 + 20 * 30 + 44) / 100))
    left = [0.0] * len(LABELS)
    for j, (name, colour) in enumerate(zip(SERIES, charts.quality_colours(3))):
        widths = [v[j] for v in VALUES]
        ax.barh(LABELS, widths, left=left, color=colour, label=name)
        left = [a + b for a, b in zip(left, widths)]
    ax.invert_yaxis()
    ax.legend(ncol=3, loc="upper left", bbox_to_anchor=(0, 1.08), frameon=False)
    ax.set_xlabel("fruit")
    ax.grid(axis="x", color="#d9d9d9")
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata={"Date": None})
    plt.close(fig)
    return buf.getvalue()


def timed(fn, repeat: int) -> tuple[str, float]:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = fn()
    return out, (time.perf_counter() - t0) / repeat


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=20)
    args = p.parse_args()
    svg, s_hand = timed(hand_made, args.repeat)
    t0 = time.perf_counter()
    import matplotlib

    matplotlib.use("svg")
    import matplotlib.pyplot as plt

    matplotlib.rcParams["svg.fonttype"] = "none"
    import_s = time.perf_counter() - t0
    mpl, s_mpl = timed(lambda: with_matplotlib(plt), args.repeat)
    print(f"hand-made:  {len(svg.encode()) / 1e3:.1f} KB, {s_hand * 1e3:.1f} ms per chart, "
          f"{svg.count('<title>')} <title> tooltips")
    print(f"matplotlib: {len(mpl.encode()) / 1e3:.1f} KB, {s_mpl * 1e3:.1f} ms per chart "
          f"(+ {import_s:.1f} s import), {mpl.count('<title>')} <title> tooltips")


if __name__ == "__main__":
    main()
