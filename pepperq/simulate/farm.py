"""The simulated crop: fruit and leaves along each row, in metres, persistent across days.

A row's plants stand every 0.25 m (the paper's spacing). Each fruit has a fixed position, size, shape
and an *age* in days; its age on capture day ``d`` is ``age0 + d``. The life cycle (days since fruit set):

    [0, 12) juvenile (small, green) -> [12, 30) green -> [30, 33) mixed (turning) -> [33, 39) red
    -> harvested (gone) at 39

so from one night to the next some green fruit turn, mixed fruit go red and ripe red fruit are picked,
and newly set juvenile fruit appear. On the first day the mature fruit follow ``quality_mix`` and a
share ``juvenile_frac`` of all fruit present are juvenile. ``fruit_id`` is unique within the farm and the
same fruit keeps its id on every day.

Leaves persist too; each has a removal rank, and a ``sparse`` day keeps only the lowest-ranked ones
(the paper's Thursday, leaves removed to facilitate harvesting).
"""

from __future__ import annotations

import datetime as dt
import functools
from dataclasses import dataclass

import numpy as np

from pepperq.simulate.crops import crop_spec
from pepperq.simulate.spec import FarmSpec, rng_for

__all__ = [
    "PLANT_SPACING_M",
    "QUALITY_NAMES",
    "FruitPopulation",
    "LeafPopulation",
    "fruit_population",
    "leaf_population",
    "fruit_state",
]

PLANT_SPACING_M = 0.25
QUALITY_NAMES = ("green", "mixed", "red")
JUVENILE_END_D = 12.0
GREEN_END_D = 30.0
MIXED_END_D = 33.0
RED_END_D = 39.0  # harvested after this age
NEW_FRUIT_HORIZON_D = 64
_PHASES = ((JUVENILE_END_D, GREEN_END_D), (GREEN_END_D, MIXED_END_D), (MIXED_END_D, RED_END_D))
#: Vertical extent (m, + downwards from the camera axis) where fruit hang.
FRUIT_Y_RANGE_M = (-0.26, 0.26)
#: Extra row length (m) simulated beyond both ends so the first and last frames are full.
ROW_MARGIN_M = 1.0
#: Layers (name, distance from the camera in m) from back to front. Rows are 1.45 m apart, so the
#: next row's plants stand behind the near row's leaf wall.
LAYERS = (("background", 1.9), ("wall", 0.62), ("fruit_back", 0.48), ("fruit_front", 0.38), ("front", 0.28))
FRUIT_LAYERS = ("fruit_back", "fruit_front")
#: Leaves per metre of row inside the field of view, per layer, on a dense day.
LEAVES_PER_M = {"wall": 140.0, "fruit_back": 70.0, "fruit_front": 55.0, "front": 26.0}
#: Share of each layer's leaves kept per foliage level (leaf removal strips the near layers most).
LEAF_KEEP = {
    "dense": {"wall": 1.0, "fruit_back": 1.0, "fruit_front": 1.0, "front": 1.0},
    "medium": {"wall": 0.85, "fruit_back": 0.65, "fruit_front": 0.5, "front": 0.4},
    "sparse": {"wall": 0.6, "fruit_back": 0.35, "fruit_front": 0.2, "front": 0.1},
}


@dataclass(frozen=True)
class FruitPopulation:
    """All fruit of one row (arrays of length F)."""

    fruit_id: np.ndarray  # (F,) int64, unique within the farm
    x_m: np.ndarray  # (F,) along the row
    y_m: np.ndarray  # (F,) vertical, + down from the camera axis
    layer: np.ndarray  # (F,) int8: 0 fruit_back, 1 fruit_front
    width_m: np.ndarray  # (F,) mature body width
    aspect: np.ndarray  # (F,) height / width
    age0_d: np.ndarray  # (F,) age on the first day (negative: not yet set)
    lobes: np.ndarray  # (F,) int8 3 or 4
    tilt_deg: np.ndarray  # (F,)
    turn_jitter: np.ndarray  # (F,) per-fruit shift of the ripening clock (days)


@dataclass(frozen=True)
class LeafPopulation:
    """All leaves of one row and layer (arrays of length L)."""

    x_m: np.ndarray
    y_m: np.ndarray
    length_m: np.ndarray
    angle_deg: np.ndarray
    flip: np.ndarray  # bool
    sprite: np.ndarray  # int index into the leaf bank
    tint: np.ndarray  # (L, 3) BGR gain
    removal_rank: np.ndarray  # uniform 0..1: kept on a day when rank < keep share
    in_front_of_fruit: np.ndarray  # bool, only meaningful in fruit layers


