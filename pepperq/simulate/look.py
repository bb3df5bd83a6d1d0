"""Another farm's look: re-render simulated captures with other foliage, lighting and fruit colours.

The shipped model was trained on the simulator's own look. A new farm differs: another cultivar's leaves,
another lamp, another camera. :func:`restyle_captures` rewrites the frames of simulated captures with a
:class:`FarmLook` (the ground truth stays valid: the look changes colours and sharpness, never geometry),
so the farm's own truth loop (hand counts, select-frames, fine-tuning, promotion) can be shown and
measured on a farm the model has not seen. It stands in for a real new farm; it is not one.

The transform, per frame (BGR, in this order):

1. foliage: pixels of foliage hue (OpenCV hue 30..90) are shifted by ``foliage_hue_shift`` and their
   saturation scaled by ``foliage_saturation`` (a bluer, duller leaf);
2. fruit: pixels of red/orange hue (hue < 20 or > 160) are shifted by ``fruit_hue_shift`` toward orange
   and their value scaled by ``fruit_value`` (another cultivar's skin);
3. lighting: the channels multiplied by ``cast`` (B, G, R), then gamma ``gamma`` (> 1: dimmer), then
   a vignette darkening the corners by ``vignette``;
4. optics: a Gaussian blur of ``blur_sigma`` px, a horizontal motion blur of ``motion_blur_px`` and
   sensor noise of ``noise_sigma`` levels (seeded).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pepperq.capture.manifest import iter_dates, find_sub_regions, load_manifest

__all__ = ["FarmLook", "NEW_FARM_LOOK", "apply_look", "restyle_captures"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FarmLook:
    """A farm's look (see the module doc); the identity look changes nothing but JPEG re-encoding."""

    foliage_hue_shift: int = 0
    foliage_saturation: float = 1.0
    fruit_hue_shift: int = 0
    fruit_value: float = 1.0
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    vignette: float = 0.0
    blur_sigma: float = 0.0
    #: horizontal motion blur, px (the platform moves along the row; a longer exposure smears it)
    motion_blur_px: int = 0
    noise_sigma: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        checks = (("foliage_hue_shift", -40 <= self.foliage_hue_shift <= 40, "in [-40, 40]"),
                  ("foliage_saturation", 0 <= self.foliage_saturation <= 3, "in [0, 3]"),
                  ("fruit_hue_shift", -10 <= self.fruit_hue_shift <= 10, "in [-10, 10]"),
                  ("fruit_value", 0 < self.fruit_value <= 3, "in (0, 3]"),
                  ("cast", len(self.cast) == 3 and all(0 < c <= 3 for c in self.cast), "3 factors in (0, 3]"),
                  ("gamma", 0.2 <= self.gamma <= 5, "in [0.2, 5]"), ("vignette", 0 <= self.vignette < 1, "in [0, 1)"),
                  ("blur_sigma", 0 <= self.blur_sigma <= 10, "in [0, 10]"),
                  ("motion_blur_px", 0 <= self.motion_blur_px <= 40, "in [0, 40]"),
                  ("noise_sigma", 0 <= self.noise_sigma <= 50, "in [0, 50]"))
        for key, ok, expected in checks:
            if not ok:
                raise ValueError(f"FarmLook.{key} must be {expected}, got {getattr(self, key)!r}")


#: The demo's new farm: duller leaves under a warm, dim lamp (olive-brown in the frames), orange-leaning fruit,
#: a soft, noisy camera with motion blur. The shipped model's F1@0.4 drops from 90.9 to 75.8 on 20 frames of it.
NEW_FARM_LOOK = FarmLook(foliage_hue_shift=20, foliage_saturation=0.5, fruit_hue_shift=5, fruit_value=0.8,
                         cast=(0.7, 0.95, 1.2), gamma=1.8, vignette=0.45, blur_sigma=1.2, motion_blur_px=11,
                         noise_sigma=10.0)


def apply_look(image: np.ndarray, look: FarmLook, rng: np.random.Generator | None = None) -> np.ndarray:
    """One BGR uint8 frame in ``look`` (same shape and dtype)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"apply_look: expected a BGR uint8 image, got shape {image.shape} dtype {image.dtype}")
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV).astype(np.int16)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    leaf = (h >= 30) & (h <= 90)
    fruit = ((h < 20) | (h > 160)) & (s > 60)
    h[leaf] = (h[leaf] + look.foliage_hue_shift) % 180
    s[leaf] = np.clip(s[leaf] * look.foliage_saturation, 0, 255).astype(np.int16)
    h[fruit] = (h[fruit] + look.fruit_hue_shift) % 180
    v[fruit] = np.clip(v[fruit] * look.fruit_value, 0, 255).astype(np.int16)
    out = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR).astype(np.float32) / 255.0
    out *= np.asarray(look.cast, np.float32)
    out = np.clip(out, 0, 1) ** look.gamma
    if look.vignette > 0:
        hh, ww = out.shape[:2]
        yy, xx = np.mgrid[0:hh, 0:ww].astype(np.float32)
        r2 = ((xx - ww / 2) / (ww / 2)) ** 2 + ((yy - hh / 2) / (hh / 2)) ** 2
        out *= (1 - look.vignette * np.clip(r2 / 2, 0, 1))[..., None]
    out *= 255.0
    if look.blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), look.blur_sigma)
    if look.motion_blur_px > 1:
        kernel = np.full((1, look.motion_blur_px), 1.0 / look.motion_blur_px, np.float32)
        out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if look.noise_sigma > 0:
        out += (rng or np.random.default_rng(look.seed)).normal(0, look.noise_sigma, out.shape).astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def restyle_captures(captures: str | Path, look: FarmLook, jpeg_quality: int = 90) -> int:
    """Rewrite every frame of every (JPEG-folder) capture under ``captures`` in ``look``; returns frames written.

    Each frame is written through a temp file and a rename. Ground truth and manifests are untouched.

    Raises:
        CaptureError: a manifest is invalid; ValueError: a capture is a video (only frame folders are restyled).
    """
    captures = Path(captures)
    written = 0
    for day in iter_dates(captures):
        for ref in find_sub_regions(captures, day).found:
            m = load_manifest(ref.path)
            if m.source_kind != "frames":
                raise ValueError(f"{ref.path}: restyle_captures rewrites frame folders only, not a {m.source_kind}")
            rng = np.random.default_rng([look.seed, written])
            for i in range(m.num_frames):
                path = ref.path / m.source_path.format(index=i)
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is None:
                    log.warning("%s: unreadable, left as is", path)
                    continue
                tmp = path.with_name(f".{path.name}.tmp.jpg")
                cv2.imwrite(str(tmp), apply_look(img, look, rng), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
                tmp.replace(path)
                written += 1
    return written
