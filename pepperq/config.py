"""Configuration: one frozen dataclass per component, loaded from TOML at the edge.

Library code receives these objects; it never reads environment variables or files for its settings.
Unknown keys and out-of-range values are refused with a message naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, Mapping, TypeVar

__all__ = [
    "ConfigError",
    "CountRule",
    "DetectorVariant",
    "MotionSource",
    "QualityFusion",
    "TrackerConfig",
    "DetectorConfig",
    "LabourConfig",
    "LIMIT_TWINS",
    "CaptureConfig",
    "FarmConfig",
    "farm_tracker",
    "from_mapping",
    "load_farm_config",
    "settings_hash",
    "settings_hash_of_record",
]

T = TypeVar("T")

#: Which tracks count as fruit of a sub-region (see :attr:`TrackerConfig.count_rule`).
CountRule = Literal["centre_line", "row_position", "all_tracks"]
#: How a track's per-frame qualities become its quality (see :attr:`TrackerConfig.quality_fusion`).
QualityFusion = Literal["majority", "mean_probs"]
#: Where the tracker's motion prediction comes from (see :attr:`TrackerConfig.motion`).
MotionSource = Literal["none", "phase", "detections", "flow", "odometry", "auto"]
#: The paper's two networks (see :attr:`DetectorConfig.variant`).
DetectorVariant = Literal["parallel", "multiclass"]


class ConfigError(ValueError):
    """A configuration value or file is invalid; the message names the source and the key."""


def _check_range(source: str, key: str, value: float, lo: float | None, hi: float | None) -> None:
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{source}: {key} = {value!r} is out of range [{lo}, {hi}]")


def _check_choice(source: str, key: str, value: object, options: Any) -> None:
    """Refuse ``value`` unless it is one of the ``Literal`` type ``options``' values (type hints are not enforced)."""
    choices = typing.get_args(options)
    if value not in choices:
        raise ConfigError(f"{source}: {key} must be {' or '.join(repr(c) for c in choices)}, got {value!r}")


#: ``TrackerConfig``'s speed-free track limits and the frame-counted limit each replaces, with the value that
#: turns the frame-counted one off: (speed-free field, frame-counted field, off value). Only one of a pair may be set.
LIMIT_TWINS: tuple[tuple[str, str, int], ...] = (
    ("min_track_visible_frac", "min_track_detections", 1),
    ("relink_max_gap_visible_frac", "relink_max_gap_frames", 0),
    ("relink_max_overlap_visible_frac", "relink_max_overlap_frames", 0),
)


@dataclass(frozen=True)
class TrackerConfig:
    """The paper's tracking-via-detection parameters (Methods -> Tracking via Detection).

    Defaults are the paper's tuned values (Results -> Experiment II).
    """

    #: Stage 1: a track takes a detection when their IoU is above this (paper: gamma_dt = 0.3).
    min_match_iou: float = 0.3
    #: Stage 2: an unmatched detection is dropped if its IoU with an active track exceeds this (gamma_merge = 0.4).
    merge_iou: float = 0.4
    #: Stage 2: ... or if Area(T & D) / Area(D) exceeds this for an active track (gamma_bndry = 0.5).
    boundary_containment: float = 0.5
    #: Fraction of the frame width on the side fruit enter where new tracks are not started (Z_start = 0.2).
    start_zone_frac: float = 0.2
    #: Fraction of the frame width before the leaving edge where detections and tracks are removed (Z_stop = 0.15).
    stop_zone_frac: float = 0.15
    #: A track not matched for this many frames becomes inactive (paper: three frames).
    max_unseen_frames: int = 3
    #: Detections below this fruit score are ignored by the tracker.
    min_score: float = 0.5
    #: Predict track positions from the image shift between frames before association (beyond the paper).
    #: Kept for old configs: ``true`` means ``motion = "phase"`` unless ``motion`` names a source; it is
    #: then read as ``motion`` and stored as false (``motion`` alone says what runs; :attr:`motion_on`).
    motion_compensation: bool = False
    #: Where each track's shift since the last frame comes from (beyond the paper; pepperq.track.motion):
    #: "none" (the paper: tracks hold their box), "phase" (whole-image phase correlation, then each
    #: track's own velocity), "detections" (the shift that best overlaps this frame's boxes with the last
    #: frame's, with outlier rejection, scaled per track by its measured parallax), "flow" (sparse
    #: Lucas-Kanade flow of points inside each track's box), "odometry" (f * camera travel / depth at the
    #: track's box, from the capture's odometry and depth frames), "auto" (odometry when the frame has it,
    #: else flow when there is an image, else detections).
    motion: MotionSource = "none"
    #: Second-chance association (beyond the paper): a track left unmatched by the IoU stage takes the
    #: nearest unmatched detection whose centre lies within this many box sizes of its predicted centre
    #: (similar height, same row band), instead of that detection starting a new track: the visible part
    #: of a fruit a leaf splits is off its centre and fails the IoU test. 0 disables it (paper).
    gate_distance: float = 0.0
    #: Fragment absorption (beyond the paper): a detection that would start a track but lies (this
    #: fraction of its area) inside the *predicted* box of a track matched in this frame is a part of
    #: that fruit a leaf split off: it starts no track and the track's box becomes the union of its
    #: parts. The paper's gamma_bndry tests only the matched track's new (fragment) box. 0 disables it.
    absorb_fragments: float = 0.0
    #: Quality fusion over a track: "majority" (paper) or "mean_probs".
    quality_fusion: QualityFusion = "majority"
    #: Tracks matched in fewer frames than this are dropped at the end of the run as spurious
    #: (beyond the paper, which keeps every track: 1).
    min_track_detections: int = 1
    #: Tracks whose mean fruit score over their detected frames is below this are dropped at the
    #: end of the run (beyond the paper, which stores the score per track; 0 keeps all).
    min_track_mean_score: float = 0.0
    #: Per-quality mean-score limits, one per quality class in the farm's order (green, mixed, red by
    #: default), used instead of ``min_track_mean_score`` for a track of that fused quality; empty:
    #: the single limit for every quality. Detector scores are not calibrated alike across qualities
    #: (a green fruit on green leaves scores lower than a red one), so one limit drops partly hidden
    #: green fruit while it still keeps red double counts.
    min_track_mean_score_per_quality: tuple[float, ...] = ()
    #: Which tracks count as fruit of the sub-region. "centre_line": a track whose box centre crosses
    #: the vertical line at count_line_frac of the width during the run (extrapolated at the track's
    #: velocity when the crossing itself was not seen), so contiguous sub-regions of a row never count a
    #: fruit twice (the simulator's ground-truth rule). "row_position" (beyond the paper): a track whose
    #: position along the row (odometry + its offset from the principal point x depth / f) lies in the
    #: stretch the camera's centre travelled during the run; tracks without depth, and runs without
    #: odometry, fall back to "centre_line". "all_tracks": every track (the paper, whose runs were
    #: counted on their own).
    count_rule: CountRule = "centre_line"
    #: Position of the counting line as a fraction of the image width.
    count_line_frac: float = 0.5
    #: With "row_position": a track that starts after another ended, while that one's fruit is still in
    #: view, its place on the row within this many fruit widths of the other's, at the same height in the
    #: image and the same depth, is the same fruit (lost behind a leaf, or between two frames of a fast
    #: robot): the two are joined before the tracks are confirmed and counted; 0: off.
    row_merge_widths: float = 0.25
    #: Offline re-linking after the run (beyond the paper): join a track that ended to one that
    #: started at most this many frames later near its predicted position; 0 disables it (paper).
    relink_max_gap_frames: int = 0
    #: Re-linking: how far the new track's first box may lie from where the ended track was heading,
    #: in box sizes (plus 15 % of the distance travelled in the gap, for the velocity's error).
    relink_max_distance: float = 1.0
    #: Re-linking: the two boxes' areas may differ by at most this factor.
    relink_max_area_ratio: float = 2.0
    #: Re-linking: the later track may also start while the earlier one is still seen, in its last
    #: this many detected frames (a second box on the fruit took over: a leaf split it, or its box
    #: jumped past the IoU test); their boxes are then compared in the same frame. 0: only after it.
    relink_max_overlap_frames: int = 0
    #: Offline forward-backward pass (beyond the paper): also track the run's detections in reverse
    #: (frames backwards, zones swapped) and merge every forward and backward track that share at
    #: least this many detections (a fruit the forward pass split in two is usually one backward
    #: track, and the other way round); 0 disables it (paper).
    backward_min_shared: int = 0
    #: Speed-free track confirmation (beyond the paper): a track must be detected in at least this
    #: fraction of the frames a fruit moving at its measured speed stays in the counting region
    #: (width minus the zones); replaces ``min_track_detections`` when > 0, so one value holds from a
    #: slow to a fast robot and from 30 to 5 fps. 0: use ``min_track_detections`` (frames).
    min_track_visible_frac: float = 0.0
    #: Speed-free re-linking gap: ``relink_max_gap_frames`` as this fraction of the expected visible frames
    #: at the run's measured speed (when > 0; at least 1 frame).
    relink_max_gap_visible_frac: float = 0.0
    #: Speed-free re-linking overlap: ``relink_max_overlap_frames`` as this fraction of them (when > 0).
    relink_max_overlap_visible_frac: float = 0.0
    #: Speed-free track death: a track dies after ``max(max_unseen_frames, this fraction of the expected
    #: visible frames)`` misses, the frames from the motion estimate's running speed (when > 0), so a
    #: fruit behind a leaf survives as long in travel at 0.2 as at 1.5 fruit widths per frame.
    max_unseen_visible_frac: float = 0.0

    @property
    def motion_on(self) -> bool:
        """Does the tracker predict track positions (any motion source)?"""
        return self.motion != "none"

    @property
    def needs_odometry(self) -> bool:
        """Does the tracker read the frames' odometry + depth (motion ``odometry`` / ``auto``, or the
        ``row_position`` counting rule)?"""
        return self.motion in ("odometry", "auto") or self.count_rule == "row_position"

    @property
    def motion_needs_images(self) -> bool:
        """Does the motion source read the frames' images (phase correlation, optical flow, auto)?"""
        return self.motion in ("phase", "flow", "auto")

    def mean_score_limits(self, num_qualities: int) -> float | tuple[float, ...]:
        """The track mean-score limit: one number, or one per quality index.

        Raises:
            ConfigError: ``min_track_mean_score_per_quality`` is set but not one value per quality.
        """
        per_q = self.min_track_mean_score_per_quality
        if not per_q:
            return self.min_track_mean_score
        if len(per_q) != num_qualities:
            raise ConfigError(f"TrackerConfig: min_track_mean_score_per_quality has {len(per_q)} values, "
                              f"the detector has {num_qualities} quality classes")
        return per_q

    def __post_init__(self) -> None:
        src = "TrackerConfig"
        for key in ("min_match_iou", "merge_iou", "boundary_containment", "min_score"):
            _check_range(src, key, getattr(self, key), 0.0, 1.0)
        _check_range(src, "start_zone_frac", self.start_zone_frac, 0.0, 0.5)
        _check_range(src, "stop_zone_frac", self.stop_zone_frac, 0.0, 0.5)
        _check_range(src, "max_unseen_frames", self.max_unseen_frames, 1, 1000)
        _check_range(src, "min_track_detections", self.min_track_detections, 1, 10000)
        _check_range(src, "min_track_mean_score", self.min_track_mean_score, 0.0, 1.0)
        object.__setattr__(self, "min_track_mean_score_per_quality",
                           tuple(float(v) for v in self.min_track_mean_score_per_quality))
        for v in self.min_track_mean_score_per_quality:
            _check_range(src, "min_track_mean_score_per_quality", v, 0.0, 1.0)
        _check_range(src, "relink_max_gap_frames", self.relink_max_gap_frames, 0, 10000)
        _check_range(src, "relink_max_distance", self.relink_max_distance, 0.0, 100.0)
        _check_range(src, "relink_max_area_ratio", self.relink_max_area_ratio, 1.0, 100.0)
        _check_range(src, "relink_max_overlap_frames", self.relink_max_overlap_frames, 0, 10000)
        _check_range(src, "backward_min_shared", self.backward_min_shared, 0, 10000)
        _check_range(src, "count_line_frac", self.count_line_frac, 0.0, 1.0)
        _check_range(src, "row_merge_widths", self.row_merge_widths, 0.0, 5.0)
        _check_choice(src, "count_rule", self.count_rule, CountRule)
        _check_choice(src, "quality_fusion", self.quality_fusion, QualityFusion)
        _check_choice(src, "motion", self.motion, MotionSource)
        if self.motion_compensation:  # the old switch: phase correlation, unless a source is named
            if self.motion == "none":
                object.__setattr__(self, "motion", "phase")
            object.__setattr__(self, "motion_compensation", False)  # normalised: `motion` alone says it
        _check_range(src, "gate_distance", self.gate_distance, 0.0, 10.0)
        _check_range(src, "absorb_fragments", self.absorb_fragments, 0.0, 1.0)
        for key in ("min_track_visible_frac", "relink_max_gap_visible_frac", "relink_max_overlap_visible_frac",
                    "max_unseen_visible_frac"):
            _check_range(src, key, getattr(self, key), 0.0, 10.0)
        # A speed-free limit replaces its frame-counted twin: both set would silently ignore one.
        for frac, frames, off in LIMIT_TWINS:
            if getattr(self, frac) > 0 and getattr(self, frames) != off:
                raise ConfigError(f"{src}: {frac} = {getattr(self, frac)} replaces {frames} (got "
                                  f"{getattr(self, frames)}); set one of them ({frames} = {off} with {frac})")


