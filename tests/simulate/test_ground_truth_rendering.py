"""Ground truth agrees with the rendered pixels, motion and days; spec validation; edge cases."""

from __future__ import annotations

import dataclasses
import datetime as dt

import cv2
import numpy as np
import pytest

from pepperq.capture.ground_truth import load_ground_truth
from pepperq.capture.manifest import load_manifest
from pepperq.simulate import FarmSpec, SubRegionScene, export_coco, iter_frames, simulate_farm
from pepperq.simulate.farm import LAYERS, fruit_population, fruit_state
from pepperq.simulate.render import focal_px

BASE = FarmSpec(
    seed=11,
    start_date=dt.date(2026, 10, 1),
    days=1,
    rows=("row-01",),
    sub_regions_per_row=1,
    frames_per_sub_region=16,
    speed_m_s=0.3,
    foliage=("sparse",),
    frame_size=(192, 144),
    fruit_per_m=40.0,
    quality_mix=(0.4, 0.2, 0.4),
)


def _truths(spec, **kw):
    return list(iter_frames(spec, spec.dates[0], spec.rows[0], 0, **kw))


def test_boxes_cover_fruit_coloured_pixels():
    """Inside a well-visible red fruit's box most pixels are red; inside a green one, green dominates red."""
    checked = {"red": 0, "green": 0}
    for _i, img, t in _truths(BASE, compress=False):
        b, g, r = (img[..., k].astype(int) for k in range(3))
        for (x1, y1, x2, y2), q, vf in zip(t.xyxy.astype(int), t.quality, t.visible_fraction):
            if vf < 0.9 or (x2 - x1) * (y2 - y1) < 30:
                continue
            sl = np.s_[y1:y2, x1:x2]
            if q == 2:
                assert ((r[sl] - g[sl]) > 40).mean() > 0.5
                checked["red"] += 1
            elif q == 0:
                assert ((g[sl] - r[sl]) > 0).mean() > 0.5
                checked["green"] += 1
    assert checked["red"] > 3 and checked["green"] > 3, checked


def test_visible_fraction_matches_pixels():
    for _i, _img, t in _truths(BASE, compress=False):
        area = (t.xyxy[:, 2] - t.xyxy[:, 0]) * (t.xyxy[:, 3] - t.xyxy[:, 1])
        assert (t.visible_px <= area + 1e-3).all()
        assert (t.visible_px >= 1).all()
    scene = SubRegionScene(BASE, "row-01", BASE.dates[0], 0)
    area_by_id = {f.fruit_id: f.area_px for f in scene.fruit}
    for _img, _d, t in scene.frames():
        for fid, vf, px in zip(t.fruit_id, t.visible_fraction, t.visible_px):
            assert vf == pytest.approx(px / area_by_id[int(fid)], rel=1e-6)


@pytest.mark.parametrize("direction", ["right_to_left", "left_to_right"], ids=["rtl", "ltr"])
def test_fruit_move_with_parallax_shift(direction):
    """A fully visible fruit moves by speed / fps * f / z px per frame, in the manifest's direction."""
    spec = dataclasses.replace(BASE, direction=direction, foliage=("sparse",))
    f = focal_px(spec.frame_size[0])
    z = dict(LAYERS)
    expected = {round(spec.step_m * f / z[n]) for n in ("fruit_back", "fruit_front")}
    expected |= {e + d for e in expected for d in (-1, 1)}
    last: dict[int, tuple[int, float]] = {}
    moves = []
    for i, _img, t in _truths(spec, compress=False):
        for fid, box, vf in zip(t.fruit_id.tolist(), t.xyxy, t.visible_fraction):
            if vf >= 0.999 and int(fid) in last and last[int(fid)][0] == i - 1:
                moves.append(box[0] - last[int(fid)][1])
            last[int(fid)] = (i, float(box[0])) if vf >= 0.999 else (-10, 0.0)
    assert len(moves) > 5
    sign = -1 if direction == "right_to_left" else 1
    assert all(int(round(sign * m)) in expected for m in moves), (moves, expected)


