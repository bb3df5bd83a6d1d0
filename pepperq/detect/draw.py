"""Drawing detections on a frame: boxes and labels in the reports' quality colours, always readable.

Each label sits on a filled box of its quality's colour (white or black text, whichever contrasts more),
above the box when there is room, else inside its top edge, and is shifted so it never leaves the image:
a fruit at the top or right edge still shows its label whole. Colours come from
:func:`pepperq.types.quality_colours` (green = least ripe ... red = ripest), the palette of the reports.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pepperq.types import Detections, quality_colours

__all__ = ["bgr_colours", "draw_detections", "label_box"]

_FONT_SCALE = 0.45
_THICKNESS = 1
_PAD = 3


def bgr_colours(k: int) -> list[tuple[int, int, int]]:
    """The reports' ``k`` quality colours as OpenCV BGR tuples."""
    out = []
    for hex_colour in quality_colours(k):
        r, g, b = (int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))
        out.append((b, g, r))
    return out


def _text_colour(bgr: tuple[int, int, int]) -> tuple[int, int, int]:
    b, g, r = bgr
    luminance = 0.2126 * r + 0.7152 * g + 0.0722 * b
    return (0, 0, 0) if luminance > 140 else (255, 255, 255)


def label_box(box_xyxy: Sequence[int], text_wh: tuple[int, int], baseline: int,
              image_wh: tuple[int, int]) -> tuple[int, int, int, int]:
    """Where a label's filled background goes, ``(x0, y0, x1, y1)`` px, wholly inside the image.

    Above the box if it fits, else just inside the box's top edge; moved left / down as needed.
    """
    w_img, h_img = image_wh
    tw, th = text_wh
    lw, lh = min(tw + 2 * _PAD, w_img), min(th + baseline + 2 * _PAD, h_img)
    x0 = int(min(max(box_xyxy[0], 0), w_img - lw))
    y0 = int(box_xyxy[1]) - lh
    if y0 < 0:
        y0 = int(max(box_xyxy[1], 0))
    y0 = int(min(max(y0, 0), h_img - lh))
    return x0, y0, x0 + lw, y0 + lh


def draw_detections(image: np.ndarray, dets: Detections, names: Sequence[str]) -> np.ndarray:
    """A copy of the BGR ``image`` with each detection's box and ``"<quality> <score>"`` label drawn.

    Args:
        image: (H, W, 3) uint8 BGR.
        dets: the detections to draw (already filtered by score).
        names: the quality class names, least ripe first (their order picks the colour).

    Returns:
        The drawn copy; ``image`` is not changed.
    """
    import cv2

    canvas = image.copy()
    h_img, w_img = canvas.shape[:2]
    colours = bgr_colours(len(names))
    for box, s, q in zip(np.round(dets.xyxy).astype(int), dets.scores, dets.quality):
        colour = colours[int(q)]
        cv2.rectangle(canvas, (int(box[0]), int(box[1])), (int(box[2]), int(box[3])), colour, 2)
        text = f"{names[int(q)]} {float(s):.2f}"
        (tw, th), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, _FONT_SCALE, _THICKNESS)
        x0, y0, x1, y1 = label_box(box, (tw, th), baseline, (w_img, h_img))
        cv2.rectangle(canvas, (x0, y0), (x1 - 1, y1 - 1), colour, cv2.FILLED)
        cv2.putText(canvas, text, (x0 + _PAD, y1 - _PAD - baseline), cv2.FONT_HERSHEY_SIMPLEX, _FONT_SCALE,
                    _text_colour(colour), _THICKNESS, cv2.LINE_AA)
    return canvas
