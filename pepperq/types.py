"""Values passed between pepperq's stages.

Frozen dataclasses validated at construction; no torch import. One box format everywhere:
``xyxy`` float32 absolute pixels, shape (N, 4). A frame with no fruit is a normal value
(``Detections.empty(k)``), and every stage handles N = 0.
"""

from __future__ import annotations

import colorsys
import math
import re
from dataclasses import dataclass, field
from typing import Iterable, Literal, Protocol, Sequence, get_args, runtime_checkable

import numpy as np

__all__ = [
    "quality_colours",
    "CameraMotion",
    "DEFAULT_QUALITIES",
    "DIRECTIONS",
    "Direction",
    "NAME_PATTERN",
    "QualityClasses",
    "Detections",
    "FrameDetector",
    "Tracker",
    "validate_name",
    "xywh_to_xyxy",
    "xyxy_to_xywh",
]

#: The apparent motion of the plants across the image (a manifest's ``direction``): with ``right_to_left``
#: fruit enter at the right edge and leave at the left (the camera moves towards the row's +x).
Direction = Literal["right_to_left", "left_to_right"]
#: Every :data:`Direction`, in that order (``right_to_left`` is the default everywhere).
DIRECTIONS: tuple[Direction, ...] = get_args(Direction)

#: Row and sub-region names: letters, digits, '-', '_' and '.', starting with a letter or digit,
#: at most 64 characters. Checked before a name reaches a path or a query (no '..', '/', quotes,
#: spaces or unicode look-alikes can pass).
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def validate_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a safe row / sub-region identifier.

    Raises:
        ValueError: ``name`` is not a str, or does not match :data:`NAME_PATTERN`, or contains '..'.
    """
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or ".." in name:
        raise ValueError(
            f"{what} {name!r} is not allowed: expected 1-64 ASCII letters, digits, '-', '_' or '.', "
            "starting with a letter or digit, and no '..'"
        )
    return name


def quality_colours(k: int) -> tuple[str, ...]:
    """``k`` colours from green (least ripe) through amber to red (ripest), as ``#rrggbb``.

    The one palette of pepperq: the reports' charts and tables and ``pepperq detect``'s drawn boxes use it,
    so a class has the same colour everywhere. Quality classes are ordered least ripe first.
    """
    if k <= 0:
        return ()
    if k == 1:
        return ("#c0392b",)
    out = []
    for i in range(k):
        t = i / (k - 1)
        hue = (120.0 * (1.0 - t) ** 1.5) / 360.0  # skew so the middle class reads amber, not yellow
        r, g, b = colorsys.hls_to_rgb(hue, 0.40, 0.62)
        out.append(f"#{round(r * 255):02x}{round(g * 255):02x}{round(b * 255):02x}")
    return tuple(out)


@dataclass(frozen=True)
class QualityClasses:
    """The ordered quality classes of a crop, e.g. pepper ``green, mixed, red``.

    The index of a name is the integer quality label used by models, the tracker and the store.
    """

    names: tuple[str, ...] = ("green", "mixed", "red")

    def __post_init__(self) -> None:
        names = tuple(self.names)
        object.__setattr__(self, "names", names)
        if len(names) < 1:
            raise ValueError("quality classes must have at least one name, got none")
        if len(set(names)) != len(names):
            raise ValueError(f"quality class names must be unique, got {names}")
        for n in names:
            if not isinstance(n, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,31}", n):
                raise ValueError(f"quality class name {n!r} must be lower-case [a-z0-9_], 1-32 chars")

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self):
        return iter(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown quality {name!r}; expected one of {list(self.names)}") from None

    def name(self, index: int) -> str:
        if not 0 <= int(index) < len(self.names):
            raise IndexError(f"quality index {index} out of range 0..{len(self.names) - 1}")
        return self.names[int(index)]


DEFAULT_QUALITIES = QualityClasses()


def xywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) ``x, y, w, h`` -> (N, 4) ``x1, y1, x2, y2`` float32."""
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    return np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)


