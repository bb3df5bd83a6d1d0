"""The motion sweep: count error of each motion source and of the baselines on synthetic parallax rows.

Ground-truth boxes (with the simulator's misses, jitter and leaf-split fragments) of
:func:`pepperq.simulate.detections.parallax_sequence` runs -- fruit at two depths seen by a pinhole
camera, shake, varying speed with a stop -- are tracked by the paper tracker with each motion source
and by ``trackers``' ByteTrack and BoT-SORT (with its CMC on the frames), at every speed (fruit widths
per frame at the reference depth) and frame rate of the grid. Every tracker counts with the same
centre-line rule; the truth is the fruit whose true centre crosses the line.

The frame rate enters through time: the speed varies with a period of ``SPEED_PERIOD_S`` seconds and
stops for ``STOP_S`` seconds (fewer frames at 5 fps than at 30), and the baselines' buffers are in
seconds. The per-frame speed is the grid's.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from pepperq.config import TrackerConfig
from pepperq.simulate.detections import ParallaxSequence, parallax_sequence
from pepperq.track.registry import make_tracker
from pepperq.track.sequence import track_sequence

__all__ = ["SWEEP_TRACKER", "SweepRow", "count_run", "sweep", "sweep_sequences", "variants"]

#: Seconds per cycle of the speed variation (+/- 30 %), and of the robot's stop in each run.
SPEED_PERIOD_S = 8.0
STOP_S = 1.0
#: Travel of each run along the row, px at the reference depth (about 4 frame widths).
TRAVEL_PX = 2400.0

#: The speed-free settings the sweep runs the paper tracker with (no farm's counts tuned them; see the README).
#: Tracks are placed on the row by odometry + depth where the run has them (``row_position``, the centre line
#: otherwise), so no stop zone is needed to keep a fruit leaving the frame from counting twice: with the stop
#: zone a fast robot's fruit seen only near the left edge started no track (renderer-2 farm seed 1507, 1.5 fruit
#: widths per frame, ground-truth boxes, odometry: -25.0 % with the centre line and the zone, +0.8 % without).
#: Tracks at one place are joined before confirmation (``row_merge_widths``), after which a fruit needs only a
#: tenth of its expected frames (``min_track_visible_frac`` 0.15 -> 0.1 on the same farm: -2.2 / -3.1 / -1.6 %
#: -> +0.7 / 0.0 / -1.2 % at 0.2 / 1.0 / 1.5 fruit widths per frame). The join, the confirmation and the gap limit
#: were then chosen together on the same farm by the fruit each setting gets wrong (:mod:`.fruit_errors`: second
#: tracks of one fruit + fruit with no counted track, which a total hides by cancelling): ``row_merge_widths``
#: 0.25 -> 0.6, ``min_track_visible_frac`` 0.1 -> 0.06, ``max_unseen_visible_frac`` 0.15 -> 0.25: 35 -> 18 wrong
#: fruit on its three cells (0.2, 1.0, 1.5 fruit widths per frame at 10 fps, 783 fruit, odometry). The held farms'
#: figures (``benchmarks/bench_motion_farm.py``) are in the README.
SWEEP_TRACKER = TrackerConfig(
    min_match_iou=0.2, merge_iou=0.3, boundary_containment=0.9, start_zone_frac=0.1, stop_zone_frac=0.0,
    max_unseen_frames=3, max_unseen_visible_frac=0.25, min_score=0.5, count_rule="row_position",
    gate_distance=1.0, absorb_fragments=0.8, min_track_visible_frac=0.06, min_track_detections=1,
    row_merge_widths=0.6,
)


def variants(base: TrackerConfig = SWEEP_TRACKER, with_odometry: bool = True) -> dict[str, tuple[str, TrackerConfig]]:
    """Sweep column -> (tracker name, settings): the paper tracker plain and with each motion source,
    then the baselines."""
    out = {"plain": ("paper", dataclasses.replace(base, motion="none"))}
    for m in ("phase", "detections", "flow") + (("odometry",) if with_odometry else ()) + ("auto",):
        out[m] = ("paper", dataclasses.replace(base, motion=m))
    out["bytetrack"] = ("bytetrack", base)
    out["botsort"] = ("botsort", base)
    return out


def sweep_sequences(speed: float, fps: float, seeds: tuple[int, ...], **kw) -> list[ParallaxSequence]:
    """One parallax run per seed at ``speed`` fruit widths per frame and ``fps``."""
    fruit_w = kw.pop("fruit_width_px", 40.0)
    frames = int(np.clip(round(TRAVEL_PX / (speed * fruit_w)), 30, 2000))
    out = []
    for s in seeds:
        out.append(parallax_sequence(num_frames=frames, speed_fruit_widths=speed, fruit_width_px=fruit_w,
                                     frame_rate_hz=fps, speed_period_s=SPEED_PERIOD_S,
                                     stop_fraction=min(0.3, STOP_S * fps / frames), seed=s, **kw))
    return out


def count_run(seq: ParallaxSequence, tracker: str, cfg: TrackerConfig) -> tuple[int, float]:
    """(fruit counted, seconds spent in the tracker) for one run."""
    t = make_tracker(tracker, cfg, seq.frame_size, seq.direction, 3, frame_rate_hz=seq.frame_rate_hz)
    images = cfg.motion_needs_images if tracker == "paper" else bool(getattr(t, "wants_images", False))
    odometry = cfg.needs_odometry  # the baselines use odometry only to count (row_position)
    frames = [(i, d, seq.image(i) if images else None, seq.camera(i) if odometry else None)
              for i, d in enumerate(seq.detections)]
    t0 = time.perf_counter()
    tracks = track_sequence(frames, t, 3, use_images=images, num_frames=seq.num_frames)
    return sum(1 for tr in tracks if tr.counted), time.perf_counter() - t0


@dataclass(frozen=True)
class SweepRow:
    speed: float
    fps: float
    truth: int
    counts: dict[str, int]
    seconds: dict[str, float]

    def error_pct(self, name: str) -> float:
        return 100.0 * (self.counts[name] - self.truth) / max(self.truth, 1)

    def to_json(self) -> dict:
        return {"speed_fruit_widths_per_frame": self.speed, "fps": self.fps, "truth": self.truth,
                "counts": self.counts, "error_pct": {k: round(self.error_pct(k), 2) for k in self.counts},
                "tracker_seconds": {k: round(v, 4) for k, v in self.seconds.items()}}


def sweep(speeds, fps_list, seeds=(0, 1, 2), names: tuple[str, ...] | None = None, base: TrackerConfig = SWEEP_TRACKER,
          progress=None, **seq_kw) -> list[SweepRow]:
    """Every (speed, fps) cell: the truth and each variant's count, summed over the seeds' runs."""
    cols = variants(base)
    if names:
        cols = {k: v for k, v in cols.items() if k in names}
    rows = []
    for speed in speeds:
        for fps in fps_list:
            seqs = sweep_sequences(speed, fps, tuple(seeds), **seq_kw)
            truth = sum(s.truth_count() for s in seqs)
            counts, secs = {}, {}
            for name, (tracker, cfg) in cols.items():
                c = s_ = 0.0
                for s in seqs:
                    n, dt = count_run(s, tracker, cfg)
                    c += n
                    s_ += dt
                counts[name], secs[name] = int(c), s_
            row = SweepRow(float(speed), float(fps), int(truth), counts, secs)
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows
