"""Reports from a small simulated track store: the numbers on the pages against SQL on the store."""

import csv
import datetime as dt
import io
import json
from collections import Counter

import pytest

from pepperq.cli import main as pepperq_main
from pepperq.config import FarmConfig
from pepperq.report import build_night_reports, load_night_data
from pepperq.store import TrackStore

from tests.report.html_cells import cell_values, visible_text
from tests.report.sim_store import START, SimFarm, write_captures, write_night

NIGHT1, NIGHT2, NIGHT3 = (START + dt.timedelta(days=i) for i in range(3))
FAILED = ("row-02", "sub-02")
SKIPPED = ("row-10", "sub-01")


@pytest.fixture(scope="module")
def farm_store(tmp_path_factory):
    """Three nights; the third is partial (one failed, one not captured, three corrupt frames)."""
    root = tmp_path_factory.mktemp("report-store")
    store = TrackStore(root / "store")
    captures = root / "captures"
    farm = SimFarm()
    snapshots = []
    for day in (NIGHT1, NIGHT2, NIGHT3):
        snapshots.append([(f.row, f.sub_region, f.quality) for f in farm.fruit])
        if day == NIGHT3:
            write_night(store, farm, day, failed=[FAILED], skip=[SKIPPED], frames_skipped={("row-01", "sub-01"): 3})
        else:
            write_night(store, farm, day)
        write_captures(captures, farm, day, truth_offset=1)
        farm.advance()
    models = root / "models"
    models.mkdir()
    (models / "sim.json").write_text(json.dumps({"name": "sim-model", "version": "v1", "count_error_pct": 8.0}))
    return store, captures, models, snapshots, root


@pytest.fixture(scope="module")
def night3(farm_store):
    store, captures, models, _, root = farm_store
    return build_night_reports(store, NIGHT3.isoformat(), root / "reports", captures=captures, models_dir=models,
                               pdf_engine="none")


def sql(store, text, params):
    return store.query(text, params).to_pylist()


def test_overview_counts_match_sql(farm_store, night3):
    store = farm_store[0]
    html = night3.index_html.read_text()
    expected = sql(store, "SELECT row, quality_name, count FROM quality_by_row_day WHERE date = ?", [NIGHT3])
    assert expected, "the simulated store must have counts"
    for r in expected:
        got = cell_values(html, row=r["row"], quality=r["quality_name"])
        assert got[()] == r["count"], r
    totals = sql(store, "SELECT row, sum(count) AS n FROM counts WHERE date = ? GROUP BY row", [NIGHT3])
    for r in totals:
        assert cell_values(html, row=r["row"], quality="all")[()] == r["n"]
    farm_total = sql(store, "SELECT sum(count) AS n FROM counts WHERE date = ?", [NIGHT3])[0]["n"]
    assert cell_values(html, row="all", quality="all")[()] == farm_total
    # The failed sub-region has no published counts, so it adds nothing.
    assert not sql(store, "SELECT * FROM counts WHERE date = ? AND row = ? AND sub_region = ?", [NIGHT3, *FAILED])


def test_row_pages_and_labour_match_sql(farm_store, night3):
    store = farm_store[0]
    rows = sql(store, "SELECT row, sub_region, quality_name, count FROM counts WHERE date = ?", [NIGHT3])
    for r in rows:
        page = (night3.out_dir / f"row-{r['row']}.html").read_text()
        assert cell_values(page, row=r["row"], sub_region=r["sub_region"], quality=r["quality_name"])[()] == r["count"]
    labour = (night3.out_dir / "labour.html").read_text()
    ready = sql(store, "SELECT row, sum(count) AS n FROM counts WHERE date = ? AND quality_name = 'red' GROUP BY row",
                [NIGHT3])
    for r in ready:
        assert cell_values(labour, row=r["row"], col="ready")[()] == r["n"]
        assert cell_values(labour, row=r["row"], col="hours")[()] == pytest.approx(int(r["n"]) / 250, abs=0.05)
    order = [row["row"] for row in csv.DictReader(io.StringIO((night3.out_dir / "csv" / "labour.csv").read_text()))]
    assert order == [r["row"] for r in sorted(ready, key=lambda r: -r["n"])]