#: The network input's shorter side (``DetectorConfig.min_size``, ``pepperq detect --input-size``), px, and the
#: cap of its longer side.
MIN_SIZE_RANGE = (32, 4096)
MAX_SIZE_CAP = 8192


#: Allowed ``DetectorConfig.proposals`` (torchvision's default is 1000).
PROPOSALS_RANGE = (1, 10000)


@dataclass(frozen=True)
class DetectorConfig:
    """How a detector is built and run; saved beside its weights."""

    #: "parallel" (fruit/background + a parallel quality layer) or "multiclass" (one class per quality).
    variant: DetectorVariant = "parallel"
    #: Ordered quality class names; the crop's own, e.g. ("ripe", "unripe") for tomato.
    qualities: tuple[str, ...] = ("green", "mixed", "red")
    #: Shorter image side fed to the network, px (the shipped model: 384, so a 640x480 frame runs at 512x384).
    min_size: int = 384
    #: Longer image side cap, px.
    max_size: int = 512
    #: Detections below this score are dropped at inference.
    score_threshold: float = 0.05
    #: Maximum detections per image.
    detections_per_img: int = 100
    #: Backbone name, see pepperq.detect.models.BACKBONES (the shipped model's: a plain residual CNN + FPN, which
    #: trained 3.4x faster per step than MobileNetV3 on this CPU; see pepperq/models/MODEL_CARD.md).
    backbone: str = "convnet_fpn"
    #: Region proposals kept per image at test time, after the RPN's NMS, for a camera frame's input area (they grow
    #: with a larger input); ``None``: the backbone's own (150: a simulated frame holds a few dozen fruit). A real
    #: photograph with many fruit and much clutter needs more: a model fine-tuned on 10 Laboro Tomato photographs
    #: proposed 52 % of the held-out fruit with 150 and 83 % with 1000 (model card, "Proposals").
    proposals: int | None = None

    def __post_init__(self) -> None:
        src = "DetectorConfig"
        object.__setattr__(self, "qualities", tuple(self.qualities))
        _check_choice(src, "variant", self.variant, DetectorVariant)
        _check_range(src, "min_size", self.min_size, *MIN_SIZE_RANGE)
        _check_range(src, "max_size", self.max_size, self.min_size, MAX_SIZE_CAP)
        _check_range(src, "score_threshold", self.score_threshold, 0.0, 1.0)
        _check_range(src, "detections_per_img", self.detections_per_img, 1, 10000)
        if self.proposals is not None:
            if isinstance(self.proposals, bool) or not isinstance(self.proposals, int):
                raise ConfigError(f"{src}: proposals must be an integer or null, got {self.proposals!r}")
            _check_range(src, "proposals", self.proposals, *PROPOSALS_RANGE)


