"""The detector backends' names, apart from the torch modules so that the command line can list them."""

from __future__ import annotations

__all__ = ["BACKENDS"]

#: What runs a detector's backbone (body + FPN): eager PyTorch, or ONNX Runtime (``pepperq.detect.onnx_backend``).
#: The transform, RPN and RoI heads are eager PyTorch with either.
BACKENDS = ("torch", "onnxruntime")