def test_change_since_previous_night_matches_sql(farm_store, night3):
    store = farm_store[0]
    common = sql(store, """
        SELECT a.row, a.quality_name, sum(a.count - b.count) AS change
        FROM counts a JOIN counts b ON a.row = b.row AND a.sub_region = b.sub_region AND a.quality = b.quality
        WHERE a.date = ? AND b.date = ? GROUP BY ALL""", [NIGHT3, NIGHT2])
    for r in common:
        page = (night3.out_dir / f"row-{r['row']}.html").read_text()
        assert cell_values(page, row=r["row"], change=r["quality_name"])[()] == r["change"]
    index = night3.index_html.read_text()
    for r in common:
        if r["quality_name"] == "red":
            assert cell_values(index, row=r["row"], change="ready")[()] == r["change"]


def test_a_failed_rerun_keeps_the_earlier_counts_and_says_so(tmp_path):
    from tests.report.sim_store import _run_table
    from pepperq.store import new_run_id

    store = TrackStore(tmp_path / "store")
    farm = SimFarm(rows=("row-01",), sub_regions=("sub-01",))
    published = write_night(store, farm, NIGHT1)
    later = dt.datetime.combine(NIGHT1, dt.time(18, 0), tzinfo=dt.timezone.utc)
    store.record_attempt(NIGHT1, "row-01", "sub-01", _run_table(new_run_id(later), "failed", farm.qualities, 0,
                                                                  error="disk full", started=later))
    store.refresh_views()  # publishes the night's changed attempts, as the nightly flow does
    data = load_night_data(store, NIGHT1)
    (sub,) = data.sub_regions
    assert sub.status == "ok" and sub.counts == published[("row-01", "sub-01")]
    assert "a later re-run failed (disk full)" in sub.message


def test_partial_night_says_what_is_missing(night3):
    index = visible_text(night3.index_html.read_text())
    assert "Partial night: 4 of 6 sub-regions were counted (1 failed, 1 missing)" in index
    assert "3 frames could not be read" in index
    row2 = visible_text((night3.out_dir / "row-row-02.html").read_text())
    assert "sub-02: failed" in row2 and "detector ran out of memory" in row2
    row10 = visible_text((night3.out_dir / "row-row-10.html").read_text())
    assert "MISSING" in row10 and "captured but not processed" in row10
    md = night3.markdown
    assert "Partial night" in md and "| row-02 |" in md


def test_uncertainty_band_from_the_model_card(night3):
    text = visible_text(night3.index_html.read_text())
    assert "off by 8.0 % on average" in text and "likely between" in text
    assert "fill-opacity='0.12'" in night3.index_html.read_text()  # the band on the trend chart


def test_ground_truth_side_by_side(farm_store, night3):
    captures = farm_store[1]
    html = night3.index_html.read_text()
    truth = Counter()
    est = Counter()
    for sub in night3.data.sub_regions:
        if sub.status == "ok":
            doc = json.loads((captures / NIGHT3.isoformat() / sub.row / sub.sub_region / "ground_truth"
                              / "counts.json").read_text())
            truth[sub.row] += doc["total"]
            est[sub.row] += sum(sub.counts)
    for row, n in truth.items():
        assert cell_values(html, gt="true", row=row, quality="all")[()] == n
        assert cell_values(html, gt="est", row=row, quality="all")[()] == est[row]
    assert cell_values(html, gt="true", row="Combined", quality="all")[()] == sum(truth.values())
    assert "Estimated and true counts" in visible_text(html)