#: The default ``LabourConfig.days_to_ready``: a sweet pepper's days from green, and from mixed, to red.
PEPPER_DAYS_TO_READY: Mapping[str, float] = MappingProxyType({"green": 14.0, "mixed": 4.0})

@dataclass(frozen=True)
class LabourConfig:
    """Labour-planning parameters printed on the report."""

    picking_rate_fruit_per_worker_hour: float = 250.0
    mean_fruit_mass_kg: float = 0.2
    shift_hours: float = 8.0
    #: The harvest-ready quality class; "" means the last (ripest) class of the crop.
    harvest_ready_quality: str = ""
    #: Days from turning into each quality class (the model's class names) until harvest-ready, e.g.
    #: ``days_to_ready = {green = 14, mixed = 4}`` (the default, sweet pepper's) or ``{unripe = 6}`` for a
    #: tomato model with unripe / ripe; a table given replaces the default as a whole. A class without a
    #: value is printed "not set" and takes only the ripening seen between nights.
    days_to_ready: Mapping[str, float] = field(default_factory=lambda: dict(PEPPER_DAYS_TO_READY), hash=False)
    #: Days ahead the labour report forecasts harvest-ready fruit.
    forecast_days: int = 7
    #: Weight of the configured ripening times against the ripening seen between nights, in fruit-days
    #: of observation (0: use only what was seen; large: use only the configured times).
    ripening_prior_fruit_days: float = 50.0
    #: Fruit on consecutive nights are taken to be the same fruit when this close along the row, metres.
    ripening_match_tolerance_m: float = 0.05

    def __post_init__(self) -> None:
        src = "LabourConfig"
        if not isinstance(self.days_to_ready, Mapping):
            raise ConfigError(f"{src}: days_to_ready must be a table of quality = days, got {self.days_to_ready!r}")
        days = {}
        for name, value in self.days_to_ready.items():
            if not isinstance(name, str) or isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{src}: days_to_ready.{name} must be a number of days, got {value!r}")
            _check_range(src, f"days_to_ready.{name}", float(value), 0.0, 365.0)
            days[name] = float(value)
        object.__setattr__(self, "days_to_ready", days)
        _check_range(src, "forecast_days", self.forecast_days, 1, 60)
        _check_range(src, "ripening_prior_fruit_days", self.ripening_prior_fruit_days, 0.0, 1e9)
        _check_range(src, "ripening_match_tolerance_m", self.ripening_match_tolerance_m, 1e-6, 10.0)
        _check_range(src, "picking_rate_fruit_per_worker_hour", self.picking_rate_fruit_per_worker_hour, 1e-6, None)
        _check_range(src, "mean_fruit_mass_kg", self.mean_fruit_mass_kg, 1e-6, 10.0)
        _check_range(src, "shift_hours", self.shift_hours, 0.1, 24.0)


