"""Symlinks inside a sub-region that lead outside the capture root: refused by default, read when asked.

A frames folder linked to another disk or a frame linked to ``/etc/passwd`` used to be followed silently. The
policy now: a link that resolves outside the capture root (and outside the sub-region's own folder) is not read,
naming the link and its target: a frame is skipped (``symlink`` in the run record), the frames folder or the
video fails the sub-region alone. ``CaptureConfig.follow_symlinks`` (``run_sub_region(capture={"follow_symlinks":
True})``, the flows' ``--follow-symlinks``) reads them. Links that stay inside the capture root are always read.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from pepperq import pipeline
from tests.reliability.night import DATE, per_slice, run_night, store_problems
from tests.reliability.test_bad_input_night import (  # noqa: F401 - the fixtures are used by name
    BAD, BAD_FRAMES, TRUTH, _check_failed_alone, _frames, bad_folder, night, night_template, the_run, to_video,
)

FOLLOW = {"follow_symlinks": True}


def _outside(captures: Path) -> Path:
    """A folder beside the capture root (not inside it)."""
    place = captures.parent / "elsewhere"
    place.mkdir(exist_ok=True)
    return place


def _run_bad_one(captures: Path, store: Path, capture: dict | None) -> dict:
    return pipeline.run_sub_region(captures, DATE, BAD[0], BAD[1], store, model="oracle", capture=capture)


# ------------------------------------------------------------------------------------ a frame linked outside
def _frame_to_passwd(captures: Path) -> Path:
    link = _frames(bad_folder(captures)) / "000010.jpg"
    link.unlink()
    link.symlink_to("/etc/passwd")
    return link


def test_a_frame_linked_to_etc_passwd_is_skipped_naming_the_link_and_target(night) -> None:
    captures, store = night
    link = _frame_to_passwd(captures)
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    run = the_run(store, *BAD)
    [listed] = json.loads(run["skipped_frames"])
    assert listed["path"] == str(link) and listed["reason"].startswith("symlink: links to /etc/passwd, outside")
    assert json.loads(run["skip_reasons"]) == {"symlink": 1}
    assert per_slice(store) == TRUTH and store_problems(store) == []


def test_a_frame_linked_outside_is_read_with_follow_symlinks(night) -> None:
    captures, store = night
    link = _frames(bad_folder(captures)) / "000010.jpg"
    target = _outside(captures) / "000010.jpg"
    shutil.move(link, target)
    link.symlink_to(target)
    refused = _run_bad_one(captures, store, None)
    assert (refused["frames_read"], refused["frames_skipped"]) == (BAD_FRAMES - 1, 1)
    followed = _run_bad_one(captures, store, FOLLOW)
    assert (followed["frames_read"], followed["frames_skipped"]) == (BAD_FRAMES, 0)
    assert followed["counts"]["total"] == TRUTH[BAD]


def test_with_follow_symlinks_etc_passwd_is_read_and_skipped_as_not_an_image(night) -> None:
    captures, store = night
    _frame_to_passwd(captures)
    res = _run_bad_one(captures, store, FOLLOW)
    assert res["skip_reasons"] == {"not a JPEG": 1} and res["counts"]["total"] == TRUTH[BAD]


# ------------------------------------------------------------------------------------ a folder or video linked outside
def _frames_folder_outside(captures: Path) -> Path:
    frames = _frames(bad_folder(captures))
    target = _outside(captures) / "frames"
    shutil.move(frames, target)
    frames.symlink_to(target, target_is_directory=True)
    return target


def test_a_frames_folder_linked_outside_fails_the_sub_region_alone_naming_the_target(night) -> None:
    captures, store = night
    target = _frames_folder_outside(captures)
    out = run_night(captures, DATE, store)
    _check_failed_alone(captures, store, out, [f"the frames folder is a symlink to {target}", "--follow-symlinks"])


def test_a_frames_folder_linked_outside_is_read_with_follow_symlinks(night) -> None:
    captures, store = night
    _frames_folder_outside(captures)
    res = _run_bad_one(captures, store, FOLLOW)
    assert res["frames_read"] == BAD_FRAMES and res["counts"]["total"] == TRUTH[BAD]
    assert store_problems(store) == []


def test_a_video_linked_outside_is_refused_and_read_with_follow_symlinks(night) -> None:
    captures, store = night
    video = to_video(bad_folder(captures))
    target = _outside(captures) / video.name
    shutil.move(video, target)
    video.symlink_to(target)
    out = run_night(captures, DATE, store)
    _check_failed_alone(captures, store, out, [f"the video is a symlink to {target}", "--follow-symlinks"])
    res = _run_bad_one(captures, store, FOLLOW)
    assert res["frames_read"] == BAD_FRAMES and res["counts"]["total"] == TRUTH[BAD]


def test_links_inside_the_capture_root_are_read(night) -> None:
    captures, store = night
    frames = _frames(bad_folder(captures))
    keep = captures / DATE / "shared-frames"  # inside the capture root, not a row of sub-regions
    keep.mkdir()
    shutil.move(frames / "000010.jpg", keep / "000010.jpg")
    (frames / "000010.jpg").symlink_to(os.path.relpath(keep / "000010.jpg", frames))
    res = _run_bad_one(captures, store, None)
    assert (res["frames_read"], res["frames_skipped"]) == (BAD_FRAMES, 0)