def test_positions_are_the_counted_tracks(farm_store, night3):
    store = farm_store[0]
    n = sql(store, "SELECT row, count(*) AS n FROM tracks JOIN runs USING (date, row, sub_region) "
                   "WHERE date = ? AND counted AND status = 'ok' GROUP BY row", [NIGHT3])
    positions = list(csv.DictReader(io.StringIO((night3.out_dir / "csv" / "positions.csv").read_text())))
    got = Counter(p["row"] for p in positions)
    assert got == {r["row"]: r["n"] for r in n}
    assert "Where the fruit are along the row" in (night3.out_dir / "row-row-01.html").read_text()


def test_ripening_transitions_match_the_simulated_fruit(farm_store, night3):
    """Fruit keep their place between nights, so matching by position finds each one again."""
    snapshots = farm_store[3]
    published = {
        NIGHT1: None, NIGHT2: None,
        NIGHT3: {(s.row, s.sub_region) for s in night3.data.sub_regions if s.status == "ok"},
    }
    watched, moved = Counter(), Counter()
    for i, later in ((0, NIGHT2), (1, NIGHT3)):
        keep = published[later]
        for (row, sr, q0), (_, _, q1) in zip(snapshots[i], snapshots[i + 1]):
            if keep is not None and (row, sr) not in keep:
                continue
            if q0 < 2:
                watched[q0] += 1
                moved[q0] += q1 > q0
    rip = night3.data.transitions
    seen = Counter()
    seen_moved = Counter()
    for t in rip:
        seen[t.from_quality] += t.fruit
        if t.to_quality > t.from_quality:
            seen_moved[t.from_quality] += t.fruit
    assert seen[0] == watched[0] and seen[1] == watched[1]
    assert seen_moved[0] == moved[0] and seen_moved[1] == moved[1]


def test_first_night_renders_and_says_so(farm_store):
    store, captures, models, _, root = farm_store
    res = build_night_reports(store, NIGHT1, root / "reports-first", captures=captures, models_dir=models,
                              pdf_engine="none")
    text = visible_text(res.index_html.read_text())
    assert "First night in the store" in text and "no previous night" in text
    assert "All 6 sub-regions of 3 rows were counted." in text
    assert not res.data.transitions


def test_empty_night_after_earlier_nights(farm_store):
    store, _, models, _, root = farm_store
    day = NIGHT3 + dt.timedelta(days=1)
    res = build_night_reports(store, day, root / "reports-empty", models_dir=models, pdf_engine="none")
    assert all(s.status == "missing" for s in res.data.sub_regions) and len(res.data.sub_regions) == 6
    # No run or attempt of the night: the report says there is no data (not a farm of zero fruit) and names
    # the sub-regions seen on earlier nights.
    text = visible_text(res.index_html.read_text())
    assert f"No data for night {day.isoformat()}" in text
    assert "Seen on earlier nights, missing this night (6)" in text and "no capture tonight" in text
    assert [p.name for p in res.pages] == ["index.html"] and res.csv_files == ()


def test_empty_store_renders(tmp_path):
    store = TrackStore(tmp_path / "store")
    store.refresh_views()
    res = build_night_reports(store, NIGHT1, tmp_path / "reports", pdf_engine="none")
    assert res.data.sub_regions == ()
    text = visible_text(res.index_html.read_text())
    assert f"No data for night {NIGHT1.isoformat()} in the store {store.root}" in text
    assert [p.name for p in res.pages] == ["index.html"]


def test_farm_config_sets_timezone_and_labour(farm_store):
    store, _, _, _, root = farm_store
    farm = FarmConfig(timezone="Europe/Amsterdam")
    data = load_night_data(store, NIGHT3, farm, now=dt.datetime(2026, 12, 3, 23, 30, tzinfo=dt.timezone.utc))
    from pepperq.report.render import build_context, render_pages

    html = render_pages(build_context(data))["index.html"]
    assert "Fri 4 Dec 2026, 00:30 CET" in visible_text(html)  # 23:30 UTC printed in farm time