def test_fruit_persist_and_ripen_across_days():
    spec = dataclasses.replace(BASE, days=6)
    pop = fruit_population(spec, "row-01")
    states = [fruit_state(pop, d) for d in range(spec.days)]
    for a, b in zip(states, states[1:]):
        both = a.present & b.present
        assert (b.quality[both] >= a.quality[both]).all()  # green -> mixed -> red, never back
        assert both.sum() > 0.7 * a.present.sum()
        assert (a.present & ~b.present).any() or (b.quality[both] != a.quality[both]).any()
    harvested = states[0].present & ~states[-1].present
    assert (states[0].quality[harvested] == 2).all()  # only ripe fruit are picked
    assert len(np.unique(pop.fruit_id)) == len(pop.fruit_id)


def test_counts_change_between_nights(tmp_path):
    spec = dataclasses.replace(BASE, days=5, sub_regions_per_row=2, frames_per_sub_region=10, frame_size=(96, 72))
    refs = simulate_farm(tmp_path, spec)
    per_day = {}
    ids_per_day = {}
    for ref in refs:
        gt = load_ground_truth(ref.path, load_manifest(ref.path))
        c = per_day.setdefault(ref.date, {"green": 0, "mixed": 0, "red": 0})
        for k, v in gt.counts.items():
            c[k] += v
        ids_per_day.setdefault(ref.date, set()).update(gt.counted_ids)
    assert len({tuple(sorted(c.items())) for c in per_day.values()}) > 1
    days = sorted(ids_per_day)
    assert len(ids_per_day[days[0]] & ids_per_day[days[1]]) > 0  # same fruit, same id, next night


def test_dense_foliage_hides_more_fruit():
    def mean_vf(foliage):
        spec = dataclasses.replace(BASE, foliage=(foliage,), frames_per_sub_region=8)
        vfs = np.concatenate([t.visible_fraction for _i, _img, t in _truths(spec, compress=False)])
        return float(vfs.mean())

    assert mean_vf("dense") < mean_vf("sparse") - 0.05


def test_no_fruit_gives_empty_frames(tmp_path):
    spec = dataclasses.replace(BASE, fruit_per_m=0.0, frames_per_sub_region=4, frame_size=(64, 48))
    for _i, img, t in _truths(spec):
        assert img.shape == (48, 64, 3) and t.xyxy.shape == (0, 4) and t.fruit_id.shape == (0,)
    refs = simulate_farm(tmp_path / "cap", spec)
    gt = load_ground_truth(refs[0].path, load_manifest(refs[0].path))
    assert len(gt.frame) == 0 and gt.counts == {"green": 0, "mixed": 0, "red": 0}
    doc = export_coco(tmp_path / "cap", tmp_path / "coco", every_nth_frame=2)
    import json

    d = json.loads(doc.read_text())
    assert len(d["images"]) == 2 and d["annotations"] == []


