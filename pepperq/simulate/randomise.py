"""Domain randomisation (``FarmSpec.randomise``): vary what real greenhouse frames vary, so a detector trained
on simulated frames has seen more than one camera, one greenhouse and one leaf.

In the spirit of Tobin et al. 2017 (randomise what the real world varies) and Barth et al. 2018 (synthetic
sweet pepper). With randomisation on, a farm adds:

- **the camera** (per sub-region capture): white balance gains per channel, exposure (over-exposure clips
  the roof), gamma, defocus blur, stronger sensor noise and a JPEG quality (:func:`camera_look`,
  :func:`apply_camera_look`);
- **the greenhouse behind the row** (per row): an over-exposed roof band, gutters, lamps, heating pipes near
  the floor and white floor film (:func:`greenhouse_clutter`);
- **leaves** (per leaf): holes, yellowing and backlighting (translucent, bright yellow-green)
  (:func:`vary_leaf`);
- **fruit** (per fruit): darker, more saturated green skins and a sharp specular highlight, near white, as a
  glossy fruit under a bright roof gives (:func:`glossy_fruit`).

Each draw comes from its own :func:`~pepperq.simulate.spec.rng_for` stream, never from the streams the
unrandomised simulator uses, so a farm with ``randomise=False`` renders byte-identically to before, and a
randomised farm is as reproducible as any other. The ground truth is unchanged: holes and backlight change
leaves' colour and opacity (and so what is visible), never the fruit's masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CameraLook", "apply_camera_look", "camera_look", "glossy_fruit", "greenhouse_clutter", "vary_leaf"]


@dataclass(frozen=True)
class CameraLook:
    """One capture's camera: BGR gains, exposure gain, gamma, blur sigma (px), noise sigma (0..255), JPEG quality."""

    gains: tuple[float, float, float]
    exposure: float
    gamma: float
    blur_sigma: float
    noise_sigma: float
    jpeg_quality: int


def camera_look(rng: np.random.Generator) -> CameraLook:
    """Draw a camera: white balance up to +-15 % per channel, exposure x0.7-1.5, gamma 0.7-1.4, blur in half
    the captures, noise sigma 1-8, JPEG quality 45-95."""
    gains = tuple(float(g) for g in rng.uniform(0.85, 1.15, 3))
    return CameraLook(
        gains=gains,  # type: ignore[arg-type]
        exposure=float(np.exp(rng.uniform(np.log(0.7), np.log(1.5)))),
        gamma=float(np.exp(rng.uniform(np.log(0.7), np.log(1.4)))),
        blur_sigma=float(rng.uniform(0.4, 1.6)) if rng.random() < 0.5 else 0.0,
        noise_sigma=float(rng.uniform(1.0, 8.0)),
        jpeg_quality=int(rng.integers(45, 96)),
    )


