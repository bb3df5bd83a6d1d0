"""The report pages in headless Chromium: they render without errors, and screenshots are taken.

Skips only when Chromium is absent (``make browser`` apt-installs the Debian ``chromium`` package).
Set ``PEPPERQ_SCREENSHOT_DIR`` to keep the screenshots for a look.
"""

import datetime as dt
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2
import pytest

from pepperq.report import build_night_reports
from pepperq.report.pdf import CHROMIUM_FLAGS, chromium_binary, html_to_pdf
from pepperq.store import TrackStore

from tests.report.sim_store import START, SimFarm, write_captures, write_night

CHROMIUM = chromium_binary()
pytestmark = [
    pytest.mark.skipif(
        CHROMIUM is None, reason="chromium not installed (Debian package 'chromium'; `make browser` installs it)"
    ),
    pytest.mark.slow,  # five Chromium launches: ~15-20 s on two shared cores
]


def run_chromium(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory(prefix="pepperq-test-chromium-") as profile:
        return subprocess.run([CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout_s, check=False)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("browser")
    store = TrackStore(root / "store")
    farm = SimFarm(rows=("row-01", "row-02"))
    for i in range(3):
        day = START + dt.timedelta(days=i)
        write_night(store, farm, day, failed=[("row-02", "sub-02")] if i == 2 else ())
        write_captures(root / "captures", farm, day)
        farm.advance()
    models = root / "models"
    models.mkdir()
    (models / "sim.json").write_text('{"name": "sim-model", "count_error_pct": 6.5}')
    return build_night_reports(store, START + dt.timedelta(days=2), root / "reports", captures=root / "captures",
                               models_dir=models, pdf_engine="none")


def test_pages_render_in_chromium_and_screenshots_are_not_blank(report, tmp_path):
    keep = os.environ.get("PEPPERQ_SCREENSHOT_DIR")
    for name in ("index.html", "labour.html", "row-row-02.html"):
        page = report.out_dir / name
        shot = tmp_path / (page.stem + ".png")
        proc = run_chromium("--hide-scrollbars", "--window-size=1000,1800", f"--screenshot={shot}", page.as_uri())
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "ERR_" not in proc.stderr and "Uncaught" not in proc.stderr, proc.stderr[-2000:]
        img = cv2.imread(str(shot))
        assert img is not None and img.shape[:2] == (1800, 1000), f"{shot}: no screenshot"
        assert img.std() > 20, f"{name}: the screenshot is nearly uniform (blank page?)"
        # Coloured pixels: the quality colours of the charts were drawn.
        b, g, r = (img[..., i].astype(int) for i in range(3))
        assert ((r - g > 60) & (r - b > 60)).sum() > 500, f"{name}: no red chart marks visible"
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, Path(keep) / shot.name)


def test_dom_after_rendering_has_the_charts_and_tables(report):
    proc = run_chromium("--dump-dom", report.index_html.as_uri())
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    assert dom.count("<svg") >= 2 and 'id="rows-table"' in dom
    assert "Partial night" in dom and "off by <strong>6.5 %</strong>" in dom


def test_chromium_prints_the_pdf_fallback(report, tmp_path):
    html = (report.out_dir / "index.html").read_text()
    engine = html_to_pdf(html, tmp_path / "r.pdf", engine="chromium")
    assert engine == "chromium"
    data = (tmp_path / "r.pdf").read_bytes()
    assert data.startswith(b"%PDF") and len(data) > 5000
