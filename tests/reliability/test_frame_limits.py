"""Huge frame numbers and huge frames cost neither memory nor the night.

``num_frames: 10000000000`` or one stray ``frames/9999999999.jpg`` used to make the frame reader build a Python
list of every missing index (7.8 GB RSS, then an empty ``MemoryError`` naming no file), and a 20000x20000 PNG of
389 KB was decoded whole (2.9 GB RSS) before its size was checked. Each read below runs under a memory bound:
the process's address space is capped at its current size plus 1 GB (today's code hits the cap and raises
``MemoryError``), and the Python memory traced while reading must stay far below what a list of the gap holds.
"""

from __future__ import annotations

import contextlib
import json
import logging
import resource
import shutil
import struct
import tracemalloc
import zlib
from pathlib import Path

import pytest

from pepperq.capture.manifest import MAX_NUM_FRAMES, CaptureError, load_manifest
from pepperq.capture.sources import open_frames
from pepperq.config import CaptureConfig
from tests.reliability.night import DATE, per_slice, run_night, store_problems
from tests.reliability.test_bad_input_night import (  # noqa: F401 - the fixtures are used by name
    BAD, BAD_FRAMES, TRUTH, _frames, _rewrite_manifest, bad_folder, night, night_template, the_run, to_png, to_video,
)


def _vm_size() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