#: Keys of earlier pepperq versions, per table, and what replaced them (a farm TOML still holding one is
#: refused with this).
RENAMED_KEYS: Mapping[type, Mapping[str, str]] = MappingProxyType({
    LabourConfig: MappingProxyType({
        "days_green_to_red": "days_to_ready = {green = 14, mixed = 4} (days per quality class of the model)",
        "days_mixed_to_red": "days_to_ready = {green = 14, mixed = 4} (days per quality class of the model)",
    }),
})


@dataclass(frozen=True)
class CaptureConfig:
    """How a sub-region's capture files are read: limits against bad or hostile files."""

    #: A frame whose header gives more pixels than this is skipped without being decoded (a 400 KB PNG of
    #: 20000x20000 decodes to 1.2 GB). Default 40 Mpx: a 7680x4320 (8K) frame is 33 Mpx.
    max_frame_pixels: int = 40_000_000
    #: Read frames, a frames folder or a video inside a sub-region that are symlinks to a place outside the
    #: capture root (default: refused, naming the link and its target).
    follow_symlinks: bool = False

    def __post_init__(self) -> None:
        _check_range("CaptureConfig", "max_frame_pixels", self.max_frame_pixels, 64, 16384 * 16384)


@dataclass(frozen=True)
class FarmConfig:
    """A farm's whole configuration (one TOML file)."""

    name: str = "demo-farm"
    timezone: str = "Australia/Brisbane"
    row_length_m: float = 50.0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    labour: LabourConfig = field(default_factory=LabourConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)

    def __post_init__(self) -> None:
        # One per-quality limit per quality class, named in the error (the tracker would refuse it later, mid-night).
        per_q = self.tracker.min_track_mean_score_per_quality
        if per_q and len(per_q) != len(self.detector.qualities):
            raise ConfigError(f"tracker.min_track_mean_score_per_quality has {len(per_q)} values but "
                              f"detector.qualities names {len(self.detector.qualities)} ({', '.join(self.detector.qualities)})")


