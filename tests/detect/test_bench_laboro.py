"""benchmarks/bench_laboro.py without the data: it skips cleanly; the model card's table comes from the results."""

import argparse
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
    card.write_text(f"# card\n{bench.CARD_START}\nold table\n{bench.CARD_END}\nmiddle\n"
                    f"{bench.CURVE_START}\nold curve\n{bench.CURVE_END}\nafter\n")
    bench.write_card(results, card)
    text = card.read_text()
    assert "old table" not in text and "old curve" not in text and text.endswith(f"{bench.CURVE_END}\nafter\n")
    assert f"{bench.CARD_END}\nmiddle\n{bench.CURVE_START}" in text
    rows = [x for x in text.splitlines() if x.startswith("| efficientnet")]
    assert len(rows) == 2 and ("| few-shot | 10 | first | 0 | 12 | 130 | model | test split | 51.2 | 52.0 "
                               "| 60.0 / 45.3 | 83.4 |") in rows[0]
    assert "| readme |" in rows[1] and "| 30.1 |" in rows[1]
    card.write_text("# no markers\n")
    with pytest.raises(ValueError, match="markers"):
        bench.write_card(results, card)


def test_learning_curve_has_a_column_per_frame_count_and_a_row_per_backbone_recipe_seed():
    def run(frames, f1, seed=0, recipe="few-shot_1500", pick="random"):
        return {**ROW, "frames": frames, "seed": seed, "recipe": recipe, "pick": pick,
                "model": {**ROW["model"], "best_f1": f1, "ripeness_accuracy": 90.0}}

    doc = {"runs": [run(25, 60.0), run(5, 40.0), run("all", 70.0), run(10, 50.0, seed=1),
                    run(10, 99.9, pick="first")]}  # first-N runs are not on the curve
    lines = bench.curve_table(doc).splitlines()
    assert lines[0] == "| backbone | recipe | seed | scored on | 5 frames | 10 frames | 25 frames | all frames |"
    assert lines[2] == ("| efficientnet_lite0_fpn | few-shot_1500 | 0 | test split | 40.0 / 90.0 % (130) |  "
                        "| 60.0 / 90.0 % (130) | 70.0 / 90.0 % (130) |")
    assert lines[3] == "| efficientnet_lite0_fpn | few-shot_1500 | 1 | test split |  | 50.0 / 90.0 % (130) |  |  |"
    assert len(lines) == 4
    # A run scored on the held-out train images is a row of its own, never mixed into the test-split row.
    doc["runs"].append({**run(10, 77.0), "eval": "holdout"})
    lines = bench.curve_table(doc).splitlines()
    assert len(lines) == 5 and lines[2].startswith("| efficientnet_lite0_fpn | few-shot_1500 | 0 | 49 held-out train")
    assert "| 77.0 / 90.0 % (130) |" in lines[2] and "77.0" not in lines[3]


def _ordered_split(tmp_path, n=40):
    """A train split ordered by scene, as Laboro's is: the first half one kind of fruit, the second another."""
    images = [{"id": i + 1, "file_name": f"IMG_{i:04d}.jpg", "width": 768, "height": 1024} for i in range(n)]
    anns = [{"id": i + 1, "image_id": i + 1, "category_id": 1 if i < n // 2 else 2, "bbox": [10, 10, 50, 50],
             "area": 2500, "iscrowd": 0} for i in range(n)]
    split = tmp_path / "train"
    split.mkdir()
    (split / "annotations.json").write_text(json.dumps({
        "images": images[::-1], "annotations": anns,  # file order is not id order
        "categories": [{"id": 1, "name": "b_green"}, {"id": 2, "name": "l_green"}]}))
    return split