def row_vigour(spec: FarmSpec, row: str) -> float:
    """A row's vigour factor in [0.8, 1.2] (deterministic from the seed and row name)."""
    return float(rng_for(spec.seed, "row-vigour", row).uniform(0.8, 1.2))


def _row_index(spec: FarmSpec, row: str) -> int:
    try:
        return spec.rows.index(row)
    except ValueError:
        raise ValueError(f"row {row!r} is not in the farm's rows {list(spec.rows)}") from None


@functools.lru_cache(maxsize=64)
def fruit_population(spec: FarmSpec, row: str) -> FruitPopulation:
    """The fruit of ``row`` (deterministic from ``spec.seed`` and the row name, not from the date)."""
    ri = _row_index(spec, row)
    rng = rng_for(spec.seed, "fruit", row)
    x_lo, x_hi = -ROW_MARGIN_M, spec.row_length_m + ROW_MARGIN_M
    span = x_hi - x_lo
    # Rows differ in vigour (fruit load and leafiness), so row-level reports are not all alike.
    n_now = int(rng.poisson(spec.fruit_per_m * row_vigour(spec, row) * span))
    # Newly set fruit keep the juvenile share roughly steady. They are drawn for a fixed horizon, so a farm
    # simulated for more nights keeps the same fruit on its first nights.
    horizon = max(NEW_FRUIT_HORIZON_D, spec.days)
    n_new = int(rng.poisson(spec.fruit_per_m * span * spec.juvenile_frac * horizon / JUVENILE_END_D))
    n = n_now + n_new
    juvenile = rng.random(n_now) < spec.juvenile_frac
    quality = rng.choice(3, size=n_now, p=np.asarray(spec.quality_mix))
    lo = np.array([p[0] for p in _PHASES])[quality]
    hi = np.array([p[1] for p in _PHASES])[quality]
    age_mature = lo + rng.random(n_now) * (hi - lo)
    age_juv = rng.random(n_now) * JUVENILE_END_D
    age_now = np.where(juvenile, age_juv, age_mature)
    age_new = -rng.random(n_new) * horizon
    age0 = np.concatenate([age_now, age_new])
    # Fruit hang near the plants' stems, spread along and up the row, not on top of each other.
    plants = np.arange(np.floor(x_lo / PLANT_SPACING_M), np.ceil(x_hi / PLANT_SPACING_M)) * PLANT_SPACING_M
    plants = plants + PLANT_SPACING_M / 2
    crop = crop_spec(spec.crop)
    width = rng.uniform(*crop.width_m, n)
    layer = (rng.random(n) < 0.5).astype(np.int8)
    xs = np.empty(n)
    ys = np.empty(n)
    if crop.truss_size[1] > 1:
        _place_trusses(rng, crop.truss_size, plants, width, layer, xs, ys)
    for i in range(n if crop.truss_size[1] == 1 else 0):
        for _attempt in range(12):
            x = rng.choice(plants) + rng.normal(0, 0.07)
            y = rng.uniform(*FRUIT_Y_RANGE_M)
            same = layer[:i] == layer[i]
            d = np.hypot(xs[:i][same] - x, ys[:i][same] - y)
            if not d.size or d.min() > 0.6 * (width[i] + width[:i][same][d.argmin()]) * 0.9:
                break
        xs[i], ys[i] = x, y
    order = np.argsort(xs, kind="stable")
    ids = (ri + 1) * 1_000_000 + np.arange(n, dtype=np.int64)
    return FruitPopulation(
        fruit_id=ids,
        x_m=xs[order],
        y_m=ys[order],
        layer=layer[order],
        width_m=width[order],
        aspect=rng.uniform(*crop.aspect, n)[order],
        age0_d=age0[order],
        lobes=rng.choice(np.array([3, 4], np.int8), n)[order],
        tilt_deg=rng.normal(0, 7, n)[order],
        turn_jitter=rng.uniform(0, 1, n)[order],
    )


