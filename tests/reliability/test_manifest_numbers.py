"""Every number in a manifest is finite and in its documented range; ``start_time`` lies in the folder's night.

A NaN, an Infinity or 1e308 in ``length_m`` used to reach the store and break that night's report and every
later one. Now each is refused where it enters: the manifest, naming the file, the key and the value, and in a
night the sub-region fails alone at planning while the rest is counted.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pepperq.capture.manifest import CaptureError, load_manifest
from tests.reliability.night import DATE, run_night
from tests.reliability.test_bad_input_night import (  # noqa: F401 - the fixtures are used by name
    _check_failed_alone, _rewrite_manifest, bad_folder, night, night_template,
)

NAN, INF = float("nan"), float("inf")

#: (key, bad value, words of the message); one per key and kind of bad number.
BAD_NUMBERS = {
    "length-nan": ("length_m", NAN, "length_m must be a finite number in (0, 10000]"),
    "length-inf": ("length_m", INF, "length_m must be a finite number"),
    "length-minus-inf": ("length_m", -INF, "length_m must be a finite number"),
    "length-1e308": ("length_m", 1e308, "length_m must be a finite number in (0, 10000]"),
    "length-zero": ("length_m", 0, "length_m must be a finite number in (0, 10000]"),
    "length-negative": ("length_m", -3.5, "got -3.5"),
    "offset-nan": ("row_offset_m", NAN, "row_offset_m must be a finite number in [0, 10000]"),
    "offset-inf": ("row_offset_m", INF, "row_offset_m must be a finite number"),
    "offset-1e308": ("row_offset_m", 1e308, "got 1e+308"),
    "offset-negative": ("row_offset_m", -1.0, "row_offset_m must be a finite number in [0, 10000]"),
    "fps-nan": ("frame_rate_hz", NAN, "frame_rate_hz must be in (0, 1000]"),
    "fps-inf": ("frame_rate_hz", INF, "frame_rate_hz must be in (0, 1000]"),
    "fps-1e308": ("frame_rate_hz", 1e308, "frame_rate_hz must be in (0, 1000]"),
    "fps-1e-300": ("frame_rate_hz", 1e-300, "(at least 0.1 Hz), got 1e-300"),
    "frames-1e10": ("num_frames", 10_000_000_000, "num_frames must be >= 0 and at most 1000000, got 10000000000"),
    "frames-nan": ("num_frames", NAN, "'num_frames' must be int"),
}


def _write(folder: Path, key: str, value) -> Path:
    """Set one manifest key; json.dumps writes NaN / Infinity literals, as a careless writer would."""
    path = folder / "manifest.json"
    doc = json.loads(path.read_text())
    doc[key] = value
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("key, value, words", list(BAD_NUMBERS.values()), ids=list(BAD_NUMBERS))
def test_a_bad_number_is_refused_naming_the_manifest_key_and_value(night, key, value, words) -> None:
    captures, _store = night
    path = _write(bad_folder(captures), key, value)
    with pytest.raises(CaptureError) as err:
        load_manifest(path.parent)
    text = str(err.value)
    assert text.startswith(str(path)) and key in text and words in text, text


@pytest.mark.parametrize("key, value, words", [BAD_NUMBERS[k] for k in ("length-nan", "offset-1e308", "fps-1e-300")],
                         ids=["length-nan", "offset-1e308", "fps-1e-300"])
def test_a_night_with_a_bad_number_fails_that_sub_region_alone_at_planning(night, key, value, words) -> None:
    captures, store = night
    _write(bad_folder(captures), key, value)
    out = run_night(captures, DATE, store)
    assert [(i["row"], i["sub_region"]) for i in out["plan"]["invalid"]] == [("r01", "s02")]
    _check_failed_alone(captures, store, out, ["manifest.json", key, words])


#: start_time against the date folder 2026-12-01 (a night runs from that evening past midnight).
START_TIMES = {
    "weeks-before": ("2026-11-20T22:00:00+10:00", "is on 2026-11-20, not in the night of 2026-12-01"),
    "the-evening-before": ("2026-11-30T22:00:00+10:00", "is on 2026-11-30, not in the night of 2026-12-01"),
    "two-days-later": ("2026-12-03T01:00:00+10:00", "is on 2026-12-03, not in the night of 2026-12-01"),
}


@pytest.mark.parametrize("start, words", list(START_TIMES.values()), ids=list(START_TIMES))
def test_a_start_time_outside_the_folders_night_is_refused(night, start, words) -> None:
    captures, store = night
    _rewrite_manifest(bad_folder(captures), start_time=start)
    out = run_night(captures, DATE, store)
    _check_failed_alone(captures, store, out, ["manifest.json", "start_time", words])


@pytest.mark.parametrize("start", ["2026-12-01T05:00:00+10:00", "2026-12-01T23:59:00+10:00",
                                   "2026-12-02T02:30:00+10:00", "2026-12-01T13:00:00+00:00"],
                         ids=["morning-of-the-date", "before-midnight", "after-midnight", "utc-offset-0"])
def test_a_start_time_in_the_folders_night_is_accepted(night, start) -> None:
    captures, _store = night
    _rewrite_manifest(bad_folder(captures), start_time=start)
    assert load_manifest(bad_folder(captures)).start_time.isoformat() == start