def test_training_frames_are_a_seeded_sample_of_the_whole_split(tmp_path):
    split = _ordered_split(tmp_path)
    path, names = bench.subset(split, 10, tmp_path / "s0.json", "random", seed=0)
    doc = json.loads(path.read_text())
    assert len(doc["images"]) == 10 and len(names) == 10 and names == [im["file_name"] for im in doc["images"]]
    assert [im["id"] for im in doc["images"]] == sorted(im["id"] for im in doc["images"])
    assert {a["category_id"] for a in doc["annotations"]} == {1, 2}  # both halves of the split
    assert {a["image_id"] for a in doc["annotations"]} == {im["id"] for im in doc["images"]}
    assert bench.subset(split, 10, tmp_path / "again.json", "random", seed=0)[1] == names
    assert bench.subset(split, 10, tmp_path / "s1.json", "random", seed=1)[1] != names
    # The earlier pick, kept for reproducing the earlier rows: the first 10 by id, all of the first kind.
    path, first = bench.subset(split, 10, tmp_path / "first.json", "first")
    assert first == [f"IMG_{i:04d}.jpg" for i in range(10)]
    assert {a["category_id"] for a in json.loads(path.read_text())["annotations"]} == {1}
    assert len(bench.subset(split, None, tmp_path / "all.json")[1]) == 40
    with pytest.raises(ValueError, match="pick"):
        bench.subset(split, 10, tmp_path / "x.json", "last")


def test_held_out_images_are_fixed_and_never_picked_for_training(tmp_path):
    split = _ordered_split(tmp_path)
    held = bench.holdout_ids(split, 15, seed=0)
    assert len(held) == 15 and held == bench.holdout_ids(split, 15, seed=0) != bench.holdout_ids(split, 15, seed=1)
    assert {im_id for im_id in held if im_id <= 20} and {im_id for im_id in held if im_id > 20}  # both scenes
    for seed in range(5):  # any training sample, any size up to the rest of the split
        path, _ = bench.subset(split, 25, tmp_path / f"t{seed}.json", "random", seed, exclude=held)
        picked = {im["id"] for im in json.loads(path.read_text())["images"]}
        assert len(picked) == 25 and not picked & held
    path, names = bench.subset(split, None, tmp_path / "held.json", only=held)
    doc = json.loads(path.read_text())
    assert {im["id"] for im in doc["images"]} == held == {a["image_id"] for a in doc["annotations"]}
    with pytest.raises(ValueError, match="15 held out"):
        bench.subset(split, 26, tmp_path / "x.json", "random", 0, exclude=held)
    with pytest.raises(ValueError, match="cannot hold out 40 of 40"):
        bench.holdout_ids(split, 40)


def test_a_run_is_scored_on_the_held_out_images_and_on_the_test_split(tmp_path):
    split = _ordered_split(tmp_path, n=bench.HOLDOUT_IMAGES + 20)
    data = tmp_path
    (data / "test").mkdir()
    sets = bench.eval_sets(data, tmp_path, "holdout")
    assert set(sets) == {"model", "model_on_test_split"}
    coco, images = sets["model"]
    assert images == split / "images"
    assert {im["id"] for im in json.loads(coco.read_text())["images"]} == bench.holdout_ids(split)
    assert sets["model_on_test_split"] == (data / "test" / "annotations.json", data / "test" / "images")
    assert bench.eval_sets(data, tmp_path, "test") == {"model": sets["model_on_test_split"]}


def test_rows_before_the_pick_option_are_first_n_rows():
    old = {k: v for k, v in ROW.items()}
    assert bench._key(old) == bench._key({**ROW, "pick": "first", "threads": 1})
    assert bench._key(old) != bench._key({**ROW, "pick": "random", "threads": 1})
    # Rows written before the --eval option were scored on the test split.
    assert bench._key(old) == bench._key({**ROW, "pick": "first", "eval": "test"})
    assert bench._key(old) != bench._key({**ROW, "pick": "first", "eval": "holdout"})


def test_backbone_entries_become_train_options():
    assert bench._start("shipped") == ["--init"]
    assert bench._start("init:/m/tomato.safetensors") == ["--init", "/m/tomato.safetensors"]
    assert bench._start("efficientnet_lite0_fpn") == ["--backbone", "efficientnet_lite0_fpn"]


def test_scores_are_percent_with_ripeness_from_the_confusion_counts(tmp_path):
    res = {"num_gt": 10, "detection": {"0.4": {"f1_equal_pr": {"f1": 0.5}, "best_f1": {"f1": 0.55, "precision": 0.6,
                                                                                          "recall": 0.5}}},
           "quality": {"confusion_counts": [[3, 1], [0, 4]], "matched": 8, "average_accuracy": 87.5}}
    (tmp_path / "results.json").write_text(json.dumps(res))
    assert bench.scores(tmp_path / "results.json") == {
        "f1_equal_pr": 50.0, "best_f1": 55.0, "precision_recall_at_best": [60.0, 50.0], "ripeness_accuracy": 87.5,
        "ripeness_mean_per_class": 87.5, "num_gt": 10}


