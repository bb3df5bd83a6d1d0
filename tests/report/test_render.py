"""Rendering from a hand-built model: pages, charts, CSV and Markdown, without a store."""

import csv
import datetime as dt
import io
import json
import xml.etree.ElementTree as ET

import pytest

from pepperq.config import LabourConfig
from pepperq.report import charts
from pepperq.report.build import write_reports
from pepperq.report.model import FruitPosition, HistoryPoint, ModelInfo, NightReportData, SubRegionNight
from pepperq.report.model_card import model_info
from pepperq.report.render import build_context, render_csv_tables, render_markdown, render_pages
from pepperq.types import QualityClasses

from tests.report.html_cells import cell_values, parse, visible_text

D = dt.date(2026, 12, 3)


def night(subs, models=(ModelInfo("m1", "v1", 10.0, "card.json"),), qualities=QualityClasses(), **kw):
    return NightReportData(
        farm_name="Test <Farm>", date=D, timezone="Australia/Brisbane", qualities=qualities,
        harvest_ready=len(qualities) - 1, row_length_m=10.0, sub_regions=tuple(subs), models=tuple(models),
        generated_at=dt.datetime(2026, 12, 3, 20, 0, tzinfo=dt.timezone.utc), **kw,
    )


def sample():
    subs = [
        SubRegionNight(row="row-1", sub_region="s1", status="ok", counts=(3, 1, 12), length_m=5.0, row_offset_m=0.0,
                       frames_processed=100, true_counts=(4, 1, 12)),
        SubRegionNight(row="row-1", sub_region="s2", status="failed", length_m=5.0, row_offset_m=5.0,
                       message="processing failed: <script>alert(1)</script>"),
        SubRegionNight(row="row-2", sub_region="s1", status="ok", counts=(20, 5, 40), frames_processed=90,
                       frames_skipped=7, true_counts=(21, 5, 41)),
    ]
    history = [HistoryPoint(D - dt.timedelta(days=1), "row-1", "s1", (4, 2, 9)),
               HistoryPoint(D - dt.timedelta(days=1), "row-2", "s1", (22, 6, 30))]
    positions = [FruitPosition("row-1", "s1", 0.5 + i * 0.3, i % 3) for i in range(16)]
    return night(subs, history=history, positions=positions)


def test_pages_show_the_model_numbers_largest_first():
    pages = render_pages(build_context(sample()))
    assert set(pages) == {"index.html", "labour.html", "row-row-1.html", "row-row-2.html"}
    index = pages["index.html"]
    cells = cell_values(index, quality="all")
    assert cells[(("row", "row-1"),)] == 16 and cells[(("row", "row-2"),)] == 65
    assert cells[(("row", "all"),)] == 81
    red = cell_values(index, quality="red")
    assert red[(("row", "row-2"),)] == 40
    order = [d["row"] for d, _ in parse(index).cells if d.get("quality") == "all" and "gt" not in d]
    assert order == ["row-2", "row-1", "all"]  # largest first (row-2 has 65 fruit)
    text = visible_text(index)
    assert "1 failed" in text and "7 frames could not be read" in text
    assert "10.0 %" in text and "likely between" in text
    row1 = pages["row-row-1.html"]
    sub = cell_values(row1, row="row-1", sub_region="s1")
    assert sub[(("quality", "red"),)] == 12
    assert "FAILED" in visible_text(row1) and "not counted" in visible_text(row1)
    # change since the previous night, per quality
    change = cell_values(row1, row="row-1")
    assert change[(("change", "red"),)] == 3 and change[(("change", "green"),)] == -1


def test_html_is_self_contained_and_escaped():
    pages = render_pages(build_context(sample()))
    for name, html in pages.items():
        p = parse(html)
        for tag, attrs in p.tags:
            assert tag not in ("script", "link", "img", "iframe"), f"{name}: external or script tag {tag}"
            for key in ("src", "href"):
                v = attrs.get(key, "")
                assert not v.startswith(("http:", "https:", "//")), f"{name}: external reference {v}"
        assert "<script>alert" not in html and "&lt;script&gt;" in pages["row-row-1.html"]
        assert "Test &lt;Farm&gt;" in html
    # every inline SVG is well-formed XML
    for html in pages.values():
        start = 0
        while (i := html.find("<svg", start)) >= 0:
            j = html.index("</svg>", i) + len("</svg>")
            ET.fromstring(html[i:j])
            start = j


def test_not_measured_error_is_said_and_no_band_drawn():
    d = night([SubRegionNight(row="r1", sub_region="s1", status="ok", counts=(1, 2, 3))],
              models=(ModelInfo("oracle", "x", None, ""),))
    ctx = build_context(d)
    assert ctx.error_pct is None
    html = render_pages(ctx)["index.html"]
    assert "not measured" in visible_text(html)
    assert "likely between" not in html and "fill-opacity='0.12'" not in html


