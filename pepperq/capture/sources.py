"""Frame sources: stream a sub-region's frames in order with bounded memory.

A corrupt frame (zero bytes, truncated, not an image, wrong size, duplicate index) is skipped, logged with the file
and the reason, and counted in :class:`SkipLog`; it is never fatal for the sub-region. A source that cannot be read at
all (no frames folder, a video that does not open) raises :class:`~pepperq.capture.manifest.CaptureError`.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from pepperq.capture.manifest import CaptureError, Manifest

__all__ = ["Frame", "FrameSource", "SkipLog", "Skip", "batched", "open_frames"]

log = logging.getLogger(__name__)

_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"}


@dataclass(frozen=True)
class Frame:
    """One decoded frame: its position in the sequence and the BGR uint8 image (H, W, 3)."""

    index: int
    image: np.ndarray
    path: str


@dataclass(frozen=True)
class Skip:
    index: int | None
    path: str
    reason: str


@dataclass
class SkipLog:
    """Frames that were skipped or missing, with reasons. ``missing`` are numbering gaps (warnings)."""

    skipped: list[Skip] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)

    def add(self, index: int | None, path: str | Path, reason: str) -> None:
        self.skipped.append(Skip(index, str(path), reason))
        log.warning("skipped frame %s: %s", path, reason)

    @property
    def num_skipped(self) -> int:
        return len(self.skipped)

    def reasons(self) -> dict[str, int]:
        """Skips counted by reason category (the text before ':')."""
        return dict(Counter(s.reason.split(":")[0] for s in self.skipped))


def _pattern_regex(pattern_name: str) -> tuple[re.Pattern, str]:
    """Turn ``{index:06d}.jpg`` into a regex on file names and the expected suffix."""
    m = re.fullmatch(r"(.*)\{index(?::0?(\d+)d)?\}(.*)", pattern_name)
    if not m:
        raise CaptureError(f"frame pattern {pattern_name!r} must contain '{{index}}' or '{{index:06d}}'")
    prefix, _width, suffix = m.groups()
    return re.compile(re.escape(prefix) + r"(\d+)" + re.escape(suffix) + r"$"), suffix


def _truncated(path: Path, data_len: int) -> str | None:
    """Cheap end-of-file check for JPEG and PNG (OpenCV decodes truncated files with only a stderr warning)."""
    suffix = path.suffix.lower()
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(max(0, data_len - 12))
            tail = fh.read()
    except OSError as exc:
        return f"unreadable: {exc}"
    if suffix in (".jpg", ".jpeg"):
        if head[:2] != b"\xff\xd8":
            return "not a JPEG: bad header"
        if b"\xff\xd9" not in tail:
            return "truncated: JPEG has no end-of-image marker"
    elif suffix == ".png":
        if head != b"\x89PNG\r\n\x1a\n":
            return "not a PNG: bad header"
        if b"IEND" not in tail:
            return "truncated: PNG has no IEND chunk"
    return None


class FrameSource:
    """Iterate a sub-region's frames; skipped frames land in :attr:`skips`.

    Args:
        folder: the sub-region folder (holding ``manifest.json``).
        manifest: its validated manifest.
        start: first frame index to yield (for resuming); frames before it are not decoded.
    """

    def __init__(self, folder: str | Path, manifest: Manifest, start: int = 0) -> None:
        self.folder = Path(folder)
        self.manifest = manifest
        self.start = start
        self.skips = SkipLog()
        self.frames_read = 0

    def __iter__(self) -> Iterator[Frame]:
        if self.manifest.source_kind == "frames":
            yield from self._iter_images()
        else:
            yield from self._iter_video()

    def _wrong_size(self, index: int, path: Path, image: np.ndarray) -> bool:
        """Skip (and log) a frame whose size is not the manifest's."""
        width, height = self.manifest.frame_size
        if image.shape[:2] == (height, width):
            return False
        self.skips.add(index, path, f"wrong size: expected {width}x{height}, got {image.shape[1]}x{image.shape[0]}")
        return True

    # -- image folders -------------------------------------------------------------------------------------------
    def _list_images(self) -> list[tuple[int, Path]]:
        pattern = self.manifest.source_path
        rel_dir, _, name = pattern.rpartition("/")
        directory = self.folder / rel_dir if rel_dir else self.folder
        if not directory.is_dir():
            raise CaptureError(f"{directory}: frames folder missing (manifest source.pattern {pattern!r})")
        regex, suffix = _pattern_regex(name)
        by_index: dict[int, Path] = {}
        for p in sorted(directory.iterdir()):
            if p.name.startswith(".") or p.is_dir():
                continue
            m = regex.fullmatch(p.name)
            if not m:
                kind = "non-image file" if p.suffix.lower() not in _IMAGE_SUFFIXES else "file not matching the pattern"
                self.skips.add(None, p, f"ignored: {kind} among frames (pattern {name!r})")
                continue
            idx = int(m.group(1))
            if idx in by_index:
                self.skips.add(idx, p, f"duplicate: frame index {idx} already given by {by_index[idx].name}")
                continue
            by_index[idx] = p
        return sorted(by_index.items())

    def _iter_images(self) -> Iterator[Frame]:
        items = self._list_images()
        expected_n = self.manifest.num_frames
        indices = [i for i, _ in items]
        if indices:
            last = max(indices[-1] + 1, expected_n or 0)
            present = set(indices)
            self.skips.missing = [i for i in range(last) if i not in present]
            if self.skips.missing:
                shown = ", ".join(str(i) for i in self.skips.missing[:10])
                log.warning(
                    "%s: %d frame(s) missing from the numbering (%s%s)",
                    self.folder, len(self.skips.missing), shown, "..." if len(self.skips.missing) > 10 else "",
                )
        elif expected_n:
            self.skips.missing = list(range(expected_n))
            log.warning("%s: no frames found, manifest expects %d", self.folder, expected_n)
        for idx, path in items:
            if idx < self.start:
                continue
            try:
                size = path.stat().st_size
            except OSError as exc:
                self.skips.add(idx, path, f"unreadable: {exc}")
                continue
            if size == 0:
                self.skips.add(idx, path, "empty: zero-byte file")
                continue
            problem = _truncated(path, size)
            if problem:
                self.skips.add(idx, path, problem)
                continue
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                self.skips.add(idx, path, "undecodable: OpenCV could not decode the image")
                continue
            if self._wrong_size(idx, path, image):
                continue
            self.frames_read += 1
            yield Frame(idx, image, str(path))

    # -- video ---------------------------------------------------------------------------------------------------
    def _iter_video(self) -> Iterator[Frame]:
        path = self.folder / self.manifest.source_path
        if not path.is_file():
            raise CaptureError(f"{path}: video file missing")
        if path.stat().st_size == 0:
            raise CaptureError(f"{path}: video file is empty (zero bytes)")
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                raise CaptureError(f"{path}: video cannot be opened (corrupt or unsupported codec)")
            idx = -1
            while True:
                ok, image = cap.read()
                if not ok or image is None:
                    break
                idx += 1
                if idx < self.start:
                    continue
                if self._wrong_size(idx, path, image):
                    continue
                self.frames_read += 1
                yield Frame(idx, image, f"{path}#{idx}")
            n_read = idx + 1
            if n_read == 0:
                raise CaptureError(f"{path}: video holds no decodable frame (truncated or corrupt)")
            expected = self.manifest.num_frames
            if expected is not None and n_read < expected:
                self.skips.missing = list(range(n_read, expected))
                log.warning("%s: video ends after %d of %d frames (truncated?)", path, n_read, expected)
        finally:
            cap.release()


def open_frames(folder: str | Path, manifest: Manifest, start: int = 0) -> FrameSource:
    """A :class:`FrameSource` over ``folder``'s frames; iterate it for :class:`Frame` values."""
    return FrameSource(folder, manifest, start=start)


def batched(frames: Iterable[Frame], size: int) -> Iterator[list[Frame]]:
    """Group frames into lists of at most ``size`` (the last may be shorter)."""
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    it = iter(frames)
    while batch := list(islice(it, size)):
        yield batch
