"""pepperq.simulate: synthetic greenhouse rows with exact ground truth.

A farm (:class:`FarmSpec`) is rows of pepper plants every 0.25 m, filmed at night after night by a camera
moving along each row in contiguous sub-regions. Fruit persist across nights (same ``fruit_id``), ripen
green -> mixed -> red and are harvested; leaves are stripped on ``sparse`` nights. Frames are composited
from depth layers (background row, leaf wall, two fruit layers, near leaves) that move with parallax.

With ``FarmSpec(motion=MotionSpec(...))`` renderer 2 (:mod:`pepperq.simulate.depth_scene`) puts every leaf,
stem and fruit at its own depth behind a pinhole camera that changes speed, stops, drops frames and shakes,
and writes the true odometry beside each capture; motion=None keeps renderer 1 byte for byte.
:func:`pepperq.simulate.sweep.write_motion_farm` renders one farm per speed x frame rate for the sweep.

Ground truth per frame: every at-least-partly visible fruit's box (the visible part), id, quality and
visible fraction (visible pixels / full silhouette, exact from per-fruit masks; see
:mod:`pepperq.simulate.render`). Counting rule (``counts.json``, :data:`COUNT_RULE`): a fruit counts in
a sub-region when its centre crosses the image's vertical centre line during the capture (so adjacent
sub-regions never count the same fruit and the sub-region counts add up to the row) and in at least
one frame its visible fraction is >= 0.3. Juvenile fruit count as green.

Public API::

    spec = FarmSpec(seed=0, days=2, rows=("row-01", "row-02"), ...)
    refs = simulate_farm(out_dir, spec)          # capture folders with manifest + ground truth
    coco = export_coco(out_dir, coco_dir, rows=["row-01"])
    png = render_preview(out_dir or spec, "preview.png")
    for index, image, truth in iter_frames(spec, date, row, "sub-01"): ...   # in memory
    for ref, index, image, truth in iter_farm_frames(spec, rows=["row-01"], every_nth_frame=5): ...
"""

from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec
from pepperq.simulate.coco import COCO_CATEGORIES, export_coco
from pepperq.simulate.depth_scene import DepthScene
from pepperq.simulate.farm import QUALITY_NAMES
from pepperq.simulate.preview import render_preview
from pepperq.simulate.render import FrameTruth, SubRegionScene
from pepperq.simulate.spec import FOLIAGE_LEVELS, FarmSpec
from pepperq.simulate.writer import (
    COUNT_MIN_VISIBLE_FRACTION,
    COUNT_RULE,
    iter_farm_frames,
    iter_frames,
    simulate_farm,
    simulate_sub_region,
)

__all__ = [
    "COCO_CATEGORIES",
    "COUNT_MIN_VISIBLE_FRACTION",
    "COUNT_RULE",
    "DepthScene",
    "FOLIAGE_LEVELS",
    "FRUIT_WIDTH_M",
    "FarmSpec",
    "FrameTruth",
    "MotionSpec",
    "QUALITY_NAMES",
    "SubRegionScene",
    "export_coco",
    "iter_farm_frames",
    "iter_frames",
    "render_preview",
    "simulate_farm",
    "simulate_sub_region",
]
