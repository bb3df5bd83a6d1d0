"""Pure rendering: a :class:`~pepperq.report.model.NightReportData` to HTML pages, CSV tables and Markdown.

Nothing here reads the store. HTML is rendered by Jinja2 with autoescaping (templates in
``pepperq/report/templates``), charts are inline SVG from :mod:`pepperq.report.charts`, so every page is
one self-contained file, readable offline and printable.
"""

from __future__ import annotations

import csv
import datetime as dt
import functools
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import jinja2

from pepperq.report import charts
from pepperq.report.model import STATUS_OK, NightReportData, natural_key
from pepperq.store.validation import MIN_VALIDATED_SUB_REGIONS
from pepperq.report.plan import (
    FarmTotals,
    RipeningEstimate,
    RowPlan,
    RowSummary,
    count_band,
    estimate_ripening,
    farm_totals,
    forecast_ready,
    plan_rows,
    row_summaries,
    row_trend,
)

__all__ = [
    "ReportContext",
    "build_context",
    "render_csv_tables",
    "render_document",
    "render_markdown",
    "render_pages",
    "row_page_name",
]

TEMPLATE_DIR = Path(__file__).resolve().parent / "templates"


def row_page_name(row: str) -> str:
    """File name of a row's page (row names are validated identifiers, safe in paths)."""
    return f"row-{row}.html"


def _zone(name: str):
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError):
        raise ValueError(f"farm timezone {name!r} is not a known IANA time zone (e.g. 'Australia/Brisbane')") from None


@dataclass(frozen=True)
class ReportContext:
    """Everything the templates and tables need, computed once from the data."""

    data: NightReportData
    rows: tuple[RowSummary, ...]
    rows_by_total: tuple[RowSummary, ...]
    totals: FarmTotals
    ripening: RipeningEstimate
    plans: tuple[RowPlan, ...]
    error_pct: float | None
    farm_forecast: tuple[float, ...] | None
    colours: tuple[str, ...]
    first_night: bool
    empty_night: bool
    partial_night: bool

    @property
    def qualities(self) -> tuple[str, ...]:
        return self.data.qualities.names

    @property
    def ready(self) -> int:
        return self.data.harvest_ready

    @property
    def ready_name(self) -> str:
        return self.data.harvest_ready_name

    def row(self, name: str) -> RowSummary:
        for r in self.rows:
            if r.row == name:
                return r
        raise KeyError(name)

    def plan(self, name: str) -> RowPlan:
        for p in self.plans:
            if p.row == name:
                return p
        raise KeyError(name)


def _error_pct(data: NightReportData) -> float | None:
    """The band to draw: the largest measured error among tonight's models; None if any is unmeasured."""
    if not data.models or any(m.count_error_pct is None for m in data.models):
        return None
    return max(m.count_error_pct for m in data.models)


def build_context(data: NightReportData) -> ReportContext:
    """Compute summaries, plans and forecasts for rendering."""
    _zone(data.timezone)
    k = len(data.qualities)
    rows = row_summaries(data)
    totals = farm_totals(rows, k)
    ripening = estimate_ripening(data)
    err = _error_pct(data)
    plans = plan_rows(rows, data, ripening, err)
    farm_forecast = forecast_ready(totals.counts, data.harvest_ready, ripening.days, data.labour.forecast_days)
    previous_nights = {h.date for h in data.history if h.date < data.date}
    return ReportContext(
        data=data,
        rows=rows,
        rows_by_total=tuple(sorted(rows, key=lambda r: (-r.total, natural_key(r.row)))),
        totals=totals,
        ripening=ripening,
        plans=plans,
        error_pct=err,
        farm_forecast=farm_forecast,
        colours=charts.quality_colours(k),
        first_night=not previous_nights,
        empty_night=totals.ok == 0,
        partial_night=totals.ok > 0 and (totals.failed > 0 or totals.missing > 0 or bool(data.refused_folders)),
    )


# ---------------------------------------------------------------------- formatting helpers
def fmt_int(value: Any) -> str:
    """12345 -> '12,345'; None -> '–'."""
    if value is None:
        return "–"
    return f"{int(round(value)):,}"


def fmt_num(value: Any, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:,.{digits}f}"