def test_csv_tables_match_the_model():
    tables = render_csv_tables(build_context(sample()))
    assert {"rows.csv", "sub_regions.csv", "history.csv", "labour.csv", "forecast.csv", "ripening.csv",
            "parameters.csv", "positions.csv", "ground_truth.csv", "models.csv"} <= set(tables)
    rows = list(csv.DictReader(io.StringIO(tables["rows.csv"])))
    assert [r["row"] for r in rows] == ["row-2", "row-1"]
    assert rows[1]["red"] == "12" and rows[1]["failed"] == "1" and rows[1]["change_red"] == "3"
    subs = list(csv.DictReader(io.StringIO(tables["sub_regions.csv"])))
    assert [(s["row"], s["sub_region"], s["status"]) for s in subs] == [
        ("row-1", "s1", "ok"), ("row-1", "s2", "failed"), ("row-2", "s1", "ok")]
    assert subs[1]["red"] == "" and "script" in subs[1]["note"]
    labour = list(csv.DictReader(io.StringIO(tables["labour.csv"])))
    assert labour[0]["row"] == "row-2" and labour[0]["red_fruit"] == "40"
    assert float(labour[0]["worker_hours"]) == pytest.approx(40 / 250)
    params = {r["parameter"]: r["value"] for r in csv.DictReader(io.StringIO(tables["parameters.csv"]))}
    assert params["shift_hours"] == "8.0" and params["days_to_ready.green"] == "14.0"
    gt = list(csv.DictReader(io.StringIO(tables["ground_truth.csv"])))
    combined = [g for g in gt if g["row"] == "Combined"]
    assert combined[0]["total"] == "81" and combined[1]["total"] == "84"


def test_markdown_summary_is_short_and_honest():
    md = render_markdown(build_context(sample()))
    assert md.startswith("# Test <Farm>: harvest report, night of Thursday 3 December 2026")
    assert "Partial night: 2 of 3 sub-regions were counted" in md
    assert "**52 red (harvest-ready) fruit**" in md
    assert "| row-2 | 20 | 5 | 40 | 65 |" in md
    assert len(md.splitlines()) < 30


def test_crop_with_two_classes_renders():
    q = QualityClasses(("unripe", "ripe"))
    d = night([SubRegionNight(row="r1", sub_region="s1", status="ok", counts=(5, 9))], qualities=q,
              labour=LabourConfig(days_to_ready={"unripe": 3}))
    pages = render_pages(build_context(d))
    assert cell_values(pages["index.html"], quality="ripe")[(("row", "r1"),)] == 9
    assert "green" not in visible_text(pages["index.html"]).lower()
    assert "days_to_ready.unripe" in visible_text(pages["labour.html"])
    typo = night([SubRegionNight(row="r1", sub_region="s1", status="ok", counts=(5, 9))], qualities=q,
                 labour=LabourConfig(days_to_ready={"unripe": 3, "unrpe": 2}))
    labour = visible_text(render_pages(build_context(typo))["labour.html"])
    assert "ripening times for unrpe, which is not a quality of this crop" in labour


def test_write_reports_replaces_a_night_atomically(tmp_path):
    first = write_reports(sample(), tmp_path, pdf_engine="none")
    assert first.out_dir == tmp_path / D.isoformat() and first.pdf_path is None
    assert first.index_html.is_file() and (first.out_dir / "csv" / "rows.csv").is_file()
    (first.out_dir / "stale.txt").write_text("old")
    second = write_reports(sample(), tmp_path, pdf_engine="none")
    assert not (second.out_dir / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock", D.isoformat()]  # no temp folders left behind
    assert second.markdown == second.markdown_path.read_text()


def test_model_card_lookup(tmp_path):
    (tmp_path / "parallel.json").write_text(json.dumps({"name": "parallel-rcnn", "version": "abc",
                                                        "validation": {"count_error_pct": 4.1}}))
    (tmp_path / "bad.json").write_text("{not json")
    info = model_info("parallel-rcnn", "abc", tmp_path)
    assert info.count_error_pct == pytest.approx(4.1) and info.source.endswith("parallel.json")
    other = model_info("parallel-rcnn", "zzz", tmp_path)
    assert other.count_error_pct == pytest.approx(4.1) and "measured for version abc" in other.source
    assert model_info("ground-truth-oracle", "", tmp_path).count_error_pct is None
    assert model_info("x", "", tmp_path / "nowhere").count_error_pct is None
    (tmp_path / "neg.json").write_text(json.dumps({"name": "neg", "count_error_pct": -1}))
    with pytest.raises(ValueError, match="neg.json"):
        model_info("neg", "", tmp_path)


def test_charts_escape_labels_and_handle_empty_input():
    svg = charts.stacked_bars(["a<b"], [(1, 2)], ["x&y", "z"], ["#000", "#111"], title="t")
    ET.fromstring(svg)
    assert "a&lt;b" in svg
    for s in (charts.stacked_bars([], [], ["x"], ["#000"], title="t"),
              charts.trend_chart([], [], ["x"], ["#000"], title="t"),
              charts.strip_chart(0.0, ["x"], ["#000"], [], [], title="t"),
              charts.bar_chart([], [], "#000", title="t", y_label="y")):
        ET.fromstring(s)
    assert len(set(charts.quality_colours(5))) == 5
    assert charts.nice_ticks(97) == [0, 20, 40, 60, 80, 100]


def test_strip_chart_counts_the_harvest_ready_lanes_per_stretch():
    pts = [(0.5, 0), (0.6, 1), (0.7, 2), (3.2, 0), (9.99, 1)]
    svg = charts.strip_chart(10.0, ["overripe", "ripe", "unripe"], ["#a00", "#c00", "#0a0"], pts,
                             [(5.0, 7.5, "s2 not counted")], title="t", bin_m=1.0, counted_lanes=(0, 1),
                             counted_label="ripe")
    ET.fromstring(svg)
    assert "<title>0-1 m: 2</title>" in svg and "<title>3-4 m: 1</title>" in svg and "<title>9-10 m: 1</title>" in svg
    assert svg.count("<circle") == 5 and "s2 not counted" in svg and "ripe fruit" in svg