def xyxy_to_xywh(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) ``x1, y1, x2, y2`` -> (N, 4) ``x, y, w, h`` float32."""
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    return np.concatenate([b[:, :2], b[:, 2:] - b[:, :2]], axis=1)


@dataclass(frozen=True)
class Detections:
    """One frame's fruit detections, row-aligned.

    Attributes:
        xyxy: (N, 4) float32 boxes in absolute pixels, x1 <= x2, y1 <= y2.
        scores: (N,) float32 fruit score in [0, 1].
        quality_probs: (N, K) float32 quality probabilities (rows sum to 1), K = number of classes.
    """

    xyxy: np.ndarray
    scores: np.ndarray
    quality_probs: np.ndarray

    def __post_init__(self) -> None:
        xyxy = np.ascontiguousarray(self.xyxy, dtype=np.float32)
        scores = np.ascontiguousarray(self.scores, dtype=np.float32)
        probs = np.ascontiguousarray(self.quality_probs, dtype=np.float32)
        if xyxy.ndim != 2 or xyxy.shape[1] != 4:
            raise ValueError(f"xyxy must be (N, 4), got {xyxy.shape}")
        n = xyxy.shape[0]
        if scores.shape != (n,):
            raise ValueError(f"scores must be ({n},), got {scores.shape}")
        if probs.ndim != 2 or probs.shape[0] != n or probs.shape[1] < 1:
            raise ValueError(f"quality_probs must be ({n}, K) with K >= 1, got {probs.shape}")
        if n and not np.isfinite(xyxy).all():
            raise ValueError("xyxy contains NaN or inf")
        if n and ((xyxy[:, 2] < xyxy[:, 0]).any() or (xyxy[:, 3] < xyxy[:, 1]).any()):
            raise ValueError("xyxy boxes must have x1 <= x2 and y1 <= y2")
        for name, value in (("xyxy", xyxy), ("scores", scores), ("quality_probs", probs)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def empty(cls, num_qualities: int = len(DEFAULT_QUALITIES)) -> "Detections":
        return cls(
            np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), np.zeros((0, num_qualities), np.float32)
        )

    @classmethod
    def from_labels(
        cls,
        xyxy: np.ndarray,
        quality: Sequence[int] | np.ndarray,
        num_qualities: int,
        scores: np.ndarray | None = None,
    ) -> "Detections":
        """Detections with one-hot quality probabilities, e.g. from ground-truth boxes."""
        xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
        q = np.asarray(quality, np.int64).reshape(-1)
        if q.shape[0] != xyxy.shape[0]:
            raise ValueError(f"quality must be ({xyxy.shape[0]},), got {q.shape}")
        if q.size and (q.min() < 0 or q.max() >= num_qualities):
            raise ValueError(f"quality labels must be in 0..{num_qualities - 1}, got {q.min()}..{q.max()}")
        probs = np.zeros((xyxy.shape[0], num_qualities), np.float32)
        probs[np.arange(q.size), q] = 1.0
        s = np.ones(xyxy.shape[0], np.float32) if scores is None else scores
        return cls(xyxy, s, probs)

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    @property
    def num_qualities(self) -> int:
        return int(self.quality_probs.shape[1])

    @property
    def quality(self) -> np.ndarray:
        """(N,) int64 most probable quality index per detection."""
        if len(self) == 0:
            return np.zeros((0,), np.int64)
        return self.quality_probs.argmax(axis=1).astype(np.int64)

    @property
    def area(self) -> np.ndarray:
        return (self.xyxy[:, 2] - self.xyxy[:, 0]) * (self.xyxy[:, 3] - self.xyxy[:, 1])

    def __getitem__(self, index) -> "Detections":
        """Select rows with a boolean mask, an index array or a slice."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return Detections(self.xyxy[index], self.scores[index], self.quality_probs[index])

    def filter(self, min_score: float) -> "Detections":
        return self[self.scores >= min_score]

    @staticmethod
    def concatenate(items: Iterable["Detections"], num_qualities: int | None = None) -> "Detections":
        items = list(items)
        if not items:
            return Detections.empty(num_qualities or len(DEFAULT_QUALITIES))
        return Detections(
            np.concatenate([d.xyxy for d in items]),
            np.concatenate([d.scores for d in items]),
            np.concatenate([d.quality_probs for d in items]),
        )


