"""benchmarks/bench_laboro.py without the data: it skips cleanly; the model card's table comes from the results."""

import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_laboro", Path(__file__).resolve().parents[2] / "benchmarks" / "bench_laboro.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

ROW = {"backbone": "efficientnet_lite0_fpn", "frames": 10, "seed": 0, "recipe": "few-shot", "patience": 0,
       "max_minutes": 12.0, "steps": 130,
       "model": {"f1_equal_pr": 51.2, "best_f1": 52.0, "precision_recall_at_best": [60.0, 45.3],
                 "ripeness_accuracy": 83.4, "ripeness_mean_per_class": 80.0, "num_gt": 1076}}


def test_skips_cleanly_without_the_data(tmp_path, capsys):
    assert bench.main(["--data", str(tmp_path / "absent"), "--out", str(tmp_path / "r.json")]) == 0
    assert "skipped: no Laboro Tomato data" in capsys.readouterr().out
    assert not (tmp_path / "r.json").exists()


def test_card_table_is_rewritten_from_the_results(tmp_path):
    results = tmp_path / "laboro.json"
    results.write_text(json.dumps({"runs": [ROW, {**ROW, "recipe": "readme", "model": {**ROW["model"], "f1_equal_pr": 30.1}}]}))
    card = tmp_path / "card.md"
    card.write_text(f"# card\n{bench.CARD_START}\nold table\n{bench.CARD_END}\nafter\n")
    bench.write_card(results, card)
    text = card.read_text()
    assert "old table" not in text and text.endswith(f"{bench.CARD_END}\nafter\n")
    rows = [x for x in text.splitlines() if x.startswith("| efficientnet")]
    assert len(rows) == 2 and "| few-shot | 10 | 0 | 12 | 130 | model | 51.2 | 52.0 | 60.0 / 45.3 | 83.4 |" in rows[0]
    assert "| readme |" in rows[1] and "| 30.1 |" in rows[1]
    card.write_text("# no markers\n")
    with pytest.raises(ValueError, match="markers"):
        bench.write_card(results, card)