def _place_trusses(rng: np.random.Generator, truss_size: tuple[int, int], plants: np.ndarray, width: np.ndarray,
                   layer: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> None:
    """Fill ``xs``/``ys`` with fruit hanging in trusses (tomato): a truss at a plant, its fruit packed round
    the truss's point, each fruit a body width or so from the next, as on a real truss."""
    i, n = 0, len(xs)
    while i < n:
        k = min(int(rng.integers(truss_size[0], truss_size[1] + 1)), n - i)
        x0, y0 = rng.choice(plants) + rng.normal(0, 0.05), rng.uniform(*FRUIT_Y_RANGE_M)
        step = float(width[i : i + k].mean()) * 0.95
        for j in range(k):
            ang = rng.uniform(0, 2 * np.pi)
            r = step * np.sqrt(j) * rng.uniform(0.8, 1.05)
            xs[i + j], ys[i + j] = x0 + r * np.cos(ang), y0 + 0.7 * r * abs(np.sin(ang)) + 0.3 * step * j / k
        layer[i : i + k] = layer[i]
        i += k


@dataclass(frozen=True)
class FruitState:
    """The fruit present on one day (arrays aligned with the population, ``present`` selects)."""

    present: np.ndarray  # (F,) bool
    quality: np.ndarray  # (F,) int8 index into QUALITY_NAMES (valid where present)
    juvenile: np.ndarray  # (F,) bool
    redness: np.ndarray  # (F,) 0..1
    width_m: np.ndarray  # (F,) body width on the day
    height_m: np.ndarray  # (F,)


def fruit_state(pop: FruitPopulation, day_index: int) -> FruitState:
    """Quality, size and presence of every fruit on capture day ``day_index`` (0 = first night)."""
    age = pop.age0_d + day_index
    present = (age >= 0) & (age < RED_END_D)
    juvenile = age < JUVENILE_END_D
    quality = np.where(age < GREEN_END_D, 0, np.where(age < MIXED_END_D, 1, 2)).astype(np.int8)
    redness = np.clip((age - GREEN_END_D) / (MIXED_END_D - GREEN_END_D), 0, 1)
    # Mixed fruit span a visible range of red coverage; a fruit just turned red may keep a hint of green.
    redness = np.where(quality == 1, 0.15 + 0.55 * redness, np.where(quality == 2, 1.0, 0.0))
    grow_j = np.clip(age / JUVENILE_END_D, 0, 1)
    grow_m = np.clip((age - JUVENILE_END_D) / 8.0, 0, 1)
    scale = np.where(juvenile, 0.2 + 0.15 * grow_j, 0.86 + 0.14 * grow_m)
    w = pop.width_m * scale
    return FruitState(present, quality, juvenile, redness, w, w * pop.aspect)


@functools.lru_cache(maxsize=256)
def leaf_population(spec: FarmSpec, row: str, layer: str) -> LeafPopulation:
    """The leaves of ``row`` in ``layer`` (deterministic from the seed, row and layer)."""
    _row_index(spec, row)
    rng = rng_for(spec.seed, "leaves", row, layer)
    x_lo, x_hi = -ROW_MARGIN_M, spec.row_length_m + ROW_MARGIN_M
    n = int(rng.poisson(LEAVES_PER_M[layer] * (0.5 + 0.5 * row_vigour(spec, row)) * (x_hi - x_lo)))
    length = rng.uniform(0.09, 0.17, n) * (1.2 if layer == "front" else 1.0)
    kind = rng.random(n)
    tint = np.ones((n, 3))
    tint *= rng.uniform(0.75, 1.2, (n, 1))
    # Yellowed older leaves and backlit (translucent, bright yellow-green) leaves, as in the real rows.
    yellow = kind < 0.08
    tint[yellow] *= np.array([0.8, 1.22, 1.2])
    backlit = (kind >= 0.08) & (kind < 0.2)
    tint[backlit] *= np.array([1.35, 1.6, 1.5])
    tint *= rng.uniform(0.97, 1.03, (n, 3))
    return LeafPopulation(
        x_m=rng.uniform(x_lo, x_hi, n),
        y_m=rng.uniform(-0.45, 0.45, n),
        length_m=length,
        angle_deg=np.where(rng.random(n) < 0.5, rng.normal(-80, 35, n), rng.uniform(-180, 180, n)),
        flip=rng.random(n) < 0.5,
        sprite=rng.integers(0, 36, n),
        tint=tint,
        removal_rank=rng.random(n),
        in_front_of_fruit=rng.random(n) < 0.4,
    )


def date_jitter(spec: FarmSpec, row: str, layer: str, date: dt.date, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Small day-to-day movement of the leaves (m, degrees): plants grow and are handled between nights."""
    rng = rng_for(spec.seed, "leaf-jitter", row, layer, date)
    return rng.normal(0, 0.008, (n, 2)), rng.normal(0, 6, n)