def apply_camera_look(img: np.ndarray, look: CameraLook, rng: np.random.Generator) -> np.ndarray:
    """``img`` (H, W, 3) BGR uint8 through the camera ``look``; ``rng`` draws this frame's noise."""
    x = np.arange(256, dtype=np.float32) / 255.0
    luts = [np.clip(255.0 * np.clip(x * look.exposure * g, 0, 1) ** look.gamma + 0.5, 0, 255).astype(np.uint8)
            for g in look.gains]
    out = cv2.merge([cv2.LUT(img[..., c].copy(), luts[c]) for c in range(3)])
    if look.blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), look.blur_sigma)
    if look.noise_sigma > 0:
        noise = rng.normal(0.0, look.noise_sigma, out.shape).astype(np.float32)
        out = np.clip(out.astype(np.float32) + noise + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else out


def greenhouse_clutter(color: np.ndarray, rng: np.random.Generator, scale: int = 1) -> None:
    """Draw the greenhouse into a background texture ``color`` (H, W, 3) float32 BGR, in place.

    Top: an over-exposed roof band (clipped white haze), one or two dark gutters and a few lamps. Bottom:
    white floor film and one or two heating pipes (shaded tubes). ``scale``: the texture's down-scale factor.
    """
    h, w = color.shape[:2]
    yy = np.arange(h, dtype=np.float32)[:, None]
    # Over-exposed roof: the top 15-35 % saturates to white.
    roof = rng.uniform(0.15, 0.35) * h
    glare = np.clip(1.0 - yy / max(roof, 1.0), 0, 1)[..., None]
    color[:] = color * (1 - glare) + 255.0 * glare
    for _ in range(int(rng.integers(1, 3))):  # gutters: dark horizontal bands across the roof
        y = int(rng.uniform(0.02, 0.3) * h)
        t = max(1, int(rng.uniform(0.01, 0.03) * h))
        color[y : y + t] = np.array([95, 100, 100], np.float32) * rng.uniform(0.7, 1.2)
    for _ in range(int(rng.integers(0, 6))):  # lamps: warm bright ellipses hanging from the roof
        c = (int(rng.uniform(0, w)), int(rng.uniform(0.05, 0.3) * h))
        ax = (max(2, int(rng.uniform(0.01, 0.025) * w)), max(1, int(rng.uniform(0.006, 0.015) * h)))
        cv2.ellipse(color, c, ax, 0, 0, 360, (200, 235, 255), -1, cv2.LINE_AA)
    # White floor film over the bottom 5-20 %.
    floor = int((1 - rng.uniform(0.05, 0.2)) * h)
    color[floor:] = np.array([235, 240, 240], np.float32) * rng.uniform(0.85, 1.05) * (
        1 - 0.15 * rng.random((h - floor, 1, 1))).astype(np.float32)
    for _ in range(int(rng.integers(1, 3))):  # heating pipes: bright, shaded tubes just above the floor
        r = max(2, int(rng.uniform(0.008, 0.02) * h))
        y = int(rng.uniform(0.72, 0.95) * h)
        prof = np.cos(np.linspace(-np.pi / 2, np.pi / 2, 2 * r, dtype=np.float32))[:, None, None]
        band = np.array([200, 205, 210], np.float32) * (0.45 + 0.55 * prof)
        y0, y1 = max(0, y - r), min(h, y + r)
        color[y0:y1] = band[y0 - (y - r) : y1 - (y - r)]


def vary_leaf(color: np.ndarray, alpha: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A leaf sprite (colour (d, d, 3) float32, alpha (d, d)) with holes, yellowing or backlight, at random.

    Holes (30 % of leaves) punch 1-4 round gaps in the alpha; yellowing (20 %) blends towards a pale
    yellow-green; backlight (20 %) makes the leaf bright and translucent yellow-green, as a leaf with the
    roof behind it. Returns new arrays (the inputs may be shared sprites).
    """
    d = alpha.shape[0]
    color, alpha = color.copy(), alpha.copy()
    if rng.random() < 0.3 and d >= 8:
        holes = np.ones_like(alpha)
        for _ in range(int(rng.integers(1, 5))):
            c = (int(rng.uniform(0.25, 0.75) * d), int(rng.uniform(0.25, 0.75) * d))
            cv2.circle(holes, c, max(1, int(rng.uniform(0.03, 0.08) * d)), 0.0, -1, cv2.LINE_AA)
        alpha *= holes
    if rng.random() < 0.2:
        t = np.float32(rng.uniform(0.3, 0.7))
        color = color * (1 - t) + np.array([60, 175, 185], np.float32) * t * (color.mean(axis=2, keepdims=True) / 110.0)
    if rng.random() < 0.2:
        color = color * np.float32(rng.uniform(1.4, 2.0)) + np.array([20, 60, 45], np.float32)
        alpha *= np.float32(rng.uniform(0.8, 0.95))
    return np.clip(color, 0, 255).astype(np.float32), alpha.astype(np.float32)


def glossy_fruit(color: np.ndarray, mask: np.ndarray, redness: float, rng: np.random.Generator) -> np.ndarray:
    """A fruit sprite's colour (h, w, 3) float32 made glossier, and darker when green.

    Green fruit (``redness`` < 0.5) darken by x0.5-0.85 with a little more saturation (dark glossy green among
    the leaves); every fruit gets a sharp near-white specular spot (a window of the roof) inside its mask.
    """
    out = color.copy()
    if redness < 0.5:
        k = np.float32(rng.uniform(0.5, 0.85))
        grey = out.mean(axis=2, keepdims=True)
        out = (grey + (out - grey) * np.float32(1.25)) * k
    ys, xs = np.nonzero(mask)
    if len(ys):
        h, w = mask.shape
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        cy = y0 + rng.uniform(0.15, 0.45) * (y1 - y0)
        cx = x0 + rng.uniform(0.2, 0.5) * (x1 - x0)
        sy, sx = max(1.0, rng.uniform(0.04, 0.12) * (y1 - y0)), max(1.0, rng.uniform(0.03, 0.08) * (x1 - x0))
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        spot = np.exp(-(((yy - cy) / sy) ** 2 + ((xx - cx) / sx) ** 2)) * mask
        out = out + (spot * np.float32(rng.uniform(150, 255)))[..., None]
    return np.clip(out, 0, 255).astype(np.float32)
