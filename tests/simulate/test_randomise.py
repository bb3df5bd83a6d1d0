"""Domain randomisation: off renders as before, on is reproducible and varies camera, greenhouse, leaves, fruit."""

from __future__ import annotations

import dataclasses
import datetime as dt

import cv2
import numpy as np
import pytest

from pepperq.simulate import FarmSpec, iter_frames, render_preview
from pepperq.simulate.randomise import (
    CameraLook,
    apply_camera_look,
    camera_look,
    glossy_fruit,
    greenhouse_clutter,
    vary_leaf,
)

SPEC = FarmSpec(seed=2, start_date=dt.date(2026, 11, 2), days=1, rows=("row-01",), sub_regions_per_row=1,
                frames_per_sub_region=2, frame_size=(160, 120), fruit_per_m=30.0)


def _frames(spec):
    return [(img, truth) for _, img, truth in iter_frames(spec, spec.dates[0], "row-01", 0)]


def test_randomised_farm_is_reproducible_and_differs_from_the_plain_one():
    plain = _frames(SPEC)
    rand = _frames(dataclasses.replace(SPEC, randomise=True))
    again = _frames(dataclasses.replace(SPEC, randomise=True))
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(rand, again))
    assert all(np.array_equal(a[1].xyxy, b[1].xyxy) for a, b in zip(rand, again))
    assert not np.array_equal(plain[0][0], rand[0][0])
    # The same fruit are there (randomisation changes looks, not the crop); holes and translucent backlit
    # leaves only ever uncover fruit, so every fruit visible without randomisation stays visible.
    for (_, a), (_, b) in zip(plain, rand):
        assert set(a.fruit_id.tolist()) <= set(b.fruit_id.tolist())
    assert len(rand[0][1].fruit_id) > 0


def test_randomise_must_be_a_bool():
    with pytest.raises(ValueError, match="randomise"):
        FarmSpec(randomise="yes")


def test_a_neutral_camera_keeps_the_image_and_gains_tint_it():
    yy, xx = np.mgrid[0:32, 0:48]
    img = np.stack([40 + 3 * xx, 60 + 4 * yy, 120 + xx + yy], axis=2).astype(np.uint8)  # smooth: JPEG keeps it
    neutral = CameraLook((1.0, 1.0, 1.0), 1.0, 1.0, 0.0, 0.0, 100)
    out = apply_camera_look(img, neutral, np.random.default_rng(0))
    assert np.abs(out.astype(int) - img).mean() < 2.0
    warm = dataclasses.replace(neutral, gains=(0.8, 1.0, 1.2))
    out = apply_camera_look(img, warm, np.random.default_rng(0)).reshape(-1, 3).mean(axis=0)
    base = img.reshape(-1, 3).mean(axis=0)
    assert out[0] < base[0] - 10 and out[2] > base[2] + 10
    dark = apply_camera_look(img, dataclasses.replace(neutral, gamma=1.4), np.random.default_rng(0))
    assert dark.mean() < img.mean() - 5


def test_camera_looks_vary_within_their_ranges():
    looks = [camera_look(np.random.default_rng(s)) for s in range(40)]
    assert all(0.85 <= g <= 1.15 for lk in looks for g in lk.gains)
    assert min(lk.exposure for lk in looks) < 0.85 < 1.25 < max(lk.exposure for lk in looks)
    assert {lk.blur_sigma > 0 for lk in looks} == {True, False}
    assert all(45 <= lk.jpeg_quality <= 95 for lk in looks)


def test_greenhouse_clutter_whitens_the_roof_and_floor():
    tile = np.full((100, 200, 3), 60.0, np.float32)
    greenhouse_clutter(tile, np.random.default_rng(1))
    assert tile[0].mean() > 200 and tile[-1].mean() > 150 and 55 <= np.median(tile[50]) <= 65


def test_leaf_variations_copy_and_change_the_leaf():
    color = np.full((40, 40, 3), (40, 110, 60), np.float32)
    alpha = np.ones((40, 40), np.float32)
    changed = 0
    for s in range(30):
        c, a = vary_leaf(color, alpha, np.random.default_rng(s))
        changed += not (np.array_equal(c, color) and np.array_equal(a, alpha))
        assert a.max() <= 1.0 and a.shape == alpha.shape
    assert (color == (40, 110, 60)).all() and (alpha == 1).all()  # inputs untouched
    assert 5 <= changed <= 28


def test_glossy_fruit_darkens_green_and_highlights_inside_the_mask_only():
    color = np.full((30, 30, 3), (50, 90, 60), np.float32)
    mask = np.zeros((30, 30), bool)
    mask[5:25, 5:25] = True
    out = glossy_fruit(color, mask, 0.0, np.random.default_rng(0))
    assert out[~mask].mean() < color[~mask].mean()  # darker green
    assert out[mask].max() > 200  # the specular spot
    red = glossy_fruit(np.full((30, 30, 3), (30, 30, 160), np.float32), mask, 1.0, np.random.default_rng(0))
    assert np.array_equal(red[~mask], np.full(((~mask).sum(), 3), (30, 30, 160), np.float32))


def test_contact_sheet_shows_reference_frames(tmp_path):
    ref = tmp_path / "ref"
    ref.mkdir()
    cv2.imwrite(str(ref / "real.png"), np.full((90, 160, 3), (0, 0, 255), np.uint8))
    png = render_preview(SPEC, tmp_path / "sheet.png", frames_per_capture=2, max_captures=1, tile_width=100,
                         reference=ref)
    sheet = cv2.imread(str(png))
    # Second sheet row, first tile: the red reference frame (below its caption bar).
    th = sheet.shape[0] // 2
    assert (sheet[th + 30 : th + 50, 10:90] == (0, 0, 255)).all()
    with pytest.raises(FileNotFoundError, match="no reference frames"):
        render_preview(SPEC, tmp_path / "s2.png", reference=tmp_path / "missing")