def test_transfer_bench_skips_cleanly_without_the_data(tmp_path, capsys):
    transfer = _transfer()
    out = tmp_path / "t.json"
    assert transfer.main(["--data", str(tmp_path / "absent"), "--out", str(out)]) == 0
    assert "skipped" in capsys.readouterr().out and not out.exists()


def _transfer():
    spec = importlib.util.spec_from_file_location(
        "bench_laboro_transfer", Path(__file__).resolve().parents[2] / "benchmarks" / "bench_laboro_transfer.py")
    transfer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(transfer)
    return transfer


def test_transfer_reuses_a_work_folder_only_with_the_settings_that_made_it(tmp_path):
    transfer = _transfer()
    made = {"simulate": ["--seed", "3001"], "train": ["--max-steps", "2000"]}
    transfer._check_reuse(tmp_path, made)  # new folder: settings recorded
    (tmp_path / "coco").mkdir()
    (tmp_path / "coco" / "annotations.json").write_text("{}")
    transfer._check_reuse(tmp_path, made)  # same settings: reused
    transfer._check_reuse(tmp_path, {**made, "train": ["--max-steps", "500"]})  # no model yet: training is redone
    with pytest.raises(SystemExit, match="other simulate settings"):
        transfer._check_reuse(tmp_path, {**made, "simulate": ["--seed", "1"]})
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "model.safetensors").write_text("")
    with pytest.raises(SystemExit, match="other train settings"):
        transfer._check_reuse(tmp_path, made)  # the model was made with --max-steps 500 (recorded above)


def test_bad_frame_counts_and_init_models_with_one_name(tmp_path):
    split = _ordered_split(tmp_path)
    for n in (0, -3, 41):
        with pytest.raises(ValueError, match="give 1-40"):
            bench.subset(split, n, tmp_path / "x.json")
    assert bench._run_name("init:/a/model.safetensors") != bench._run_name("init:/b/model.safetensors")
    assert bench._run_name("shipped") == "shipped"


def test_a_negative_seed_is_refused_before_any_work(tmp_path, capsys):
    for flag in ("--holdout-seed", "--seeds"):
        with pytest.raises(SystemExit):
            bench.main(["--data", str(tmp_path), flag, "-1", "--out", str(tmp_path / "r.json")])
        assert "must be >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_transfer_extra_crop_farm_has_its_own_seed_and_crop():
    transfer = _transfer()
    args = argparse.Namespace(sim_seed=3001, rows=3, sub_regions=4, days=2, frames=120, quality_mix="0.5,0.2,0.3",
                              fruit_per_m=24.0, foliage="sparse", coco_every=4, randomise=True, zoom="0.8,2.2")
    first, extra = transfer.simulate_args(args), transfer.simulate_args(args, "beefsteak", 1)
    assert first[first.index("--crop") + 1] == "tomato" and extra[extra.index("--crop") + 1] == "beefsteak"
    assert first[first.index("--seed") + 1] == "3001" and extra[extra.index("--seed") + 1] == "3002"
    assert first[first.index("--zoom") + 1] == extra[extra.index("--zoom") + 1] == "0.8,2.2"


@pytest.mark.parametrize("flag, bad", [("--zoom", "0,1"), ("--zoom", "6"), ("--zoom", "nan"), ("--scale-jitter", "2,1"),
                                       ("--scale-jitter", ""), ("--extra-crop", "melon")])
def test_transfer_refuses_bad_farm_and_training_options_before_any_work(tmp_path, capsys, flag, bad):
    transfer = _transfer()
    out = tmp_path / "t.json"
    with pytest.raises(SystemExit) as exc:
        transfer.main(["--data", str(tmp_path), "--work", str(tmp_path / "w"), "--out", str(out), flag, bad])
    assert exc.value.code == 2 and flag in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "w").exists()
