"""The PDF version: WeasyPrint renders the whole report; the engine choice falls back cleanly."""

import datetime as dt
import logging

import pytest

from pepperq.report import pdf
from pepperq.report.build import write_reports
from pepperq.report.model import ModelInfo, NightReportData, SubRegionNight
from pepperq.types import QualityClasses


def night():
    subs = [SubRegionNight(row=f"row-{i}", sub_region="s1", status="ok", counts=(i, 2 * i, 3 * i)) for i in range(1, 4)]
    return NightReportData(farm_name="Pdf farm", date=dt.date(2026, 12, 3), timezone="Australia/Brisbane",
                           qualities=QualityClasses(), harvest_ready=2, row_length_m=10.0, sub_regions=tuple(subs),
                           models=(ModelInfo("m", "v", 5.0),))


def weasyprint_works() -> bool:
    try:
        import weasyprint  # noqa: F401
    except (ImportError, OSError):
        return False
    return True


@pytest.mark.skipif(not weasyprint_works(), reason="WeasyPrint or its Pango system library is not installed")
def test_weasyprint_writes_the_whole_report(tmp_path):
    res = write_reports(night(), tmp_path, pdf_engine="weasyprint")
    assert res.pdf_engine == "weasyprint" and res.pdf_path == res.out_dir / "report.pdf"
    data = res.pdf_path.read_bytes()
    assert data.startswith(b"%PDF") and len(data) > 10_000
    # overview + labour + three row pages, each starting on a new page
    import weasyprint

    from pepperq.report.render import build_context, render_document

    pages = weasyprint.HTML(string=render_document(build_context(night()))).render().pages
    assert len(pages) >= 5


def test_auto_falls_back_and_says_so_when_no_engine_works(tmp_path, monkeypatch, caplog):
    def broken(*a, **k):
        raise OSError("cannot load library 'libpango-1.0-0'")

    monkeypatch.setattr(pdf, "_weasyprint", broken)
    monkeypatch.setattr(pdf, "chromium_binary", lambda: None)
    with caplog.at_level(logging.WARNING, logger="pepperq.report.pdf"):
        assert pdf.html_to_pdf("<p>x</p>", tmp_path / "x.pdf") is None
    assert not (tmp_path / "x.pdf").exists() and not list(tmp_path.glob("*.tmp"))
    assert "libpango" in caplog.text and "chromium is not installed" in caplog.text
    with pytest.raises(ValueError, match="pdf engine"):
        pdf.html_to_pdf("<p>x</p>", tmp_path / "x.pdf", engine="latex")
    assert pdf.html_to_pdf("<p>x</p>", tmp_path / "x.pdf", engine="none") is None
