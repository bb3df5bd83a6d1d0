"""What ``pepperq detect`` reads: image files, folders of images, videos and capture folders.

Every input is checked before a model is loaded (:func:`plan_inputs`), so a typo, a ``.txt`` file or an
empty folder is refused at once with the path named, not after a minute of loading and zero detections.
A capture folder is anything holding the nightly layout's ``manifest.json`` at or below it: one sub-region
(``<date>/<row>/<sub_region>/``), a row, a night, or the whole captures root; its frames are read through
:class:`pepperq.capture.sources.FrameSource`, as the nightly run reads them (frame indices, skipped frames,
the manifest's checks), so ``--model oracle`` can take each frame's ground truth.

No torch here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from pepperq.capture.manifest import MANIFEST_NAME, Manifest, load_manifest, night_of

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "InputItem", "InputFrame", "plan_inputs", "iter_frames"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})
VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm"})
#: How deep below a given folder capture manifests are looked for: sub-region (0), row (1), night (2), root (3).
_CAPTURE_DEPTH = 3


@dataclass(frozen=True)
class InputItem:
    """One thing to read: ``kind`` is ``"image"``, ``"video"`` or ``"capture"`` (a sub-region folder)."""

    kind: str
    path: Path
    manifest: Manifest | None = None

    @property
    def prefix(self) -> str:
        """File-name prefix of this input's frames: ``<date>_<row>_<sub_region>`` for a capture."""
        if self.kind == "capture":
            return "_".join(self.path.parts[-3:]) if night_of(self.path) is not None else self.path.name
        return self.path.stem


@dataclass(frozen=True)
class InputFrame:
    """One decoded frame: the name it gets in the outputs, the BGR image, its index in its sequence."""

    name: str
    image: np.ndarray
    index: int
    item: InputItem


def _capture_folders(folder: Path) -> list[Path]:
    """Sub-region folders (holding a manifest) at or below ``folder``, up to a captures root, sorted."""
    if (folder / MANIFEST_NAME).is_file():
        return [folder]
    for depth in range(1, _CAPTURE_DEPTH + 1):
        found = sorted(p.parent for p in folder.glob("/".join(["*"] * depth) + "/" + MANIFEST_NAME))
        if found:
            return found
    return []


def plan_inputs(inputs: list[str]) -> list[InputItem]:
    """Check every input and list what will be read, in order.

    Raises:
        FileNotFoundError: an input does not exist.
        ValueError: a file that is neither an image nor a video (by suffix), a folder with no images
            and no capture manifest, or a capture whose manifest is invalid (the message names the path).
    """
    items: list[InputItem] = []
    for text in inputs:
        p = Path(text)
        if p.is_dir():
            captures = _capture_folders(p)
            if captures:
                items.extend(InputItem("capture", c, load_manifest(c)) for c in captures)
                continue
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise ValueError(f"{p}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) and no capture "
                                 f"{MANIFEST_NAME} in this folder")
            items.extend(InputItem("image", f) for f in files)
        elif p.is_file():
            suffix = p.suffix.lower()
            if suffix in IMAGE_SUFFIXES:
                items.append(InputItem("image", p))
            elif suffix in VIDEO_SUFFIXES:
                items.append(InputItem("video", p))
            elif p.name == MANIFEST_NAME:
                items.append(InputItem("capture", p.parent, load_manifest(p.parent)))
            else:
                raise ValueError(f"{p}: not an image ({', '.join(sorted(IMAGE_SUFFIXES))}), a video "
                                 f"({', '.join(sorted(VIDEO_SUFFIXES))}) or a capture folder")
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return items


def iter_frames(items: list[InputItem], skipped: list[str]) -> Iterator[InputFrame]:
    """Decode the planned inputs' frames in order; an unreadable image or frame is appended to ``skipped``.

    Raises:
        ValueError: a video that cannot be opened.
        CaptureError: a capture that cannot be read (e.g. its frames folder is missing).
    """
    import cv2

    from pepperq.capture.sources import FrameSource

    for item in items:
        if item.kind == "image":
            img = cv2.imread(str(item.path), cv2.IMREAD_COLOR)
            if img is None:
                skipped.append(f"{item.path}: unreadable image")
                continue
            yield InputFrame(item.path.name, img, 0, item)
        elif item.kind == "video":
            cap = cv2.VideoCapture(str(item.path))
            if not cap.isOpened():
                raise ValueError(f"{item.path}: cannot open video")
            try:
                i = 0
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    yield InputFrame(f"{item.prefix}_{i:06d}.jpg", frame, i, item)
                    i += 1
            finally:
                cap.release()
            if i == 0:
                skipped.append(f"{item.path}: no frame could be read")
        else:
            source = FrameSource(item.path, item.manifest)
            for frame in source:
                yield InputFrame(f"{item.prefix}_{frame.index:06d}.jpg", frame.image, frame.index, item)
            skipped.extend(f"{s.path}: {s.reason}" for s in source.skips.skipped)