def fmt_signed(value: Any) -> str:
    if value is None:
        return "–"
    v = int(value)
    return f"+{v:,}" if v > 0 else (f"−{abs(v):,}" if v < 0 else "0")


def fmt_row(name: str) -> str:
    """'row-02' stays 'row-02'; 'A3' becomes 'Row A3'."""
    return name if name.lower().startswith("row") else f"Row {name}"


def fmt_hours(value: float) -> str:
    """8.0 -> '8', 7.5 -> '7.5'."""
    return f"{value:g}"


def fmt_date(day: dt.date, long: bool = False) -> str:
    return day.strftime("%A %-d %B %Y") if long else day.strftime("%a %-d %b")


def _fmt_time_factory(zone_name: str):
    zone = _zone(zone_name)

    def fmt_time(ts: dt.datetime | None) -> str:
        if ts is None:
            return "–"
        return ts.astimezone(zone).strftime("%a %-d %b %Y, %H:%M %Z")

    return fmt_time


@functools.lru_cache(maxsize=1)
def _env() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)),
        autoescape=jinja2.select_autoescape(enabled_extensions=("html", "j2"), default=True),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters.update(int=fmt_int, num=fmt_num, signed=fmt_signed, date=fmt_date, rowname=fmt_row, hours=fmt_hours)
    return env


def _band_text(band: tuple[float, float] | None) -> str:
    if band is None:
        return ""
    return f"{fmt_int(math.floor(band[0]))}–{fmt_int(math.ceil(band[1]))}"


def _partial_nights(trend) -> list[dt.date]:
    """Nights that counted fewer sub-regions than the most counted in the window."""
    most = max((p.sub_regions for p in trend), default=0)
    return [p.date for p in trend if p.sub_regions < most]


def _charts(ctx: ReportContext) -> dict[str, Any]:
    d = ctx.data
    names = list(ctx.qualities)
    out: dict[str, Any] = {}
    out["rows_bar"] = charts.stacked_bars(
        [r.row for r in ctx.rows_by_total], [r.counts for r in ctx.rows_by_total], names, ctx.colours,
        title="Fruit per row tonight, by quality",
    )
    farm_trend = row_trend(d, None)
    out["farm_trend"] = charts.trend_chart(
        [p.date for p in farm_trend], [p.counts for p in farm_trend], names, ctx.colours,
        title="Fruit on the farm per night", total_band_pct=ctx.error_pct, highlight=d.date,
        partial=_partial_nights(farm_trend),
    )
    if ctx.farm_forecast is not None:
        days = [d.date + dt.timedelta(days=i) for i in range(1, d.labour.forecast_days + 1)]
        out["farm_forecast"] = charts.bar_chart(
            [fmt_date(x) for x in days], list(ctx.farm_forecast), ctx.colours[ctx.ready],
            title=f"Expected {ctx.ready_name} fruit on the farm, next days, if nothing is picked",
            y_label=f"{ctx.ready_name} fruit",
            band=[count_band(v, ctx.error_pct) for v in ctx.farm_forecast],
        )
    else:
        out["farm_forecast"] = ""
    out["rows"] = {}
    lane_order = list(range(len(names)))[::-1]  # ripest lane on top
    lane_of = {q: lane for lane, q in enumerate(lane_order)}
    for r in ctx.rows:
        trend = row_trend(d, r.row)
        subs = d.sub_regions_in(r.row)
        not_counted = [
            (s.row_offset_m, s.row_offset_m + s.length_m, f"{s.sub_region} not counted")
            for s in subs
            if s.status != STATUS_OK and s.row_offset_m is not None and s.length_m is not None
        ]
        ends = [s.row_offset_m + s.length_m for s in subs if s.row_offset_m is not None and s.length_m is not None]
        pts = [(p.position_m, lane_of[p.quality]) for p in d.positions_in(r.row)]
        # The row's extent from its sub-regions when the captures say so, else the configured row length.
        length = max(ends + [x for x, _ in pts]) if ends else max([d.row_length_m] + [x for x, _ in pts])
        out["rows"][r.row] = {
            "trend": charts.trend_chart(
                [p.date for p in trend], [p.counts for p in trend], names, ctx.colours,
                title=f"Fruit in {r.row} per night", total_band_pct=ctx.error_pct, highlight=d.date,
                partial=_partial_nights(trend),
            ),
            "strip": charts.strip_chart(
                length, [names[i] for i in lane_order], [ctx.colours[i] for i in lane_order], pts, not_counted,
                title=f"Where the fruit are along {r.row}",
                counted_lanes=[lane_order.index(i) for i in range(ctx.ready, len(names))],
                counted_label=ctx.ready_name,
            ),
            "has_positions": bool(pts),
        }
    return out


