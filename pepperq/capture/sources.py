"""Frame sources: stream a sub-region's frames in order with bounded memory.

A corrupt frame (zero bytes, truncated, not an image, wrong size, duplicate index) is skipped, logged with the file
and the reason, and counted in :class:`SkipLog`; it is never fatal for the sub-region. A source that cannot be read at
all (no frames folder, a video that does not open) raises :class:`~pepperq.capture.manifest.CaptureError`.

Bounds against bad or hostile files (:class:`~pepperq.config.CaptureConfig`):

- memory does not grow with frame numbers: numbering gaps are kept as ranges (:class:`Gaps`), and a frame
  numbered beyond what a capture may hold (``MAX_NUM_FRAMES``) is a stray file, skipped;
- a frame's size is read from its header (PNG ``IHDR``, JPEG ``SOF``) before it is decoded: one above
  ``max_frame_pixels`` or of another size than the manifest's is skipped without decoding;
- a symlink inside the sub-region (the frames folder, a frame, the video) that leads outside the capture
  root is refused, naming the link and its target, unless ``follow_symlinks`` is set.
"""

from __future__ import annotations

import logging
import re
import struct
import warnings
from collections import Counter
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from pepperq.capture.manifest import MANIFEST_NAME, MAX_NUM_FRAMES, CaptureError, Manifest, night_of
from pepperq.config import CaptureConfig

__all__ = ["Frame", "FrameSource", "Gaps", "SkipLog", "Skip", "batched", "image_size", "open_frames"]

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
class Gaps:
    """Missing frame indices as half-open ``[start, stop)`` ranges: one entry per gap, however long it is.

    ``len()`` is the number of missing frames; iterating yields them in order (lazily).
    """

    ranges: list[tuple[int, int]] = field(default_factory=list)

    def add(self, start: int, stop: int) -> None:
        if stop > start:
            self.ranges.append((start, stop))

    def __len__(self) -> int:
        return sum(stop - start for start, stop in self.ranges)

    def __iter__(self) -> Iterator[int]:
        for start, stop in self.ranges:
            yield from range(start, stop)

    @classmethod
    def between(cls, indices: Iterable[int], end: int = 0) -> "Gaps":
        """The gaps in sorted, distinct ``indices`` counted from 0, and after them up to ``end``."""
        gaps, prev = cls(), -1
        for i in indices:
            gaps.add(prev + 1, i)
            prev = i
        gaps.add(prev + 1, end)
        return gaps


@dataclass
class SkipLog:
    """Frames that were skipped or missing, with reasons. ``missing`` are numbering gaps (warnings)."""

    skipped: list[Skip] = field(default_factory=list)
    missing: Gaps = field(default_factory=Gaps)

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


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(fh) -> tuple[int, int] | None:
    """Width and height from a JPEG's start-of-frame marker, reading only the marker segments before it."""
    fh.seek(2)
    for _ in range(256):  # segments before the frame header: APPn, DQT, DHT, COM ...
        if fh.read(1) != b"\xff":
            return None
        byte = fh.read(1)
        while byte == b"\xff":  # fill bytes
            byte = fh.read(1)
        if not byte:
            return None
        marker = byte[0]
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            continue  # markers without a length
        if marker in (0xD9, 0xDA):
            return None  # end of image or start of scan before any frame header
        length = fh.read(2)
        if len(length) < 2:
            return None
        if marker in _JPEG_SOF:
            head = fh.read(5)  # precision, height, width
            return None if len(head) < 5 else tuple(reversed(struct.unpack(">HH", head[1:5])))
        fh.seek(struct.unpack(">H", length)[0] - 2, 1)
    return None


def image_size(path: str | Path) -> tuple[int, int] | None:
    """An image's (width, height) in px from its header, without decoding it; ``None`` if unknown.

    PNG (``IHDR``), JPEG (``SOF`` marker) and BMP are read here; other formats (TIFF) through Pillow's
    lazy open.

    Raises:
        OSError: the file cannot be read.
        CaptureError: Pillow refuses the image as a decompression bomb (above about 179 Mpx).
    """
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(26)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            return struct.unpack(">II", head[16:24])
        if head[:2] == b"\xff\xd8":
            return _jpeg_size(fh)
        if head[:2] == b"BM" and len(head) == 26:
            width, height = struct.unpack("<ii", head[18:26])
            return abs(width), abs(height)  # a negative height: rows stored top-down
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return im.size
    except Image.DecompressionBombError as exc:
        raise CaptureError(str(exc)) from None
    except Exception:  # noqa: BLE001 - not an image Pillow knows: left to the decoder's checks
        return None