def test_cli_writes_reports(farm_store, tmp_path, capsys):
    store = farm_store[0]
    farm_toml = tmp_path / "farm.toml"
    farm_toml.write_text('name = "Cli Farm"\n[labour]\nshift_hours = 6.0\n')
    code = pepperq_main(["report", "--date", NIGHT2.isoformat(), "--store", str(store.root), "--out",
                         str(tmp_path / "out"), "--farm-config", str(farm_toml), "--pdf", "none"])
    assert code == 0
    index = tmp_path / "out" / NIGHT2.isoformat() / "index.html"
    assert "Cli Farm" in index.read_text() and "6-hour shift" in visible_text(index.read_text())
    with pytest.raises(SystemExit):
        pepperq_main(["report", "--date", "2026-13-01", "--store", str(store.root)])
    assert pepperq_main(["report", "--date", NIGHT2.isoformat(), "--store", str(tmp_path / "nope")]) == 2
    assert "track store folder not found" in capsys.readouterr().err


def _modes(folder):
    """``{relative path: permission bits}`` of every file and folder under ``folder`` (itself as ``.``)."""
    import stat

    out = {".": stat.S_IMODE(folder.stat().st_mode)}
    out.update({str(p.relative_to(folder)): stat.S_IMODE(p.stat().st_mode) for p in folder.rglob("*")})
    return out


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_cli_reports_go_beside_the_store_or_to_reports_dir_with_one_mode(farm_store, tmp_path, umask):
    """``pepperq report`` writes where the nightly flow does (``<store>/reports/<date>/``) unless ``--reports-dir``;
    the PDF gets the same permissions as the HTML and CSV (0666 less the umask; folders 0777 less it)."""
    import os
    import shutil

    from tests.report.test_pdf import weasyprint_works

    engine = "weasyprint" if weasyprint_works() else ("chromium" if shutil.which("chromium") else None)
    if engine is None:
        pytest.skip("no PDF engine here (WeasyPrint / Chromium)")
    store = TrackStore(tmp_path / "store")
    shutil.copytree(farm_store[0].root, store.root)
    day = NIGHT2.isoformat()
    old = os.umask(umask)
    try:
        assert pepperq_main(["report", "--date", day, "--store", str(store.root), "--pdf", engine]) == 0
        assert pepperq_main(["report", "--date", day, "--store", str(store.root), "--pdf", engine,
                             "--reports-dir", str(tmp_path / "elsewhere")]) == 0
    finally:
        os.umask(old)
    for folder in (store.root / "reports" / day, tmp_path / "elsewhere" / day):
        modes = _modes(folder)
        assert {"index.html", "report.pdf", "summary.md", "csv"} <= set(modes), modes
        files = {p: m for p, m in modes.items() if (folder / p).is_file()}
        dirs = {p: m for p, m in modes.items() if (folder / p).is_dir()}
        assert set(files.values()) == {0o666 & ~umask}, {p: oct(m) for p, m in files.items()}
        assert set(dirs.values()) == {0o777 & ~umask}, {p: oct(m) for p, m in dirs.items()}
    assert not (tmp_path / "reports").exists() and not (tmp_path / "elsewhere" / "reports").exists()


def test_report_macros_are_defined_where_missing_and_left_where_the_connection_has_them(tmp_path):
    import duckdb

    from pepperq.report.queries import REPORT_QUERIES, _define_macros

    # A folder with only the report_counts file, so the other macros would fail to bind: only missing ones run.
    one = tmp_path / "sql"
    one.mkdir()
    (one / "report_counts.sql").write_text("CREATE OR REPLACE TEMP MACRO report_counts(a, b) AS TABLE SELECT 2 AS v;")
    con = duckdb.connect(":memory:")
    for name in REPORT_QUERIES:
        if name != "report_counts":
            con.execute(f"CREATE TEMP MACRO {name}(a) AS TABLE SELECT 1 AS v")
    _define_macros(con, one, missing_only=True)
    assert con.execute("SELECT v FROM report_counts(1, 2)").fetchall() == [(2,)]
    assert con.execute("SELECT v FROM report_positions(1)").fetchall() == [(1,)]  # kept, not re-read
    with pytest.raises(FileNotFoundError, match="report query file missing"):
        _define_macros(con, one)  # all of them: report_sub_regions.sql is not there