def _common(ctx: ReportContext, link_mode: str) -> dict[str, Any]:
    d = ctx.data

    def link(target: str) -> str:
        if link_mode == "document":
            return "#" + ("overview" if target == "index" else "labour" if target == "labour" else f"row-{target}")
        return "index.html" if target == "index" else "labour.html" if target == "labour" else row_page_name(target)

    return dict(
        ctx=ctx,
        d=d,
        q=list(ctx.qualities),
        colours=ctx.colours,
        ready=ctx.ready,
        ready_name=ctx.ready_name,
        labour=d.labour,
        link=link,
        fmt_time=_fmt_time_factory(d.timezone),
        band_text=_band_text,
        count_band=count_band,
        min_validated=MIN_VALIDATED_SUB_REGIONS,
        charts=_charts(ctx),
        forecast_dates=[d.date + dt.timedelta(days=i) for i in range(1, d.labour.forecast_days + 1)],
        parameters=parameters(d),
        gt_rows=ground_truth_rows(ctx),
        status=status_sentences(ctx),
        row_status=lambda r: row_status_sentences(ctx, r),
        row_refused=lambda row: _row_refused(d, row),
        crew=farm_crew(ctx),
        row_subs=lambda row: sorted(d.sub_regions_in(row), key=lambda s: natural_key(s.sub_region)),
    )


def farm_crew(ctx: ReportContext) -> int:
    """Workers needed to pick every harvest-ready fruit on the farm within one shift."""
    hours = sum(p.worker_hours for p in ctx.plans)
    return math.ceil(hours / ctx.data.labour.shift_hours - 1e-9) if hours > 0 else 0


def _row_refused(d: NightReportData, row: str) -> list:
    """The refused sub-region folders of one row (``<row>/<name>``)."""
    return [f for f in d.refused_folders if f.folder.startswith(f"{row}/")]


def row_status_sentences(ctx: ReportContext, r: RowSummary) -> list[str]:
    """Plain-words completeness statements for one row's page."""
    out = []
    n = len(r.sub_regions)
    refused = _row_refused(ctx.data, r.row)
    if not r.ok:
        out.append("No sub-region of this row was counted this night: there are no counts.")
    elif r.complete and refused:
        out.append(f"{n} sub-regions of this row were counted, but not every folder: {refused_sentence(refused)}")
    elif r.complete:
        out.append(f"All {n} sub-regions of this row were counted.")
    else:
        out.append(f"{len(r.ok)} of {n} sub-regions were counted; the row's totals cover those only.")
    subs = {s.sub_region: s for s in ctx.data.sub_regions_in(r.row)}
    for name in r.failed + r.missing:
        s = subs[name]
        out.append(f"{name}: {'failed' if s.status == 'failed' else 'missing'} — {s.message or 'no reason recorded'}.")
    if r.frames_skipped:
        out.append(f"{r.frames_skipped:,} frames could not be read and were skipped.")
    times = [s.processed_at for s in subs.values() if s.status == STATUS_OK and s.processed_at is not None]
    if times:
        out.append(f"Counted {_fmt_time_factory(ctx.data.timezone)(max(times))}.")
    if ctx.first_night:
        out.append("First night in the store: no previous night to compare with and no trend yet.")
    return out