def _mp4_without_index(path: Path) -> bool:
    """True for an MP4/MOV whose top-level boxes hold no ``moov`` (the index an interrupted recording lacks)."""
    if path.suffix.lower() not in (".mp4", ".m4v", ".mov"):
        return False
    size, pos, kinds = path.stat().st_size, 0, set()
    with open(path, "rb") as fh:
        while pos + 8 <= size and len(kinds) < 10_000:
            fh.seek(pos)
            box_len, kind = struct.unpack(">I4s", fh.read(8))
            if box_len == 1:
                box_len = struct.unpack(">Q", fh.read(8))[0]
            kinds.add(kind)
            if box_len < 8:
                break
            pos += box_len
    return b"ftyp" in kinds and b"moov" not in kinds


class FrameSource:
    """Iterate a sub-region's frames; skipped frames land in :attr:`skips`.

    Args:
        folder: the sub-region folder (holding ``manifest.json``).
        manifest: its validated manifest.
        start: first frame index to yield (for resuming); frames before it are not decoded.
        config: the pixel limit and the symlink policy (default :class:`~pepperq.config.CaptureConfig`).
        root: the capture root; symlinks may lead anywhere inside it or inside the sub-region's own
            folder (default: ``<captures>`` of a ``<captures>/<date>/<row>/<sub_region>`` folder, else
            the sub-region folder alone).

    Raises:
        CaptureError: the manifest's frame size is above ``config.max_frame_pixels``.
    """

    def __init__(self, folder: str | Path, manifest: Manifest, start: int = 0, *,
                 config: CaptureConfig | None = None, root: str | Path | None = None) -> None:
        self.folder = Path(folder)
        self.manifest = manifest
        self.start = start
        self.config = config or CaptureConfig()
        self.skips = SkipLog()
        self.frames_read = 0
        if root is None and night_of(folder) is not None:
            root = Path(folder).absolute().parents[2]
        self._roots = tuple(Path(p).resolve() for p in ((folder, root) if root is not None else (folder,)))
        width, height = manifest.frame_size
        if width * height > self.config.max_frame_pixels:
            raise CaptureError(f"{self.folder / MANIFEST_NAME}: frame_size {width}x{height} = {width * height} px "
                               f"is above the pixel limit {self.config.max_frame_pixels} (max_frame_pixels)")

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

    def _outside(self, path: Path) -> Path | None:
        """Where ``path`` really leads when that is outside the capture root and links are not followed."""
        if self.config.follow_symlinks:
            return None
        real = path.resolve()
        return None if any(real.is_relative_to(r) for r in self._roots) else real

    def _refuse_link(self, path: Path, what: str) -> None:
        real = self._outside(path)
        if real is not None:
            raise CaptureError(f"{path}: {what} is a symlink to {real}, outside the capture root {self._roots[-1]}; "
                               "not read (follow_symlinks / --follow-symlinks allows it)")

    def _bad_header_size(self, index: int, path: Path) -> bool:
        """Skip (and log) a frame whose header gives too many pixels or another size, before decoding it."""
        try:
            size = image_size(path)
        except OSError as exc:
            self.skips.add(index, path, f"unreadable: {exc}")
            return True
        except CaptureError as exc:
            self.skips.add(index, path, f"too large: {exc}; not decoded")
            return True
        if size is None:
            return False
        width, height = size
        if width * height > self.config.max_frame_pixels:
            self.skips.add(index, path, f"too large: {width}x{height} = {width * height} px is above the pixel "
                                        f"limit {self.config.max_frame_pixels} (max_frame_pixels); not decoded")
            return True
        if (width, height) != self.manifest.frame_size:
            w, h = self.manifest.frame_size
            self.skips.add(index, path, f"wrong size: expected {w}x{h}, got {width}x{height}")
            return True
        return False

    # -- image folders -------------------------------------------------------------------------------------------
    def _list_images(self) -> list[tuple[int, Path]]:
        pattern = self.manifest.source_path
        rel_dir, _, name = pattern.rpartition("/")
        directory = self.folder / rel_dir if rel_dir else self.folder
        if not directory.is_dir():
            raise CaptureError(f"{directory}: frames folder missing (manifest source.pattern {pattern!r})")
        self._refuse_link(directory, "the frames folder")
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
            if idx >= MAX_NUM_FRAMES:
                self.skips.add(idx, p, f"out of range: frame index {idx} is above {MAX_NUM_FRAMES - 1}, the "
                                       "largest a capture may hold; a stray file?")
                continue
            real = self._outside(p) if p.is_symlink() else None
            if real is not None:
                self.skips.add(idx, p, f"symlink: links to {real}, outside the capture root {self._roots[-1]}; "
                                       "not read (follow_symlinks allows it)")
                continue
            if idx in by_index:
                self.skips.add(idx, p, f"duplicate: frame index {idx} already given by {by_index[idx].name}")
                continue
            by_index[idx] = p
        return sorted(by_index.items())

    def _iter_images(self) -> Iterator[Frame]:
        items = self._list_images()
        self._count_gaps([i for i, _ in items])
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
            if self._bad_header_size(idx, path):
                continue
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                self.skips.add(idx, path, "undecodable: OpenCV could not decode the image")
                continue
            if self._wrong_size(idx, path, image):
                continue
            self.frames_read += 1
            yield Frame(idx, image, str(path))

    def _count_gaps(self, indices: list[int]) -> None:
        """Record the numbering gaps of sorted ``indices`` (and frames the manifest expects after them)."""
        expected_n = self.manifest.num_frames or 0
        self.skips.missing = gaps = Gaps.between(indices, expected_n)
        if not indices:
            if expected_n:
                log.warning("%s: no frames found, manifest expects %d", self.folder, expected_n)
            return
        if expected_n > 2 * len(indices):
            log.warning("%s: num_frames %d but the frames folder holds %d (last index %d): %d counted missing",
                        self.folder / MANIFEST_NAME, expected_n, len(indices), indices[-1], len(gaps))
        elif gaps.ranges:
            shown = ", ".join(str(i) for i in islice(gaps, 10))
            log.warning("%s: %d frame(s) missing from the numbering (%s%s)",
                        self.folder, len(gaps), shown, "..." if len(gaps) > 10 else "")

    # -- video ---------------------------------------------------------------------------------------------------
    def _check_video_pixels(self, path: Path, cap: cv2.VideoCapture) -> None:
        """Refuse a video whose frames (from its header) are above the pixel limit, before decoding one."""
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if width * height > self.config.max_frame_pixels:
            raise CaptureError(f"{path}: video frames of {width}x{height} = {width * height} px are above the pixel "
                               f"limit {self.config.max_frame_pixels} (max_frame_pixels); not decoded")

    def _iter_video(self) -> Iterator[Frame]:
        path = self.folder / self.manifest.source_path
        if not path.is_file():
            raise CaptureError(f"{path}: video file missing")
        if path.stat().st_size == 0:
            raise CaptureError(f"{path}: video file is empty (zero bytes)")
        self._refuse_link(path, "the video")
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                if _mp4_without_index(path):
                    raise CaptureError(
                        f"{path}: cannot open video; an MP4 cut short (power loss) loses its index (moov atom), "
                        "and this one has none, so no frame can be read. Record MKV or fragmented MP4, whose "
                        "frames before a cut stay readable (pepperq simulate --video writes MKV)")
                raise CaptureError(f"{path}: video cannot be opened (corrupt or unsupported codec)")
            self._check_video_pixels(path, cap)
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
                self.skips.missing = Gaps([(n_read, expected)])
                log.warning("%s: video ends after %d of %d frames (truncated?)", path, n_read, expected)
        finally:
            cap.release()


def open_frames(folder: str | Path, manifest: Manifest, start: int = 0, *,
                config: CaptureConfig | None = None, root: str | Path | None = None) -> FrameSource:
    """A :class:`FrameSource` over ``folder``'s frames; iterate it for :class:`Frame` values."""
    return FrameSource(folder, manifest, start=start, config=config, root=root)


def batched(frames: Iterable[Frame], size: int) -> Iterator[list[Frame]]:
    """Group frames into lists of at most ``size`` (the last may be shorter)."""
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    it = iter(frames)
    while batch := list(islice(it, size)):
        yield batch
