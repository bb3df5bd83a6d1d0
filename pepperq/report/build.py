"""Build one night's reports: query the store, render every page, table and summary, write them atomically.

Output layout (``<out_dir>/<YYYY-MM-DD>/``)::

    index.html            farm overview
    labour.html           labour planning
    row-<row>.html        one page per row
    report.pdf            every page in one printable document (when a PDF engine is available)
    summary.md            short Markdown summary (the nightly flow publishes it as a Prefect artifact)
    csv/*.csv             every table of the pages
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from pepperq.config import FarmConfig
from pepperq.report.model import NightReportData
from pepperq.report.pdf import html_to_pdf
from pepperq.report.queries import load_night_data
from pepperq.report.render import build_context, render_csv_tables, render_document, render_markdown, render_pages

__all__ = ["ReportResult", "build_night_reports", "write_reports"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReportResult:
    """What was written.

    Attributes:
        out_dir: ``<out_dir>/<date>`` folder holding everything.
        index_html: the farm overview page.
        pages: every HTML page.
        csv_files: every CSV table.
        markdown_path: ``summary.md``.
        markdown: its text (for a Prefect artifact).
        pdf_path: ``report.pdf``, or ``None`` when no PDF engine worked.
        pdf_engine: ``"weasyprint"`` / ``"chromium"`` / ``None``.
        data: the report data rendered.
    """

    out_dir: Path
    index_html: Path
    pages: tuple[Path, ...]
    csv_files: tuple[Path, ...]
    markdown_path: Path
    markdown: str
    pdf_path: Path | None
    pdf_engine: str | None
    data: NightReportData


def _parse_date(date: dt.date | str) -> dt.date:
    if isinstance(date, dt.datetime):
        raise ValueError(f"date must be a calendar date (YYYY-MM-DD), got a datetime {date!r}")
    if isinstance(date, dt.date):
        return date
    try:
        return dt.date.fromisoformat(str(date))
    except ValueError:
        raise ValueError(f"date must be YYYY-MM-DD, got {date!r}") from None


def write_reports(data: NightReportData, out_dir: str | Path, pdf_engine: str = "auto") -> ReportResult:
    """Render ``data`` into ``<out_dir>/<date>/``, replacing an earlier report of that night atomically.

    Everything is written into a hidden sibling folder first, then swapped in with renames, so a reader
    sees the old report or the new one, never a mix.

    Args:
        data: the report data.
        out_dir: reports root.
        pdf_engine: see :func:`pepperq.report.pdf.html_to_pdf`.

    Returns:
        A :class:`ReportResult`.
    """
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    final = root / data.date.isoformat()
    ctx = build_context(data)
    pages = render_pages(ctx)
    tables = render_csv_tables(ctx)
    markdown = render_markdown(ctx)
    document = render_document(ctx)
    tmp = Path(tempfile.mkdtemp(prefix=f".{data.date.isoformat()}.tmp-", dir=root))
    try:
        for name, html in pages.items():
            (tmp / name).write_text(html, encoding="utf-8")
        (tmp / "csv").mkdir()
        for name, text in tables.items():
            (tmp / "csv" / name).write_text(text, encoding="utf-8")
        (tmp / "summary.md").write_text(markdown, encoding="utf-8")
        engine = html_to_pdf(document, tmp / "report.pdf", engine=pdf_engine)
        os.chmod(tmp, 0o755)
        old = None
        if final.exists():
            old = root / f".{data.date.isoformat()}.old-{os.getpid()}-{dt.datetime.now().timestamp():.0f}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("report %s: %d pages, %d tables, pdf: %s", final, len(pages), len(tables), engine or "none")
    return ReportResult(
        out_dir=final,
        index_html=final / "index.html",
        pages=tuple(final / n for n in pages),
        csv_files=tuple(final / "csv" / n for n in tables),
        markdown_path=final / "summary.md",
        markdown=markdown,
        pdf_path=(final / "report.pdf") if engine else None,
        pdf_engine=engine,
        data=data,
    )


def build_night_reports(
    store,
    date: dt.date | str,
    out_dir: str | Path,
    *,
    farm: FarmConfig | None = None,
    captures: str | Path | None = None,
    models_dir: str | Path | None = None,
    history_days: int = 28,
    pdf_engine: str = "auto",
    now: dt.datetime | None = None,
) -> ReportResult:
    """Query the store for one night and write its reports into ``<out_dir>/<date>/``.

    Args:
        store: a :class:`pepperq.store.TrackStore`.
        date: the capture night (``datetime.date`` or ``YYYY-MM-DD``).
        out_dir: reports root (e.g. ``reports/``).
        farm: farm configuration (timezone, row length, labour parameters); defaults if ``None``.
        captures: captures root, optional: adds sub-region lengths, ground truth and unprocessed captures.
        models_dir: folder of model cards with ``count_error_pct`` (default ``pepperq/models``).
        history_days: trend window, days.
        pdf_engine: ``auto`` / ``weasyprint`` / ``chromium`` / ``none``.
        now: report time (for reproducible output).

    Returns:
        A :class:`ReportResult`; ``markdown`` is the short summary for a Prefect artifact.

    Raises:
        ValueError: a bad date, config or query file; :class:`pepperq.store.StoreError` from the store.
    """
    day = _parse_date(date)
    data = load_night_data(store, day, farm, captures=captures, models_dir=models_dir,
                           history_days=history_days, now=now)
    return write_reports(data, out_dir, pdf_engine=pdf_engine)