def parameters(d: NightReportData) -> list[tuple[str, str, str]]:
    """(parameter, value, meaning) lines printed on the labour page (every planning parameter)."""
    lab = d.labour
    q = d.qualities.names
    lines = [
        ("picking_rate_fruit_per_worker_hour", fmt_num(lab.picking_rate_fruit_per_worker_hour, 0),
         "fruit one worker picks in an hour"),
        ("mean_fruit_mass_kg", fmt_num(lab.mean_fruit_mass_kg, 3), "mean mass of one fruit, kg"),
        ("shift_hours", fmt_num(lab.shift_hours, 1), "length of one picking shift, hours"),
        ("harvest_ready_quality", lab.harvest_ready_quality or f"(last class: {q[d.harvest_ready]})",
         "the quality that is picked"),
    ]
    for i, name in enumerate(q[: d.harvest_ready]):
        value = lab.days_to_ready.get(name)
        lines.append((f"days_to_ready.{name}", fmt_num(value, 1) if value is not None else "not set",
                      f"days from turning {name} to {q[d.harvest_ready]}"))
    lines += [
        ("forecast_days", str(lab.forecast_days), "days ahead forecast"),
        ("ripening_prior_fruit_days", fmt_num(lab.ripening_prior_fruit_days, 0),
         "weight of the configured ripening times against what was seen between nights, fruit-days"),
        ("ripening_match_tolerance_m", fmt_num(lab.ripening_match_tolerance_m, 3),
         "fruit on consecutive nights this close along the row are taken to be the same fruit, m"),
        ("row_length_m", fmt_num(d.row_length_m, 1), "row length, m (when sub-region lengths are unknown)"),
        ("timezone", d.timezone, "farm time zone of all printed dates and times"),
    ]
    return lines


def ground_truth_rows(ctx: ReportContext) -> list[dict[str, Any]]:
    """Estimated vs true per row and combined (the paper's Table), only rows with ground truth."""
    out = []
    for r in ctx.rows_by_total:
        if r.true_counts is not None:
            out.append({"label": r.row, "est": r.counts, "true": r.true_counts})
    if out:
        est = tuple(sum(x["est"][i] for x in out) for i in range(len(ctx.qualities)))
        true = tuple(sum(x["true"][i] for x in out) for i in range(len(ctx.qualities)))
        out.append({"label": "Combined", "est": est, "true": true})
    for x in out:
        x["err_pct"] = [
            (abs(e - t) / t * 100.0 if t else (0.0 if e == 0 else None)) for e, t in zip(x["est"] + (sum(x["est"]),), x["true"] + (sum(x["true"]),))
        ]
    return out


def render_pages(ctx: ReportContext) -> dict[str, str]:
    """All standalone HTML pages: ``{"index.html": ..., "labour.html": ..., "row-<row>.html": ...}``."""
    env = _env()
    base = _common(ctx, "pages")
    pages = {
        "index.html": env.get_template("overview.html.j2").render(base, page="index"),
        "labour.html": env.get_template("labour.html.j2").render(base, page="labour"),
    }
    for r in ctx.rows:
        pages[row_page_name(r.row)] = env.get_template("row.html.j2").render(base, page=r.row, r=r, p=ctx.plan(r.row))
    return pages


def render_document(ctx: ReportContext) -> str:
    """One printable HTML document with every page (overview, labour, rows), for the PDF."""
    env = _env()
    return env.get_template("document.html.j2").render(_common(ctx, "document"), page="document")