def test_video_and_depth_outputs(tmp_path):
    spec = dataclasses.replace(BASE, output="video", write_depth=True, frames_per_sub_region=6, frame_size=(96, 72))
    ref = simulate_farm(tmp_path, spec)[0]
    m = load_manifest(ref.path)
    assert m.source_kind == "video" and m.depth_pattern
    cap = cv2.VideoCapture(str(ref.path / m.source_path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 6
    depth = cv2.imread(str(ref.path / m.depth_pattern.format(index=0)), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (72, 96)
    assert set(np.unique(depth)) <= {int(z * 1000) for _n, z in LAYERS}


@pytest.mark.parametrize(
    "change",
    [dict(days=0), dict(rows=("bad/row",)), dict(foliage=("jungle",)), dict(quality_mix=(1, 2)),
     dict(frame_size=(10, 10)), dict(direction="up"), dict(start_date=dt.date.today() + dt.timedelta(days=3)),
     dict(juvenile_frac=1.5), dict(speed_m_s=0.0)],
    ids=["days", "row", "foliage", "mix", "size", "direction", "future", "juvenile", "speed"],
)
def test_spec_rejects_bad_values(change):
    with pytest.raises(ValueError):
        dataclasses.replace(BASE, **change)


def test_unknown_row_or_sub_region():
    with pytest.raises(ValueError, match="row"):
        next(iter_frames(BASE, BASE.dates[0], "row-99", 0))
    with pytest.raises(ValueError, match="sub-region"):
        next(iter_frames(BASE, BASE.dates[0], "row-01", "sub-07"))
    with pytest.raises(ValueError, match="date"):
        next(iter_frames(BASE, dt.date(2020, 1, 1), "row-01", 0))


def test_more_nights_keep_the_same_fruit():
    short = fruit_population(dataclasses.replace(BASE, days=2), "row-01")
    long = fruit_population(dataclasses.replace(BASE, days=5), "row-01")
    assert np.array_equal(short.fruit_id, long.fruit_id) and np.array_equal(short.x_m, long.x_m)


def test_chunked_rendering_has_no_seams():
    """Strips built per chunk of frames give the same ground truth and identical pixels as one chunk."""
    spec = dataclasses.replace(BASE, foliage=("dense",), frames_per_sub_region=12)
    one = list(SubRegionScene(spec, "row-01", spec.dates[0], 0, chunk_frames=100).frames())
    many = list(SubRegionScene(spec, "row-01", spec.dates[0], 0, chunk_frames=5).frames())
    for (img_a, _da, ta), (img_b, _db, tb) in zip(one, many, strict=True):
        assert np.array_equal(ta.fruit_id, tb.fruit_id) and np.array_equal(ta.xyxy, tb.xyxy)
        np.testing.assert_allclose(ta.visible_fraction, tb.visible_fraction, atol=1e-6)
        assert np.array_equal(img_a, img_b)


def test_layers_move_with_parallax():
    """Per-frame image shift is largest for the near leaves and smallest for the background row."""
    scene = SubRegionScene(dataclasses.replace(BASE, frame_size=(640, 480), frames_per_sub_region=30), "row-01",
                           BASE.dates[0], 0)
    speed = {name: abs(np.diff(scene.offsets[name]).mean()) for name, _z in LAYERS}
    order = [name for name, _z in LAYERS]  # back to front
    assert all(speed[a] < speed[b] for a, b in zip(order, order[1:])), speed
    expected = BASE.step_m * focal_px(640) / dict(LAYERS)["fruit_front"]
    assert speed["fruit_front"] == pytest.approx(expected, rel=0.02)


def test_truth_matches_full_frame_recomputation():
    """Recompute visibility over whole frames from the layer strips: same pixels, boxes and fractions."""
    spec = dataclasses.replace(BASE, foliage=("dense",), frames_per_sub_region=10)
    scene = SubRegionScene(spec, "row-01", spec.dates[0], 0)
    truths = [t for _img, _d, t in scene.frames()]
    names = [n for n, _z in LAYERS]
    strips = {n: scene._build_strip(n, 0, scene.n_frames) for n in names}
    W, H = spec.frame_size
    area = np.array([f.area_px for f in scene.fruit])
    ids_all = np.array([f.fruit_id for f in scene.fruit])
    n_checked = 0
    for t in truths:
        i = t.index
        r0 = scene.margin + int(scene.dy[i])
        crop = {n: (strips[n], int(scene.offsets[n][i]) - strips[n].g0) for n in names}
        counts = np.zeros(len(scene.fruit) + 1, np.int64)
        boxes = {}
        for layer in ("fruit_back", "fruit_front"):
            st, c0 = crop[layer]
            ids = st.ids[r0 : r0 + H, c0 : c0 + W]
            trans = np.ones((H, W), np.float32)
            for nearer in names[names.index(layer) + 1 :]:
                sn, cn = crop[nearer]
                trans *= 1.0 - sn.alpha[r0 : r0 + H, cn : cn + W]
            vis = np.where(trans > 0.5, ids, 0)
            counts += np.bincount(vis.ravel(), minlength=len(counts))
            for k in np.unique(vis[vis > 0]):
                ys, xs = np.nonzero(vis == k)
                boxes[int(ids_all[k - 1])] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        seen = np.flatnonzero(counts[1:])
        assert sorted(ids_all[seen].tolist()) == sorted(t.fruit_id.tolist())
        for fid, box, vf, px in zip(t.fruit_id.tolist(), t.xyxy, t.visible_fraction, t.visible_px):
            k = int(np.flatnonzero(ids_all == fid)[0])
            assert px == counts[k + 1]
            assert vf == pytest.approx(counts[k + 1] / area[k], rel=1e-6)
            assert tuple(box.astype(int)) == boxes[fid]
            n_checked += 1
    assert n_checked > 10
