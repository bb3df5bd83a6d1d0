import dataclasses
import gc
import resource
import weakref

import cv2
import numpy as np
import pytest

from pepperq.capture.manifest import CaptureError
from pepperq.capture.sources import batched, open_frames

from .helpers import H, W, frame_image, make_frames_capture, make_video_capture


def read_all(folder, manifest):
    src = open_frames(folder, manifest)
    frames = list(src)
    return src, frames


def test_frames_in_order(tmp_path):
    m = make_frames_capture(tmp_path, n=6, ext="png")
    src, frames = read_all(tmp_path, m)
    assert [f.index for f in frames] == list(range(6))
    assert np.array_equal(frames[3].image, frame_image(3)), "PNG is lossless"
    assert src.skips.num_skipped == 0 and list(src.skips.missing) == []


def test_zero_byte_truncated_wrong_size_and_non_image_are_skipped_and_named(tmp_path):
    m = make_frames_capture(tmp_path, n=8)
    fr = tmp_path / "frames"
    (fr / "000001.jpg").write_bytes(b"")
    data = (fr / "000002.jpg").read_bytes()
    (fr / "000002.jpg").write_bytes(data[: len(data) // 2])
    cv2.imwrite(str(fr / "000003.jpg"), frame_image(3, W * 2, H))
    (fr / "000004.jpg").write_bytes(b"this is not a jpeg at all, just text" * 10)
    (fr / "notes.txt").write_text("operator notes")
    src, frames = read_all(tmp_path, m)
    assert [f.index for f in frames] == [0, 5, 6, 7], "the rest of the sub-region is still read"
    reasons = {s.path.rsplit("/", 1)[-1]: s.reason for s in src.skips.skipped}
    assert reasons["000001.jpg"].startswith("empty")
    assert reasons["000002.jpg"].startswith("truncated")
    assert reasons["000003.jpg"] == f"wrong size: expected {W}x{H}, got {2 * W}x{H}"
    assert reasons["000004.jpg"].startswith("not a JPEG")
    assert reasons["notes.txt"].startswith("ignored: non-image file")
    assert src.skips.reasons() == {"empty": 1, "truncated": 1, "wrong size": 1, "not a JPEG": 1, "ignored": 1}


def test_gap_in_numbering_is_reported(tmp_path, caplog):
    m = make_frames_capture(tmp_path, n=6)
    (tmp_path / "frames" / "000002.jpg").unlink()
    (tmp_path / "frames" / "000005.jpg").unlink()  # the last one: only the manifest's num_frames knows
    src, frames = read_all(tmp_path, m)
    assert [f.index for f in frames] == [0, 1, 3, 4]
    assert list(src.skips.missing) == [2, 5]
    assert "2 frame(s) missing" in caplog.text


def test_duplicate_index_keeps_first(tmp_path):
    m = make_frames_capture(tmp_path, n=3)
    cv2.imwrite(str(tmp_path / "frames" / "0000001.jpg"), frame_image(9))  # index 1 again, other zero padding
    src, frames = read_all(tmp_path, m)
    assert [f.index for f in frames] == [0, 1, 2]
    dup = [s for s in src.skips.skipped if s.reason.startswith("duplicate")]
    assert len(dup) == 1 and "frame index 1 already given" in dup[0].reason


def test_missing_frames_folder_is_an_error_naming_it(tmp_path):
    m = make_frames_capture(tmp_path, n=2)
    for p in (tmp_path / "frames").iterdir():
        p.unlink()
    (tmp_path / "frames").rmdir()
    with pytest.raises(CaptureError, match="frames folder missing"):
        list(open_frames(tmp_path, m))


def test_empty_sub_region_yields_nothing(tmp_path):
    m = make_frames_capture(tmp_path, n=0)
    src, frames = read_all(tmp_path, m)
    assert frames == [] and src.frames_read == 0


def test_video_streams_in_order(tmp_path):
    m = make_video_capture(tmp_path, n=12)
    src, frames = read_all(tmp_path, m)
    assert [f.index for f in frames] == list(range(12))
    assert frames[0].image.shape == (H, W, 3)


def test_truncated_video_reads_what_it_can(tmp_path):
    m = make_video_capture(tmp_path, n=30)
    path = tmp_path / "video.avi"
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    src = open_frames(tmp_path, m)
    frames = list(src)
    assert 0 < len(frames) < 30
    assert list(src.skips.missing) == list(range(len(frames), 30))


@pytest.mark.parametrize("content", [b"", b"garbage" * 100], ids=["zero-byte", "garbage"])
def test_unreadable_video_is_an_error_naming_the_file(tmp_path, content):
    m = make_video_capture(tmp_path, n=3)
    (tmp_path / "video.avi").write_bytes(content)
    with pytest.raises(CaptureError, match="video.avi"):
        list(open_frames(tmp_path, m))


def test_streaming_holds_at_most_a_batch(tmp_path):
    """Frames are released as the consumer moves on: the source never accumulates them."""
    m = make_video_capture(tmp_path, n=200)
    alive = []
    max_alive = 0
    for batch in batched(open_frames(tmp_path, m), 4):
        alive = [r for r in alive if r() is not None] + [weakref.ref(f.image) for f in batch]
        del batch
        gc.collect()
        max_alive = max(max_alive, sum(r() is not None for r in alive))
    assert max_alive <= 4


@pytest.mark.slow
def test_long_video_bounded_memory(tmp_path):
    """A 20 000-frame video streams without loading it whole (RSS grows far less than the decoded size)."""
    m = make_video_capture(tmp_path, n=20000, w=160, h=120)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n = sum(1 for _ in open_frames(tmp_path, m))
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert n == 20000
    decoded_kb = 20000 * 160 * 120 * 3 / 1024  # ~1.1 GB if held
    assert grown_kb < decoded_kb / 20


def test_batched_rejects_zero():
    with pytest.raises(ValueError):
        list(batched([], 0))


def test_a_video_above_the_pixel_limit_is_refused_before_decoding(tmp_path):
    from pepperq.config import CaptureConfig

    m = make_video_capture(tmp_path, n=3)  # 32x24 = 768 px frames
    small = dataclasses.replace(m, frame_size=(8, 8))  # the manifest's size is within the limit, the video's not
    with pytest.raises(CaptureError, match=r"video\.avi: video frames of 32x24 = 768 px are above the pixel limit 100"):
        list(open_frames(tmp_path, small, config=CaptureConfig(max_frame_pixels=100)))
