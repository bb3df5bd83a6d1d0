"""The environment `make install` builds: one OpenCV build (the headless one), as the design asks."""

from __future__ import annotations

import importlib.metadata

import cv2
import numpy as np

OPENCV_DISTS = ("opencv-python", "opencv-contrib-python", "opencv-python-headless", "opencv-contrib-python-headless")


def test_one_opencv_build_the_headless_one() -> None:
    installed = sorted(d for d in OPENCV_DISTS if _installed(d))
    assert installed == ["opencv-python-headless"], (
        f"OpenCV distributions installed: {installed}; two builds share the cv2 folder and overwrite each other"
    )
    # and the one left is whole (uninstalling the other build removes files the two share)
    ok, buf = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
    assert ok and cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).shape == (4, 4)


def _installed(name: str) -> bool:
    try:
        importlib.metadata.distribution(name)
        return True
    except importlib.metadata.PackageNotFoundError:
        return False
