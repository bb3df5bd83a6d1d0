"""The report's count error from this farm's hand counts (model version AND tracker settings), else the model
card's simulated figure, labelled as such (issue 17)."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import numpy as np
import pytest

from pepperq.config import TrackerConfig, settings_hash
from pepperq.report import build_night_reports, load_night_data
from pepperq.report.plan import count_band
from pepperq.store import TrackStore
from pepperq.store.hand_counts import import_hand_counts
from tests.report.html_cells import visible_text
from tests.report.sim_store import START, SimFarm, write_night

N1, N2, N3 = (START + dt.timedelta(days=i) for i in range(3))
OTHER_SETTINGS = json.dumps({"settings_source": "farm.toml", "min_score": 0.3})


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    """Nights 1-2 with the defaults (6 sub-regions each), night 3 with other tracker settings."""
    root = tmp_path_factory.mktemp("farm-validation")
    store = TrackStore(root / "store")
    farm = SimFarm()
    published = {}
    for day in (N1, N2, N3):
        params = OTHER_SETTINGS if day == N3 else json.dumps({"settings_source": "paper defaults"})
        published[day] = write_night(store, farm, day, tracker_params=params)
        farm.advance()
    models = root / "models"
    models.mkdir()
    (models / "sim.json").write_text(json.dumps({"name": "sim-model", "version": "v1", "count_error_pct": 8.0}))
    return root, store, models, published


def _hand_counts(path: Path, published, keys, deltas) -> Path:
    lines = ["date,row,sub_region,green,mixed,red,who,note"]
    for (day, row, sub), d in zip(keys, deltas):
        g, m, r = published[day][(row, sub)]
        lines.append(f"{day.isoformat()},{row},{sub},{g},{m},{r + d},scout,")
    path.write_text("\n".join(lines) + "\n")
    return path


def _keys(published, days):
    return [(day, row, sub) for day in days for (row, sub) in sorted(published[day])]


def test_band_from_the_farm_with_enough_sub_regions_else_simulated(farm, tmp_path) -> None:
    root, store, models, published = farm
    keys = _keys(published, (N1, N2))  # 12 sub-regions run with the default settings
    deltas = [2, -1, 0, 3, 1, -2, 0, 1, 2, -1, 0, 0]
    _hand_counts(tmp_path / "nine.csv", published, keys[:9], deltas[:9])
    import_hand_counts(tmp_path / "nine.csv", store)
    m = load_night_data(store, N2, models_dir=models).models[0]
    assert m.basis == "simulated" and m.count_error_pct == pytest.approx(8.0) and m.validated_sub_regions == 9
    assert m.settings == (settings_hash(TrackerConfig()),)
    out = build_night_reports(store, N2.isoformat(), root / "r1", models_dir=models, pdf_engine="none")
    text = visible_text(out.index_html.read_text())
    assert "simulated validation farms" in text and "9 of the 10 hand-counted sub-regions" in text

    _hand_counts(tmp_path / "ten.csv", published, keys[:10], deltas[:10])
    import_hand_counts(tmp_path / "ten.csv", store)
    data = load_night_data(store, N2, models_dir=models)
    m = data.models[0]
    # The estimates are the published counts; the hand counts add deltas to the red column.
    rel = [-100.0 * d / (sum(published[k[0]][k[1:]]) + d) for k, d in zip(keys[:10], deltas[:10])]
    assert m.basis == "farm" and m.validated_sub_regions == 10
    assert m.count_error_pct == pytest.approx(float(np.mean(np.abs(rel))))
    assert m.mean_error_pct == pytest.approx(float(np.mean(rel)))
    assert m.interval_pct[0] <= m.count_error_pct <= m.interval_pct[1]
    out = build_night_reports(store, N2.isoformat(), root / "r2", models_dir=models, pdf_engine="none")
    text = visible_text(out.index_html.read_text())
    assert "this farm's hand counts of 10 sub-regions" in text and "simulated" not in text
    total = sum(sum(c) for c in published[N2].values())
    lo, hi = count_band(total, m.count_error_pct)
    assert f"likely between {int(lo // 1)} and {int(-(-hi // 1))}" in text
    assert "on this farm's hand counts of 10 sub-regions" in out.markdown

    # Night 3 ran other tracker settings: the farm's figure is not theirs, so the card's simulated one is shown.
    m3 = load_night_data(store, N3, models_dir=models).models[0]
    assert m3.basis == "simulated" and m3.validated_sub_regions == 0 and m3.count_error_pct == pytest.approx(8.0)
    assert m3.settings != m.settings


def test_no_card_and_no_hand_counts_is_not_measured(farm) -> None:
    root, store, _, _ = farm
    m = load_night_data(store, N3, models_dir=root / "no-cards").models[0]
    assert m.count_error_pct is None and m.basis == ""


def test_a_store_without_the_hand_count_views_gives_no_validation() -> None:
    """A database refreshed before sql/03_hand_counts.sql existed: tonight's models, no farm figure, no error."""
    import duckdb

    from pepperq.report.farm_validation import farm_validation

    con = duckdb.connect(":memory:")
    con.execute("CREATE VIEW runs AS SELECT DATE '2026-12-01' AS date, 'ok' AS status, 'sim-model' AS model_name, "
                "'v1' AS model_version, '{}' AS tracker_params")
    found = farm_validation(con, dt.date(2026, 12, 1))
    assert list(found) == ["sim-model"] and found["sim-model"].summary is None
    assert farm_validation(con, dt.date(2026, 12, 2)) == {}
