"""A capture's odometry + intrinsics + depth frames as the tracker's per-frame :class:`~pepperq.types.CameraMotion`.

The tracker's ``motion = "odometry"`` (and ``"auto"``) predicts each track's shift as ``f * travel / Z``
(PATHoBot). The capture supplies the pieces (:mod:`pepperq.capture.odometry`): the camera position per
frame (``odometry.csv``), ``intrinsics.fx`` in the manifest and the depth PNGs. A capture without odometry
or intrinsics gives ``None`` here and the tracker falls back to the next source; one without depth frames
gives positions only (the odometry source then has no depth and falls back too).

``CameraMotion.position_m`` grows in the direction of travel; the capture's ``x_m`` grows towards the
image's right edge, which is the travel for ``right_to_left`` and against it for ``left_to_right``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from pepperq.capture.manifest import Manifest
from pepperq.capture.odometry import load_odometry, read_depth_m
from pepperq.types import CameraMotion

__all__ = ["CameraFactory", "camera_motions"]

#: Frame index -> that frame's CameraMotion.
CameraFactory = Callable[[int], CameraMotion]


def camera_motions(folder: str | Path, manifest: Manifest, with_depth: bool = True) -> CameraFactory | None:
    """The per-frame camera motion of a capture, or ``None`` without odometry or intrinsics.

    Args:
        folder: the sub-region folder.
        manifest: its manifest.
        with_depth: also read the frame's depth PNG (when the capture has depth frames).

    Raises:
        CaptureError: the odometry file is invalid (named in the message); a depth frame is missing or
            unreadable (when it is asked for).
    """
    odo = load_odometry(folder, manifest)
    if odo is None or manifest.intrinsics is None:
        return None
    sign = 1.0 if manifest.direction == "right_to_left" else -1.0
    fx, cx = float(manifest.intrinsics.fx), float(manifest.intrinsics.cx)
    depth = with_depth and manifest.depth_pattern is not None
    span = None
    if manifest.row_offset_m is not None and manifest.length_m is not None:
        ends = sorted((sign * manifest.row_offset_m, sign * (manifest.row_offset_m + manifest.length_m)))
        span = (float(ends[0]), float(ends[1]))

    def camera(index: int) -> CameraMotion:
        if not 0 <= index < len(odo):
            raise IndexError(f"{odo.path}: no odometry for frame {index} (the file has {len(odo)} frames)")
        d = read_depth_m(folder, index, manifest) if depth else None
        return CameraMotion(sign * float(odo.x_m[index]), fx, d, cx, span)

    return camera
