"""pepperq.report: per-row per-night quantity/quality reports and labour planning.

Public API::

    from pepperq.report import build_night_reports
    result = build_night_reports(TrackStore("store/"), "2026-12-01", "reports/", farm=load_farm_config("farm.toml"))
    result.index_html, result.pdf_path, result.markdown

Two layers: :mod:`~pepperq.report.queries` fills a :class:`~pepperq.report.model.NightReportData` from the
store with the SQL in ``sql/report_*.sql``; :mod:`~pepperq.report.render` turns it into HTML (inline SVG
charts), CSV and Markdown, and :mod:`~pepperq.report.pdf` into a PDF.
"""

from pepperq.report.build import ReportResult, build_night_reports, write_reports
from pepperq.report.model import (
    FruitPosition,
    HistoryPoint,
    ModelInfo,
    NightReportData,
    SubRegionNight,
    Transition,
)
from pepperq.report.queries import load_night_data

__all__ = [
    "FruitPosition",
    "HistoryPoint",
    "ModelInfo",
    "NightReportData",
    "ReportResult",
    "SubRegionNight",
    "Transition",
    "build_night_reports",
    "load_night_data",
    "write_reports",
]