@runtime_checkable
class FrameDetector(Protocol):
    """What the pipeline needs of a detector (a trained model, or the ground-truth oracle).

    ``images`` are BGR uint8 arrays (H, W, 3) as OpenCV reads them; ``frame_indices`` are their
    positions in the sub-region's sequence (a ground-truth oracle uses them; models ignore them).
    Returns one :class:`Detections` per image, in order; an image with no fruit gives ``empty()``.
    """

    name: str
    version: str
    qualities: QualityClasses

    def detect_batch(self, images: Sequence[np.ndarray], frame_indices: Sequence[int]) -> list[Detections]: ...



@dataclass(frozen=True)
class CameraMotion:
    """One frame's camera pose along the row and depth, for ``motion = "odometry"``.

    Attributes:
        position_m: camera position along the row, metres, growing in the direction of travel (the
            capture's odometry file, interpolated at the frame's timestamp).
        focal_px: the horizontal focal length f_x of the camera, px (the manifest's intrinsics).
        depth_m: (H, W) depth frame in metres (0 or non-finite = no depth there), or ``None``.
        principal_x_px: the principal point's x c_x, px (the manifest's intrinsics); ``None``: the
            image's centre.
        capture_span_m: the stretch of row the capture covers, ``(start, end)`` in ``position_m``'s
            coordinate (the manifest's ``row_offset_m`` and ``length_m``), the same for every frame of
            a capture; ``None``: unknown (the counting rule takes the camera's own travel).
    """

    position_m: float
    focal_px: float
    depth_m: np.ndarray | None = None
    principal_x_px: float | None = None
    capture_span_m: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.position_m):
            raise ValueError(f"CameraMotion: position_m must be finite, got {self.position_m!r}")
        if not (math.isfinite(self.focal_px) and self.focal_px > 0):
            raise ValueError(f"CameraMotion: focal_px must be > 0, got {self.focal_px!r}")
        if self.depth_m is not None and np.asarray(self.depth_m).ndim != 2:
            raise ValueError(f"CameraMotion: depth_m must be (H, W), got shape {np.shape(self.depth_m)}")
        if self.principal_x_px is not None and not math.isfinite(self.principal_x_px):
            raise ValueError(f"CameraMotion: principal_x_px must be finite, got {self.principal_x_px!r}")
        span = self.capture_span_m
        if span is not None and not (len(span) == 2 and all(math.isfinite(v) for v in span) and span[0] < span[1]):
            raise ValueError(f"CameraMotion: capture_span_m must be finite (start, end) with start < end, got {span!r}")


@runtime_checkable
class Tracker(Protocol):
    """What counting needs of a tracker (the paper's, or a baseline), one instance per sub-region run.

    The shape of roboflow/trackers' ``BaseTracker``: ``update`` one frame at a time, ``reset`` to start
    a new sequence with ids from 1 again; ``finish`` closes the run and returns its tracks
    (:class:`pepperq.track.Track`, ``counted`` set by the counting rule). Trackers are built by name
    through :mod:`pepperq.track.registry`.
    """

    def update(self, dets: Detections, image: np.ndarray | None = None,
               camera: CameraMotion | None = None) -> np.ndarray:
        """Feed one frame (its image and odometry + depth when the capture has them, for motion
        estimation); returns (N,) int64 track id per detection row, -1 when unassigned."""
        ...

    def finish(self) -> list:
        """Close the run; returns every track of it, sorted by id."""
        ...

    def reset(self) -> None:
        """Forget every track and restart ids and frames (a new sequence)."""
        ...