@contextlib.contextmanager
def memory_bound(extra_bytes: int = 1 << 30):
    """Cap the address space at its current size + ``extra_bytes`` and trace Python allocations.

    Yields a dict whose ``"peak"`` is the traced peak in bytes once the block ends.
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (_vm_size() + extra_bytes, hard))
    tracemalloc.start()
    out: dict[str, int] = {}
    try:
        yield out
    finally:
        out["peak"] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _read(folder: Path, config: CaptureConfig | None = None):
    source = open_frames(folder, load_manifest(folder), config=config)
    indices = [f.index for f in source]
    return source, indices


# ------------------------------------------------------------------------------------ huge frame numbers
def test_a_stray_frame_numbered_9999999999_is_skipped_naming_it_in_constant_memory(night) -> None:
    captures, _store = night
    folder = bad_folder(captures)
    stray = _frames(folder) / "9999999999.jpg"
    shutil.copy(_frames(folder) / "000010.jpg", stray)
    with memory_bound() as mem:
        source, indices = _read(folder)
    assert mem["peak"] < 50 * 2**20, mem
    assert indices == list(range(BAD_FRAMES)) and len(source.skips.missing) == 0
    [skip] = source.skips.skipped
    assert skip.path == str(stray) and "out of range" in skip.reason and str(MAX_NUM_FRAMES - 1) in skip.reason


def test_a_night_with_a_stray_huge_frame_number_counts_right_and_names_the_file(night) -> None:
    captures, store = night
    stray = _frames(bad_folder(captures)) / "9999999999.jpg"
    shutil.copy(_frames(bad_folder(captures)) / "000010.jpg", stray)
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    run = the_run(store, *BAD)
    assert (run["frames_read"], run["frames_skipped"], run["frames_missing"]) == (BAD_FRAMES, 1, 0)
    [listed] = json.loads(run["skipped_frames"])
    assert listed["path"] == str(stray) and "out of range" in listed["reason"]
    assert per_slice(store) == TRUTH and store_problems(store) == []


def test_num_frames_far_above_the_frames_present_is_counted_in_constant_memory_and_named(night, caplog) -> None:
    captures, _store = night
    folder = bad_folder(captures)
    _rewrite_manifest(folder, num_frames=MAX_NUM_FRAMES)
    with memory_bound() as mem, caplog.at_level(logging.WARNING, "pepperq.capture.sources"):
        source, indices = _read(folder)
    # A list of the 999,930 missing indices alone is ~36 MB of Python objects.
    assert mem["peak"] < 5 * 2**20, mem
    assert indices == list(range(BAD_FRAMES)) and len(source.skips.missing) == MAX_NUM_FRAMES - BAD_FRAMES
    assert f"{folder / 'manifest.json'}: num_frames {MAX_NUM_FRAMES}" in caplog.text
    assert f"the frames folder holds {BAD_FRAMES}" in caplog.text


def test_sparse_numbering_counts_every_gap_in_constant_memory(night) -> None:
    captures, _store = night
    folder = bad_folder(captures)
    frames = _frames(folder)
    for i in range(BAD_FRAMES - 1, 0, -1):  # renumber 0..69 to 0, 14000, 28000, ... (gaps of 13,999)
        (frames / f"{i:06d}.jpg").rename(frames / f"{i * 14000:06d}.jpg")
    _rewrite_manifest(folder, num_frames=None)
    doc = json.loads((folder / "manifest.json").read_text())
    doc.pop("num_frames")
    (folder / "manifest.json").write_text(json.dumps(doc))
    with memory_bound() as mem:
        source, indices = _read(folder)
    assert mem["peak"] < 5 * 2**20, mem
    assert len(indices) == BAD_FRAMES and len(source.skips.missing) == (BAD_FRAMES - 1) * 13999
    assert list(source.skips.missing)[:3] == [1, 2, 3]


def test_a_video_shorter_than_num_frames_counts_the_rest_missing_in_constant_memory(night) -> None:
    captures, _store = night
    folder = bad_folder(captures)
    to_video(folder)
    _rewrite_manifest(folder, num_frames=MAX_NUM_FRAMES)
    with memory_bound() as mem:
        source, indices = _read(folder)
    assert mem["peak"] < 5 * 2**20, mem
    assert len(indices) == BAD_FRAMES and len(source.skips.missing) == MAX_NUM_FRAMES - BAD_FRAMES


# ------------------------------------------------------------------------------------ huge frames
def _png_of_one_colour(path: Path, width: int, height: int) -> None:
    """A valid greyscale PNG of ``width`` x ``height`` written row by row (never a full image in memory)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row = b"\x00" + b"\x00" * width  # filter byte + one byte per pixel
    z = zlib.compressobj(1)
    block = row * 200
    with open(path, "wb") as fh:
        fh.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)))
        data = b"".join(z.compress(block) for _ in range(height // 200)) + z.compress(row * (height % 200)) + z.flush()
        fh.write(chunk(b"IDAT", data) + chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def huge_png(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("huge") / "huge.png"
    _png_of_one_colour(path, 20000, 20000)
    return path


def _jpeg_claiming(source: Path, width: int, height: int) -> bytes:
    """A real JPEG whose frame header (SOF0) is patched to claim ``width`` x ``height``."""
    data = bytearray(source.read_bytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def test_a_jpeg_whose_header_claims_20000x20000_is_refused_undecoded(night) -> None:
    captures, _store = night
    folder = bad_folder(captures)
    frame = _frames(folder) / "000010.jpg"
    frame.write_bytes(_jpeg_claiming(frame, 20000, 20000))
    with memory_bound(extra_bytes=400 * 2**20) as mem:
        source, indices = _read(folder)
    assert mem["peak"] < 50 * 2**20, mem
    assert indices == [i for i in range(BAD_FRAMES) if i != 10]
    [skip] = source.skips.skipped
    assert skip.path == str(frame) and skip.reason.startswith("too large: 20000x20000 = 400000000 px")


def test_a_pixel_limit_in_the_farm_config_is_range_checked(tmp_path: Path) -> None:
    from pepperq.config import ConfigError, load_farm_config

    toml = tmp_path / "farm.toml"
    toml.write_text("[capture]\nmax_frame_pixels = 10\n")
    with pytest.raises(ConfigError, match=r"farm\.toml\.capture: CaptureConfig: max_frame_pixels = 10 is out of range"):
        load_farm_config(toml)
    toml.write_text("[capture]\nmax_frame_pixels = 1000000\nfollow_symlinks = true\n")
    assert load_farm_config(toml).capture == CaptureConfig(max_frame_pixels=1_000_000, follow_symlinks=True)


def test_a_20000x20000_png_is_refused_from_its_header_in_bounded_memory(night, huge_png: Path) -> None:
    captures, _store = night
    folder = bad_folder(captures)
    to_png(folder)
    frame = _frames(folder) / "000010.png"
    shutil.copy(huge_png, frame)
    assert frame.stat().st_size < 2 * 2**20  # 400 M pixels in a small file
    # Room for every frame of the capture, not for one 400 Mpx image (1.2 GB decoded as BGR).
    with memory_bound(extra_bytes=400 * 2**20) as mem:
        source, indices = _read(folder)
    assert mem["peak"] < 50 * 2**20, mem
    assert indices == [i for i in range(BAD_FRAMES) if i != 10]
    [skip] = source.skips.skipped
    assert skip.path == str(frame) and skip.reason.startswith("too large:") and "20000x20000" in skip.reason


def test_a_capture_whose_frame_size_is_above_the_configured_pixel_limit_is_refused(night) -> None:
    captures, _store = night
    folder = bad_folder(captures)  # 160x120 frames = 19,200 px each
    with pytest.raises(CaptureError) as err:
        _read(folder, CaptureConfig(max_frame_pixels=10_000))
    assert str(err.value).startswith(f"{folder / 'manifest.json'}: frame_size 160x120 = 19200 px is above the pixel "
                                     "limit 10000")


def test_a_night_with_a_huge_png_counts_right_and_names_the_file(night, huge_png: Path) -> None:
    captures, store = night
    to_png(bad_folder(captures))
    frame = _frames(bad_folder(captures)) / "000010.png"
    shutil.copy(huge_png, frame)
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    [listed] = json.loads(the_run(store, *BAD)["skipped_frames"])
    assert listed["path"] == str(frame) and "too large" in listed["reason"]
    assert per_slice(store) == TRUTH and store_problems(store) == []