# ---------------------------------------------------------------------- CSV
def _csv(header: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (f"{v:.4f}".rstrip("0").rstrip(".") if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


def render_csv_tables(ctx: ReportContext) -> dict[str, str]:
    """Every table of the report as CSV text, ``{file name: text}``."""
    d, q = ctx.data, list(ctx.qualities)
    out = {}
    out["rows.csv"] = _csv(
        ["date", "row", *q, "total", "counted_length_m", "fruit_per_m", "previous_date",
         *[f"change_{n}" for n in q], "change_sub_regions", "sub_regions", "counted", "failed", "missing",
         "frames_read", "frames_skipped"],
        [[d.date.isoformat(), r.row, *r.counts, r.total, r.counted_length_m, r.fruit_per_m,
          r.previous_date.isoformat() if r.previous_date else None, *(r.change or (None,) * len(q)),
          r.change_sub_regions, len(r.sub_regions), len(r.ok), len(r.failed), len(r.missing),
          r.frames_processed, r.frames_skipped] for r in ctx.rows_by_total],
    )
    subs = sorted(d.sub_regions, key=lambda s: (natural_key(s.row), natural_key(s.sub_region)))
    out["sub_regions.csv"] = _csv(
        ["date", "row", "sub_region", "status", *q, "total", "length_m", "row_offset_m", "fruit_per_m",
         "frames_read", "frames_skipped", "frames_missing", "model", "note"],
        [[d.date.isoformat(), s.row, s.sub_region, s.status, *(s.counts or (None,) * len(q)),
          sum(s.counts) if s.counts is not None else None, s.length_m, s.row_offset_m,
          (sum(s.counts) / s.length_m) if s.counts is not None and s.length_m else None,
          s.frames_processed, s.frames_skipped, s.frames_missing, s.model, s.message] for s in subs],
    )
    hist_rows = []
    for r in ctx.rows:
        for p in row_trend(d, r.row):
            hist_rows.append([p.date.isoformat(), r.row, *p.counts, sum(p.counts), p.sub_regions])
    out["history.csv"] = _csv(["date", "row", *q, "total", "sub_regions_counted"], hist_rows)
    out["labour.csv"] = _csv(
        ["order", "row", f"{ctx.ready_name}_fruit", "low", "high", "yield_kg", "worker_hours", "workers_for_shift",
         "all_sub_regions_counted"],
        [[p.order, p.row, p.ready_now, *(p.ready_band or (None, None)), p.yield_kg, p.worker_hours, p.workers,
          p.complete] for p in ctx.plans],
    )
    dates = [(d.date + dt.timedelta(days=i)).isoformat() for i in range(1, d.labour.forecast_days + 1)]
    fc = [[p.row, *(p.forecast or (None,) * len(dates))] for p in ctx.plans]
    fc.append(["all rows", *(ctx.farm_forecast or (None,) * len(dates))])
    out["forecast.csv"] = _csv(["row", *dates], fc)
    rip = ctx.ripening
    out["ripening.csv"] = _csv(
        ["quality", "configured_days_in_class", "fruit_matched", "fruit_moved_on", "days_in_class_used",
         "configured_days_to_ready"],
        [[name, rip.configured_days[i], rip.observed_fruit[i], rip.observed_moved[i], rip.days[i],
          rip.days_to_ready[i]] for i, name in enumerate(q)],
    )
    out["parameters.csv"] = _csv(["parameter", "value", "meaning"], [list(x) for x in parameters(d)])
    out["positions.csv"] = _csv(
        ["row", "sub_region", "position_m", "quality"],
        [[p.row, p.sub_region, p.position_m, q[p.quality]] for p in d.positions],
    )
    gt = ground_truth_rows(ctx)
    if gt:
        gt_lines = []
        for x in gt:
            gt_lines.append([x["label"], "estimated", *x["est"], sum(x["est"])])
            gt_lines.append([x["label"], "ground truth", *x["true"], sum(x["true"])])
            gt_lines.append([x["label"], "percent error", *x["err_pct"]])
        out["ground_truth.csv"] = _csv(["row", "kind", *q, "total"], gt_lines)
    out["models.csv"] = _csv(
        ["model", "version", "count_error_pct", "source", "basis", "validated_sub_regions", "tracker_settings"],
        [[m.name, m.version, m.count_error_pct, m.source, m.basis, m.validated_sub_regions, " ".join(m.settings)]
         for m in d.models],
    )
    return out


# ---------------------------------------------------------------------- Markdown
def _not_counted(t: FarmTotals) -> str:
    parts = [f"{n} {what}" for n, what in ((t.failed, "failed"), (t.missing, "missing")) if n]
    return ", ".join(parts)


def refused_sentence(refused) -> str:
    """One sentence naming capture folders refused at planning, with their reasons."""
    n = len(refused)
    names = "; ".join(f"{f.folder} ({f.reason})" for f in refused)
    return f"{n} folder{'s were' if n != 1 else ' was'} refused: {names}; not counted."


def status_sentences(ctx: ReportContext) -> list[str]:
    """Plain-words statements about completeness, shared by the pages and the Markdown summary."""
    t, d = ctx.totals, ctx.data
    refused = d.refused_folders
    out = []
    if t.sub_regions == 0:
        out.append("No sub-region was captured or processed this night: there are no counts." if not refused else
                   "No sub-region was counted this night: there are no counts.")
    elif ctx.empty_night:
        out.append(f"No sub-region was counted this night ({_not_counted(t)}): there are no counts.")
    elif t.failed or t.missing:
        out.append(
            f"Partial night: {t.ok} of {t.sub_regions} sub-regions were counted ({_not_counted(t)}). "
            "Totals cover the counted sub-regions only."
        )
    elif refused:
        out.append(f"Partial night: {t.ok} sub-regions of {t.rows} rows were counted, but capture folders were "
                   "refused. Totals cover the counted sub-regions only.")
    else:
        out.append(f"All {t.sub_regions} sub-regions of {t.rows} rows were counted.")
    if refused:
        out.append(refused_sentence(refused))
    if t.frames_skipped:
        out.append(f"{t.frames_skipped:,} frames could not be read and were skipped (of {t.frames_processed + t.frames_skipped:,}).")
    if ctx.first_night:
        out.append("First night in the store: there is no previous night to compare with and no trend yet.")
    for m in d.models:
        if m.count_error_pct is None:
            out.append(f"Count error of model {m.name}: not measured — treat the counts as approximate.")
        elif m.basis == "farm":
            lo, hi = m.interval_pct or (m.count_error_pct, m.count_error_pct)
            out.append(f"Count error of model {m.name} (tracker settings {', '.join(m.settings)}) on this farm's hand "
                       f"counts of {m.validated_sub_regions} sub-regions: {m.count_error_pct:.1f} % on average "
                       f"(95 % interval {lo:.1f}–{hi:.1f} %).")
        elif m.basis == "simulated":
            out.append(f"Count error of model {m.name}: {m.count_error_pct:.1f} % on simulated validation farms "
                       f"(simulated; {m.validated_sub_regions} of {MIN_VALIDATED_SUB_REGIONS} hand-counted "
                       "sub-regions needed to check it on this farm).")
    if d.tracker_settings:
        out.append("Tracker settings: " + "; ".join(d.tracker_settings) + ".")
    return out


def render_markdown(ctx: ReportContext) -> str:
    """A short Markdown summary (also published as a Prefect artifact by the nightly flow)."""
    d, t = ctx.data, ctx.totals
    q = list(ctx.qualities)
    ready_total = sum(t.counts[ctx.ready:])
    hours = sum(p.worker_hours for p in ctx.plans)
    crew = farm_crew(ctx)
    lines = [f"# {d.farm_name}: harvest report, night of {fmt_date(d.date, long=True)}", ""]
    lines += [f"- {s}" for s in status_sentences(ctx)]
    lines.append("")
    band = count_band(t.total, ctx.error_pct)
    band_txt = f" (likely {_band_text(band)})" if band else ""
    lines.append(f"**{ready_total:,} {ctx.ready_name} (harvest-ready) fruit**, {t.total:,} fruit in all{band_txt}; "
                 f"about {ready_total * d.labour.mean_fruit_mass_kg:,.0f} kg ready to pick, "
                 f"{hours:,.1f} worker-hours: a crew of {crew} for one {d.labour.shift_hours:g}-hour shift.")
    lines.append("")
    if ctx.rows:
        lines.append("| Row | " + " | ".join(q) + " | All | Fruit per m | Change | Counted |")
        lines.append("|---|" + "---:|" * (len(q) + 3) + "---|")
        for r in ctx.rows_by_total:
            change = fmt_signed(sum(r.change)) if r.change is not None else "–"
            lines.append(
                f"| {r.row} | " + " | ".join(f"{c:,}" for c in r.counts)
                + f" | {r.total:,} | {fmt_num(r.fruit_per_m, 2)} | {change} | {len(r.ok)}/{len(r.sub_regions)} |"
            )
        lines.append("")
    if ctx.plans and ready_total:
        order = ", ".join(f"{p.row} ({p.ready_now:,})" for p in ctx.plans if p.ready_now)
        lines.append(f"Suggested picking order: {order}.")
        lines.append("")
    lines.append("Full report: `index.html` (pages), `report.pdf`, tables in `csv/`.")
    return "\n".join(lines) + "\n"
