"""Build one night's reports: query the store, render every page, table and summary, write them atomically.

Output layout (``<out_dir>/<YYYY-MM-DD>/``)::

    index.html            farm overview
    labour.html           labour planning
    row-<row>.html        one page per row
    report.pdf            every page in one printable document (when a PDF engine is available)
    summary.md            short Markdown summary (the nightly flow publishes it as a Prefect artifact)
    csv/*.csv             every table of the pages

A night the store has no data of (no run and no attempt, no refused folder) is not a night of zero fruit:
:func:`build_night_reports` then writes a short report that says so (``index.html``, ``summary.md``,
``report.pdf``), or raises :class:`NoNightData` when asked not to (``pepperq report`` without
``--allow-empty``).

A report writer holds an ``flock`` on ``<out_dir>/.lock`` from the creation of its hidden
``.<date>.tmp-*`` folder to the swap, so writers take turns (a report takes seconds). Holding it, a writer
removes the temp folders a killed writer of that night left (``kill -9``); those of other nights only
when older than an hour (:data:`STALE_TMP_AGE_S`). A live writer's folder is never touched: it holds the lock.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import html
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pepperq.config import FarmConfig
from pepperq.report.model import STATUS_MISSING, NightReportData
from pepperq.report.pdf import current_umask, html_to_pdf
from pepperq.report.queries import CAPTURED_NOT_PROCESSED, load_night_data
from pepperq.report.render import (
    build_context,
    fmt_date,
    render_csv_tables,
    render_document,
    render_markdown,
    render_pages,
)
from pepperq.store.locking import flock_within

__all__ = ["NoNightData", "ReportResult", "build_night_reports", "has_night_data", "remove_stale_temp",
           "write_no_data_report", "write_reports"]

log = logging.getLogger(__name__)

#: A hidden temp or old folder of another night is removed only when older than this, seconds (a report is
#: written in seconds).
STALE_TMP_AGE_S = 3600.0
#: How long a writer waits for another report writer of the same folder, seconds.
LOCK_WAIT_S = 120.0
#: The lock file of the reports folder (see the module doc).
LOCK_NAME = ".lock"
_TEMP_NAME = re.compile(r"^\.(\d{4}-\d{2}-\d{2})\.(tmp|old)-")


class NoNightData(LookupError):
    """The store has no run, no attempt and no refused folder of the night: nothing to count or report failed."""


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


@contextlib.contextmanager
def _report_lock(root: Path) -> Iterator[None]:
    """Hold an ``flock`` on ``<root>/.lock`` (the kernel drops it when the holder dies, so it never goes stale).

    Raises:
        TimeoutError: another report writer held it for longer than :data:`LOCK_WAIT_S`.
    """
    fd = os.open(root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if not flock_within(fd, LOCK_WAIT_S):
            raise TimeoutError(f"{root}: another process is writing a report in this folder "
                               f"(waited {LOCK_WAIT_S:g} s); try again later")
        yield
    finally:
        os.close(fd)


def remove_stale_temp(root: str | Path, day: str, now: float | None = None) -> list[Path]:
    """Remove the hidden ``.<date>.tmp-*`` / ``.<date>.old-*`` folders killed report writers left.

    Only safe while holding the reports folder's lock: every such folder of ``day`` is then a dead
    writer's. One of another night is removed only when older than :data:`STALE_TMP_AGE_S`, in case a
    writer that takes no lock (an older pepperq) is still at work on it.

    Returns:
        The removed folders.
    """
    root, now = Path(root), time.time() if now is None else now
    removed = []
    for entry in sorted(root.iterdir()):
        m = _TEMP_NAME.match(entry.name)
        if m is None or not entry.is_dir() or entry.is_symlink():
            continue
        try:
            young = now - entry.stat().st_mtime < STALE_TMP_AGE_S
        except FileNotFoundError:
            continue
        if m.group(1) != day and young:
            continue
        shutil.rmtree(entry, ignore_errors=True)
        removed.append(entry)
    if removed:
        log.info("%s: removed %d report temp folder(s) left by killed writers: %s", root, len(removed),
                 ", ".join(p.name for p in removed))
    return removed


def _write_folder(root: Path, day: str, files: dict[str, str], document: str, pdf_engine: str) -> str | None:
    """Write ``files`` (relative path -> text) and the PDF of ``document`` as ``<root>/<day>/``, atomically.

    Everything is written into a hidden sibling folder first, then swapped in with renames, under the
    reports folder's lock. Returns the PDF engine used, or ``None``.
    """
    root.mkdir(parents=True, exist_ok=True)
    final = root / day
    with _report_lock(root):
        remove_stale_temp(root, day)
        tmp = Path(tempfile.mkdtemp(prefix=f".{day}.tmp-", dir=root))
        try:
            for name, text in files.items():
                (tmp / name).parent.mkdir(parents=True, exist_ok=True)
                (tmp / name).write_text(text, encoding="utf-8")
            engine = html_to_pdf(document, tmp / "report.pdf", engine=pdf_engine)
            os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp made it 0700: a normal folder's mode
            old = None
            if final.exists():
                old = root / f".{day}.old-{os.getpid()}-{dt.datetime.now().timestamp():.0f}"
                os.replace(final, old)
            os.replace(tmp, final)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return engine


def write_reports(data: NightReportData, out_dir: str | Path, pdf_engine: str = "auto") -> ReportResult:
    """Render ``data`` into ``<out_dir>/<date>/``, replacing an earlier report of that night atomically.

    A reader sees the old report or the new one, never a mix; temp folders of killed writers are
    removed (see the module doc).

    Args:
        data: the report data.
        out_dir: reports root.
        pdf_engine: see :func:`pepperq.report.pdf.html_to_pdf`.

    Returns:
        A :class:`ReportResult`.

    Raises:
        TimeoutError: another report writer held the folder's lock for :data:`LOCK_WAIT_S`.
    """
    ctx = build_context(data)
    pages = render_pages(ctx)
    tables = render_csv_tables(ctx)
    markdown = render_markdown(ctx)
    files = {**pages, **{f"csv/{n}": t for n, t in tables.items()}, "summary.md": markdown}
    root, final = Path(out_dir), Path(out_dir) / data.date.isoformat()
    engine = _write_folder(root, data.date.isoformat(), files, render_document(ctx), pdf_engine)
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


def has_night_data(data: NightReportData) -> bool:
    """Whether the store holds anything of the night: a sub-region processed or attempted, or a refused folder."""
    return bool(data.refused_folders) or any(s.status != STATUS_MISSING for s in data.sub_regions)


def _no_data_lines(data: NightReportData, store_name: str) -> list[str]:
    day = data.date.isoformat()
    lines = [f"No data for night {day} in the store {store_name}: no sub-region was processed or attempted "
             "this night. This is not a night without fruit: nothing was counted."]
    captured = [f"{s.row}/{s.sub_region}" for s in data.sub_regions if s.message == CAPTURED_NOT_PROCESSED]
    earlier = [f"{s.row}/{s.sub_region}: {s.message}" for s in data.sub_regions
               if s.status == STATUS_MISSING and s.message != CAPTURED_NOT_PROCESSED]
    if captured:
        lines.append(f"Captured but not processed ({len(captured)}): {', '.join(captured)}. "
                     "Run the nightly flow for this night to count them.")
    if earlier:
        lines.append(f"Seen on earlier nights, missing this night ({len(earlier)}): {'; '.join(earlier)}.")
    return lines


def _no_data_reason(data: NightReportData, store_name: str) -> str:
    captured = sum(s.message == CAPTURED_NOT_PROCESSED for s in data.sub_regions)
    extra = f" ({captured} sub-regions captured but not processed)" if captured else ""
    return f"no data for night {data.date.isoformat()} in {store_name}{extra}"


def write_no_data_report(data: NightReportData, out_dir: str | Path, store_name: str,
                         pdf_engine: str = "auto") -> ReportResult:
    """Write the short report of a night without data (``index.html``, ``summary.md``, ``report.pdf``).

    Args:
        data: the night's report data (its sub-regions are all missing: captured but not processed, or seen
            on earlier nights only).
        out_dir: reports root.
        store_name: the store, as named in the report.
        pdf_engine: see :func:`pepperq.report.pdf.html_to_pdf`.
    """
    lines = _no_data_lines(data, store_name)
    title = f"{data.farm_name}: no data for the night of {fmt_date(data.date, long=True)}"
    markdown = "\n".join([f"# {title}", "", *(f"- {line}" for line in lines), ""])
    body = "".join(f"<p>{html.escape(line)}</p>\n" for line in lines)
    page = (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{html.escape(title)}'
            f"</title>\n</head>\n<body>\n<h1>{html.escape(title)}</h1>\n{body}</body>\n</html>\n")
    root, final = Path(out_dir), Path(out_dir) / data.date.isoformat()
    engine = _write_folder(root, data.date.isoformat(), {"index.html": page, "summary.md": markdown}, page,
                           pdf_engine)
    log.info("report %s: no data for the night; pdf: %s", final, engine or "none")
    return ReportResult(
        out_dir=final, index_html=final / "index.html", pages=(final / "index.html",), csv_files=(),
        markdown_path=final / "summary.md", markdown=markdown,
        pdf_path=(final / "report.pdf") if engine else None, pdf_engine=engine, data=data,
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
    allow_empty: bool = True,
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
        allow_empty: for a night the store has no data of, write a report saying so (the nightly flow's
            default); ``False``: raise :class:`NoNightData` and write nothing.

    Returns:
        A :class:`ReportResult`; ``markdown`` is the short summary for a Prefect artifact.

    Raises:
        ValueError: a bad date, config or query file; :class:`pepperq.store.StoreError` from the store.
        NoNightData: no data for the night and ``allow_empty`` is false; the message names night and store.
        TimeoutError: another report writer held the folder's lock for :data:`LOCK_WAIT_S`.
    """
    day = _parse_date(date)
    data = load_night_data(store, day, farm, captures=captures, models_dir=models_dir,
                           history_days=history_days, now=now)
    if has_night_data(data):
        return write_reports(data, out_dir, pdf_engine=pdf_engine)
    store_name = str(getattr(store, "root", store))
    if not allow_empty:
        raise NoNightData(_no_data_reason(data, store_name))
    log.warning("%s", _no_data_reason(data, store_name))
    return write_no_data_report(data, out_dir, store_name, pdf_engine=pdf_engine)
