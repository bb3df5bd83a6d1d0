"""pepperq.detect: Parallel-FRCNN / MultiClass-FRCNN (torchvision), COCO import, training, inference.

``load_detector`` and the torch-based parts are imported lazily, so that importing the package does
not import torch. The ground-truth oracle is evaluation tooling: ``pepperq.evaluate.oracle``.
"""

from __future__ import annotations

from pepperq.detect.backends import BACKENDS

__all__ = ["BACKENDS", "load_detector", "TorchDetector", "DEFAULT_MODEL_PATH"]


def __getattr__(name: str):
    if name in ("load_detector", "TorchDetector", "DEFAULT_MODEL_PATH"):
        from pepperq.detect import inference

        return getattr(inference, name)
    raise AttributeError(f"module 'pepperq.detect' has no attribute {name!r}")
