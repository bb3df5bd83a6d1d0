"""Running a trained detector on BGR frames: :class:`TorchDetector` and :func:`load_detector`."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from pepperq.config import MAX_SIZE_CAP, MIN_SIZE_RANGE, DetectorConfig
from pepperq.detect.backends import BACKENDS
from pepperq.detect.models import build_model
from pepperq.detect.weights import file_sha256, load_weights
from pepperq.types import Detections, QualityClasses

__all__ = ["BACKENDS", "DEFAULT_MODEL_NAME", "DEFAULT_MODEL_PATH", "TorchDetector", "load_detector",
           "outputs_to_detections"]

log = logging.getLogger(__name__)

#: The shipped default model, trained on simulator data (see pepperq/models/MODEL_CARD.md).
DEFAULT_MODEL_NAME = "parallel_frcnn_pepper"
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent.parent / "models" / f"{DEFAULT_MODEL_NAME}.safetensors"


def outputs_to_detections(output: dict, config: DetectorConfig) -> Detections:
    """Convert one torchvision result dict into :class:`Detections`.

    Parallel-FRCNN: ``quality_probs`` from the quality layer. MultiClass-FRCNN: one-hot of the
    detection's label (label - 1 is the quality index).
    """
    k = len(config.qualities)
    boxes = output["boxes"].detach().cpu().numpy().astype(np.float32).reshape(-1, 4)
    scores = output["scores"].detach().cpu().numpy().astype(np.float32).reshape(-1)
    if config.variant == "parallel":
        probs = output["quality_probs"].detach().cpu().numpy().astype(np.float32).reshape(-1, k)
        return Detections(boxes, scores, probs)
    labels = output["labels"].detach().cpu().numpy().astype(np.int64).reshape(-1) - 1
    return Detections.from_labels(boxes, labels, k, scores=scores)


class TorchDetector:
    """A trained Parallel- or MultiClass-FRCNN satisfying :class:`pepperq.types.FrameDetector`.

    Args:
        model: the torchvision model (see :func:`pepperq.detect.models.build_model`).
        config: its config.
        name: a display name.
        version: identifies the weights (sha256[:12] of the model file).
        num_threads: torch intra-op threads; ``None`` leaves torch's setting.
        info: the model file's stored info (training data, ``category_map``, ...); ``{}`` if none.
        backend: what runs ``model.backbone`` (one of :data:`BACKENDS`; the caller puts it there).
    """

    def __init__(
        self, model: nn.Module, config: DetectorConfig, name: str, version: str, num_threads: int | None = None,
        info: dict | None = None, backend: str = "torch",
    ) -> None:
        torch.set_flush_denormal(True)  # lightly trained weights give denormals: 50x slower on CPU otherwise
        if num_threads:
            torch.set_num_threads(num_threads)
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.config = config
        self.qualities = QualityClasses(config.qualities)
        self.name = name
        self.version = version
        self.info = dict(info or {})
        self.backend = backend

    @property
    def category_map(self) -> dict[str, str]:
        """The COCO category name -> quality map the model was trained with (``{}`` for older model files)."""
        stored = self.info.get("category_map")
        return {str(k): str(v) for k, v in stored.items()} if isinstance(stored, dict) else {}

    def detect_batch(self, images: Sequence[np.ndarray], frame_indices: Sequence[int] | None = None) -> list[Detections]:
        """Detect fruit in BGR uint8 frames.

        Args:
            images: (H, W, 3) uint8 BGR arrays (sizes may differ).
            frame_indices: ignored by models; accepted for the FrameDetector protocol.

        Returns:
            One :class:`Detections` per image, boxes in the image's own pixels.

        Raises:
            ValueError: an image is not (H, W, 3) uint8, or lengths differ.
        """
        if frame_indices is not None and len(frame_indices) != len(images):
            raise ValueError(f"got {len(images)} images but {len(frame_indices)} frame indices")
        if len(images) == 0:
            return []
        tensors = []
        for i, img in enumerate(images):
            arr = np.asarray(img)
            if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
                raise ValueError(f"image {i}: expected (H, W, 3) uint8 BGR, got {arr.dtype} {arr.shape}")
            t = torch.from_numpy(np.ascontiguousarray(arr[:, :, ::-1])).permute(2, 0, 1)
            tensors.append(t.float().div_(255.0))
        with torch.inference_mode():
            outputs = self.model(tensors)
        return [outputs_to_detections(o, self.config) for o in outputs]


def with_input_size(config: DetectorConfig, input_size: int) -> DetectorConfig:
    """``config`` run at another shorter side: ``min_size = input_size``, ``max_size`` scaled with it.

    Raises:
        ValueError: ``input_size`` is not an int in :data:`~pepperq.config.MIN_SIZE_RANGE` (32-4096).
    """
    lo, hi = MIN_SIZE_RANGE
    if isinstance(input_size, bool) or not isinstance(input_size, int) or not lo <= input_size <= hi:
        raise ValueError(f"input_size must be an int in {lo}-{hi} px, got {input_size!r}")
    max_size = min(MAX_SIZE_CAP, max(input_size, round(config.max_size * input_size / config.min_size)))
    return dataclasses.replace(config, min_size=input_size, max_size=max_size)


def load_detector(
    path: str | Path | None = None, num_threads: int | None = None, backend: str = "torch",
    cache_dir: str | Path | None = None, input_size: int | None = None, proposals: int | None = None,
) -> TorchDetector:
    """Load a detector from a ``.safetensors`` model file (``None``: the shipped default).

    Args:
        path: model file written by ``pepperq train`` / :func:`pepperq.detect.weights.save_weights`.
        num_threads: torch intra-op threads (``None`` = torch default); with ``backend="onnxruntime"`` also
            ONNX Runtime's intra-op threads.
        backend: ``"torch"`` (eager PyTorch) or ``"onnxruntime"``: the backbone (body + FPN) runs in ONNX
            Runtime, exported once per model file (:func:`pepperq.detect.onnx_backend.onnx_backbone`); its
            feature maps are checked against eager PyTorch when it loads.
        cache_dir: with ``backend="onnxruntime"``, the folder of the exported backbones (``None``:
            :func:`pepperq.detect.onnx_backend.default_cache_dir`).
        input_size: the shorter image side fed to the network (px, 32-4096) instead of the model's own
            ``min_size``; its ``max_size`` scales with it. Smaller is faster, and small fruit are found less
            (the speed-accuracy table in ``pepperq/models/MODEL_CARD.md``). ``None``: the model's.
        proposals: region proposals kept per image (``DetectorConfig.proposals``, 1-10000) instead of the
            model's own: more find more fruit in crowded, cluttered photographs and cost time. ``None``: the
            model's.

    Returns:
        A :class:`TorchDetector`; ``version`` is sha256[:12] of the file (the same for either backend).

    Raises:
        FileNotFoundError: no such file (or no shipped model).
        ValueError: the file is not a pepperq detector, or its tensors do not fit its config; an unknown
            backend; an ONNX export that cannot be written or does not agree with eager PyTorch.
        ImportError: ``backend="onnxruntime"`` without the onnxruntime package.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    state, config, info = load_weights(p)
    if input_size is not None:
        config = with_input_size(config, input_size)
    if proposals is not None:
        config = dataclasses.replace(config, proposals=proposals)  # ConfigError (a ValueError) if out of range
    model = build_model(config)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(f"{p}: weights do not fit a {config.variant}/{config.backbone} model: {exc}") from None
    if missing or unexpected:
        raise ValueError(
            f"{p}: weights do not fit a {config.variant}/{config.backbone} model: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    name = str(info.get("name") or p.stem)
    sha256 = file_sha256(p)
    if backend == "onnxruntime":
        from pepperq.detect.onnx_backend import onnx_backbone

        if num_threads:
            torch.set_num_threads(num_threads)  # the check at load runs eager too: at the detector's threads
        torch.set_flush_denormal(True)
        model.eval()
        model.backbone = onnx_backbone(model.backbone, sha256, cache_dir=cache_dir, num_threads=num_threads)
    return TorchDetector(model, config, name=name, version=sha256[:12], num_threads=num_threads, info=info,
                         backend=backend)