def from_mapping(cls: type[T], data: Mapping[str, Any], source: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``, refusing unknown keys and wrong types.

    Nested dataclass fields are built recursively from nested tables.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, or a value out of range.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    renamed = [k for k in unknown if k in RENAMED_KEYS.get(cls, {})]
    if renamed:
        raise ConfigError(f"{source}: key {renamed[0]!r} was replaced: use {RENAMED_KEYS[cls][renamed[0]]}")
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown}; expected some of {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        hint = hints[key]
        where = f"{source}.{key}"
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_mapping(hint, value, where)
            continue
        origin = typing.get_origin(hint)
        if origin is tuple and typing.get_args(hint)[0] is float:
            if not isinstance(value, (list, tuple)) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                raise ConfigError(f"{where}: expected a list of numbers, got {value!r}")
            kwargs[key] = tuple(float(v) for v in value)
        elif origin is tuple:
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{where}: expected a list of strings, got {value!r}")
            kwargs[key] = tuple(value)
        elif hint is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{where}: expected true/false, got {value!r}")
            kwargs[key] = value
        elif hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where}: expected an integer, got {value!r}")
            kwargs[key] = value
        elif hint is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}: expected a number, got {value!r}")
            kwargs[key] = float(value)
        elif origin is Literal:
            _check_choice(source, key, value, hint)
            kwargs[key] = value
        elif hint is str:
            if not isinstance(value, str):
                raise ConfigError(f"{where}: expected a string, got {value!r}")
            kwargs[key] = value
        else:
            kwargs[key] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_farm_config(path: str | Path | None) -> FarmConfig:
    """Load a farm TOML file; ``None`` gives the defaults.

    Raises:
        ConfigError: the file is missing, is not TOML, or holds unknown keys or bad values.
    """
    if path is None:
        return FarmConfig()
    return from_mapping(FarmConfig, _read_toml(Path(path)), str(path))


def farm_tracker(path: str | Path) -> TrackerConfig | None:
    """The tracker settings of a farm TOML file's ``[tracker]`` table; ``None`` when it has none.

    Keys the table does not give take :class:`TrackerConfig`'s defaults (the paper's), so an empty
    ``[tracker]`` table asks for the paper's settings.

    Raises:
        ConfigError: as :func:`load_farm_config` (the whole file is validated).
    """
    farm = load_farm_config(path)
    return farm.tracker if "tracker" in _read_toml(Path(path)) else None


def _read_toml(p: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


# --------------------------------------------------------------------------------------------- settings hash
#: Keys of a run's ``tracker_params`` record that describe the settings rather than being them.
_NOT_SETTINGS = ("settings_source",)


def settings_hash(cfg: TrackerConfig, tracker_name: str = "paper") -> str:
    """The id of one tracker configuration: 12 hex digits of a sha256 of its values and the tracker's name.

    The one function every part of pepperq ties a measured error, a tuned setting or a run to its tracker
    settings with. It hashes the values as :class:`TrackerConfig` holds them (so a record made before a
    setting existed and one with that setting's default get the same id), never where they came from.
    """
    doc = {"tracker_name": tracker_name, **dataclasses.asdict(cfg)}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def settings_hash_of_record(tracker_params: str | Mapping[str, Any] | None) -> str:
    """:func:`settings_hash` of the settings a run recorded (``runs.tracker_params``: JSON); ``""`` when none were.

    ``settings_source`` is left out; ``tracker_name`` (absent: the paper's) is hashed with the values.
    A record a :class:`TrackerConfig` cannot hold (written by another pepperq) is hashed as recorded.
    """
    if tracker_params is None or tracker_params == "":
        return ""
    try:
        doc = json.loads(tracker_params) if isinstance(tracker_params, str) else dict(tracker_params)
    except (TypeError, ValueError):
        doc = None
    if not isinstance(doc, dict):
        return hashlib.sha256(str(tracker_params).encode()).hexdigest()[:12]
    doc = {k: v for k, v in doc.items() if k not in _NOT_SETTINGS}
    name = str(doc.pop("tracker_name", "paper"))
    try:
        return settings_hash(from_mapping(TrackerConfig, doc, "tracker_params"), name)
    except (ConfigError, TypeError, ValueError):
        text = json.dumps({"tracker_name": name, **doc}, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:12]
