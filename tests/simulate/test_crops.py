"""Crops as data: varieties' ripe colours, round truss tomatoes, and the farm config's crop/variety checks."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np
import pytest

from pepperq.simulate import FarmSpec, iter_frames
from pepperq.simulate.crops import CROPS, crop_spec
from pepperq.simulate.farm import fruit_population
from pepperq.simulate.render import _fruit_sprite

SMALL = dict(seed=5, start_date=dt.date(2026, 11, 2), days=1, rows=("row-01",), sub_regions_per_row=1,
             frames_per_sub_region=3, frame_size=(160, 120), fruit_per_m=30.0)


def _ripe_mean(crop: str, variety: str) -> np.ndarray:
    s = _fruit_sprite(1, 7, 60.0, 64.0, 1.0, False, 4, 0.0, crop, variety)
    return s.color[s.mask].mean(axis=0)  # BGR


def test_unknown_crop_or_variety_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown crop 'cucumber'"):
        crop_spec("cucumber")
    with pytest.raises(ValueError, match=r"FarmSpec.crop/variety: crop 'pepper' has no variety 'purple'"):
        FarmSpec(crop="pepper", variety="purple")
    with pytest.raises(ValueError, match="unknown crop"):
        FarmSpec(crop="melon")


@pytest.mark.parametrize("crop", sorted(CROPS))
def test_each_variety_ripens_to_its_own_colour(crop):
    for name in CROPS[crop].varieties:
        b, g, r = _ripe_mean(crop, name)
        if name == "red":
            assert r > 2.5 * g and r > 2.5 * b, (crop, name, (b, g, r))
        elif name == "yellow":
            assert r > 1.5 * b and g > 1.5 * b and g > 0.6 * r, (crop, name, (b, g, r))
        elif name == "orange":
            assert r > 1.5 * g > 1.5 * b, (crop, name, (b, g, r))
    # Unripe fruit are green whatever the variety: the stage, not the hue, is the quality class.
    s = _fruit_sprite(1, 7, 60.0, 64.0, 0.0, False, 4, 0.0, crop, list(CROPS[crop].varieties)[-1])
    b, g, r = s.color[s.mask].mean(axis=0)
    assert g > r and g > b


def test_red_pepper_is_the_original_sprite():
    a = _fruit_sprite(1, 7, 60.0, 64.0, 0.6, False, 4, 3.0)
    b = _fruit_sprite.__wrapped__(1, 7, 60.0, 64.0, 0.6, False, 4, 3.0, "pepper", "red")
    assert np.array_equal(a.color, b.color) and np.array_equal(a.mask, b.mask)


def test_tomatoes_hang_in_trusses_with_tomato_sizes():
    spec = FarmSpec(**SMALL, crop="tomato")
    pop = fruit_population(spec, "row-01")
    lo, hi = CROPS["tomato"].width_m
    assert len(pop.width_m) > 10 and (pop.width_m >= lo).all() and (pop.width_m <= hi).all()
    xy = np.stack([pop.x_m, pop.y_m], axis=1)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 9
    # Truss neighbours are about a fruit apart; lone peppers of the same farm are much farther.
    assert np.median(d.min(axis=1)) < 0.08
    pep = fruit_population(dataclasses.replace(spec, crop="pepper"), "row-01")
    pxy = np.stack([pep.x_m, pep.y_m], axis=1)
    pd = np.linalg.norm(pxy[:, None] - pxy[None], axis=2) + np.eye(len(pxy)) * 9
    assert np.median(d.min(axis=1)) < np.median(pd.min(axis=1))


def test_a_yellow_tomato_farm_renders_frames_with_truth():
    spec = FarmSpec(**SMALL, crop="tomato", variety="yellow")
    frames = list(iter_frames(spec, spec.dates[0], "row-01", 0))
    assert len(frames) == 3
    _, img, truth = frames[1]
    assert img.shape == (120, 160, 3) and len(truth.xyxy) > 0


def _outline_radii(mask: np.ndarray) -> np.ndarray:
    """Distance from the mask's centroid to its boundary, at 360 angles (the outline's shape)."""
    ys, xs = np.nonzero(mask)
    cy, cx = ys.mean(), xs.mean()
    edge = mask & ~np.pad(mask, 1)[2:, 1:-1] | mask & ~np.pad(mask, 1)[:-2, 1:-1] \
        | mask & ~np.pad(mask, 1)[1:-1, 2:] | mask & ~np.pad(mask, 1)[1:-1, :-2]
    ey, ex = np.nonzero(edge)
    ang = np.degrees(np.arctan2(ey - cy, ex - cx)).astype(int) % 360
    r = np.hypot(ey - cy, ex - cx)
    return np.array([r[ang == a].max() for a in range(360) if (ang == a).any()])


def test_a_beefsteak_is_large_ribbed_and_hangs_in_small_trusses():
    beef, tomato = CROPS["beefsteak"], CROPS["tomato"]
    assert beef.width_m[0] > tomato.width_m[1] * 1.05 and beef.truss_size[1] <= 3 and beef.ribs[0] >= 3
    # The ribbed outline wobbles around its ellipse: compare the high-frequency part of the radius profile.
    wobble = {}
    for crop in ("tomato", "beefsteak"):
        s = _fruit_sprite(1, 7, 120.0, 100.0, 1.0, False, 4, 0.0, crop, "red")
        r = _outline_radii(s.mask)
        # The ellipse, from the profile's lowest harmonics (a rib every 40-72 degrees is well above them).
        spectrum = np.fft.rfft(r)
        spectrum[4:] = 0
        smooth = np.fft.irfft(spectrum, n=r.size)
        wobble[crop] = float(np.abs(r - smooth).mean())
    assert wobble["beefsteak"] > 1.6 * wobble["tomato"], wobble  # measured 0.58 against 0.27 px
    pop = fruit_population(FarmSpec(**SMALL, crop="beefsteak"), "row-01")
    assert (pop.width_m >= beef.width_m[0]).all() and (pop.width_m <= beef.width_m[1]).all()


def test_ribs_must_be_none_or_a_range_of_at_least_three():
    with pytest.raises(ValueError, match="ribs"):
        dataclasses.replace(CROPS["tomato"], ribs=(2, 5))
    with pytest.raises(ValueError, match="ribs"):
        dataclasses.replace(CROPS["tomato"], ribs=(8, 5))
