"""ONNX Runtime for the detector's backbone (body + FPN): :func:`onnx_backbone` and :class:`OnnxBackbone`.

Only the backbone leaves PyTorch: it is most of a frame's time on CPU (the EfficientNet-Lite0 model: ~140 of
~200 ms at 640x480, one thread), and it is a plain convolutional graph that exports cleanly. The transform,
RPN and RoI heads (anchors, NMS, RoIAlign: dynamic shapes, torchvision ops) stay eager, unchanged.

The backbone is exported once per model file and PyTorch version with ``torch.onnx.export`` (the TorchScript
exporter, ``dynamo=False``: the torch.export-based one needs ``onnxscript``, which is not a dependency) and kept
in a cache folder (default ``$XDG_CACHE_HOME/pepperq/onnx`` or ``~/.cache/pepperq/onnx``), never inside the installed package. Every session is
checked against the eager backbone on a small non-square input when it is opened, so a stale or wrong cache
file cannot give other detections silently; a cache file that does not load or fails the check is exported
again.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "CHECK_INPUT_HW", "CHECK_RTOL", "EXPORT_FORMAT", "ONNX_OPSET", "OnnxBackbone", "cache_file",
    "default_cache_dir", "export_backbone", "import_onnxruntime", "max_relative_error", "onnx_backbone",
]

log = logging.getLogger(__name__)

#: ONNX opset of the export.
ONNX_OPSET = 17
#: Changes whenever the exported graph would change for the same weights (names, opset, export code): the
#: cache file name holds it, so an older export is never reused.
EXPORT_FORMAT = 1
#: (H, W) of the random input every session is checked on: non-square, and not the size the export traced.
CHECK_INPUT_HW = (96, 160)
#: Largest ``max|onnx - eager| / max(1, max|eager|)`` per feature map accepted at that check. Measured on the
#: shipped and the EfficientNet-Lite0 model at 512x384: 1.2e-6 and 1.7e-6 (float32 rounding; ORT fuses ops).
CHECK_RTOL = 1e-4

_INPUT_NAME = "images"
#: (H, W) of the example input the export traces (any multiple of 32 would do; the axes are dynamic).
_TRACE_INPUT_HW = (128, 192)


def import_onnxruntime() -> Any:
    """The ``onnxruntime`` module.

    Raises:
        ImportError: it is not installed, with the command that installs it.
    """
    try:
        import onnxruntime
    except ImportError as exc:
        raise ImportError(
            f"backend 'onnxruntime' needs the onnxruntime package, which cannot be imported ({exc}); "
            "install it with: pip install onnxruntime onnx (or use backend 'torch')"
        ) from None
    return onnxruntime


def default_cache_dir() -> Path:
    """Where exported backbones are kept unless a caller names a folder: ``$XDG_CACHE_HOME/pepperq/onnx``,
    ``~/.cache/pepperq/onnx`` when that is unset (the XDG base-directory convention)."""
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "pepperq" / "onnx"


def cache_file(cache_dir: str | Path, model_sha256: str) -> Path:
    """The cache file of one model file's backbone under this PyTorch version, opset and export format.

    Args:
        cache_dir: the cache folder.
        model_sha256: hex sha256 of the model file (:func:`pepperq.detect.weights.file_sha256`).

    Raises:
        ValueError: ``model_sha256`` is not a hex digest.
    """
    if not re.fullmatch(r"[0-9a-f]{16,64}", model_sha256):
        raise ValueError(f"model_sha256 must be a lowercase hex sha256, got {model_sha256!r}")
    torch_version = re.sub(r"[^0-9A-Za-z.]+", "_", torch.__version__)
    name = f"backbone-{model_sha256[:20]}-torch{torch_version}-opset{ONNX_OPSET}-f{EXPORT_FORMAT}.onnx"
    return Path(cache_dir) / name


def export_backbone(backbone: nn.Module, path: str | Path) -> Path:
    """Export a backbone (image batch -> OrderedDict of feature maps) to ONNX, atomically.

    Batch, height and width are dynamic axes. The file is written beside ``path`` and renamed onto it, so a
    reader never sees half a file and two processes exporting at once both leave a whole one.

    Args:
        backbone: e.g. a torchvision ``BackboneWithFPN``, in eval mode (it is put there).
        path: the ``.onnx`` file to write (its folder is created).

    Returns:
        ``path``.

    Raises:
        OSError: the folder cannot be created or written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    backbone = backbone.eval()
    generator = torch.Generator().manual_seed(0)
    example = torch.rand((1, 3, *_TRACE_INPUT_HW), generator=generator)
    with torch.inference_mode():
        names = list(backbone(example).keys())
    outputs = [f"feature_{n}" for n in names]  # ONNX refuses names that are bare numbers ("0")
    axes = {_INPUT_NAME: {0: "batch", 2: "height", 3: "width"}}
    axes.update({o: {0: "batch", 2: f"{o}_height", 3: f"{o}_width"} for o in outputs})
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            # The TorchScript exporter announces its deprecation on every call; it is chosen on purpose (see top).
            warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
            warnings.filterwarnings("ignore", message=".*will be removed.*", category=DeprecationWarning)
            torch.onnx.export(backbone, (example,), tmp, dynamo=False, opset_version=ONNX_OPSET,
                              input_names=[_INPUT_NAME], output_names=outputs, dynamic_axes=axes,
                              do_constant_folding=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    log.info("exported the backbone to %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return path


def _session(ort: Any, path: Path, num_threads: int) -> Any:
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = num_threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3  # errors only: ORT's warnings about unused initialisers are noise here
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class OnnxBackbone(nn.Module):
    """A backbone run by an ``onnxruntime.InferenceSession``, in place of the eager one (inference only).

    Returns what the eager backbone returns: an ``OrderedDict`` of (N, C, h, w) float32 feature maps with the
    same names, and has its ``out_channels``, so torchvision's RPN and RoI heads take it unchanged.

    Args:
        session: an ``onnxruntime.InferenceSession`` of a file written by :func:`export_backbone`.
        names: the feature maps' names, in the session's output order (e.g. ``("0", "1", "2", "pool")``).
        out_channels: channels of every feature map (the FPN's).
        path: the ONNX file (for messages).

    Raises:
        ValueError: the session does not have one input and ``len(names)`` outputs.
    """

    def __init__(self, session: Any, names: Sequence[str], out_channels: int, path: str | Path) -> None:
        super().__init__()
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or len(outputs) != len(names):
            raise ValueError(f"{path}: expected 1 input and {len(names)} outputs, got {len(inputs)} and {len(outputs)}")
        self.session = session
        self.names = tuple(names)
        self.out_channels = out_channels
        self.path = Path(path)
        self._input = inputs[0].name
        self._outputs = [o.name for o in outputs]
        self.eval()

    def forward(self, images: Tensor) -> "OrderedDict[str, Tensor]":
        """Feature maps of a normalised, padded image batch.

        Args:
            images: (N, 3, H, W) float tensor, as ``GeneralizedRCNNTransform`` makes it (``ImageList.tensors``).

        Returns:
            ``OrderedDict`` name -> (N, out_channels, h, w) float32 CPU tensor.

        Raises:
            RuntimeError: the module is in training mode (ONNX Runtime does not back-propagate).
            ValueError: ``images`` is not (N, 3, H, W).
        """
        if self.training:
            raise RuntimeError("the ONNX Runtime backbone is inference-only: train with backend 'torch'")
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")
        array = images.detach().to("cpu", torch.float32).contiguous().numpy()
        maps = self.session.run(self._outputs, {self._input: array})
        return OrderedDict((n, torch.from_numpy(m)) for n, m in zip(self.names, maps))


def max_relative_error(got: "OrderedDict[str, Tensor]", expected: "OrderedDict[str, Tensor]") -> float:
    """Largest ``max|got - expected| / max(1, max|expected|)`` over the feature maps (inf if names or shapes differ)."""
    if list(got) != list(expected):
        return float("inf")
    worst = 0.0
    for name, ref in expected.items():
        if got[name].shape != ref.shape:
            return float("inf")
        scale = max(1.0, float(ref.abs().max())) if ref.numel() else 1.0
        worst = max(worst, float((got[name] - ref).abs().max()) / scale if ref.numel() else 0.0)
    return worst


def _check(onnx_module: OnnxBackbone, backbone: nn.Module) -> float:
    """The session's :func:`max_relative_error` against the eager backbone on a random non-square input."""
    generator = torch.Generator().manual_seed(1)
    x = torch.rand((1, 3, *CHECK_INPUT_HW), generator=generator)
    with torch.inference_mode():
        return max_relative_error(onnx_module(x), backbone(x))


def _open_checked(ort: Any, path: Path, backbone: nn.Module, names: Sequence[str], num_threads: int) -> OnnxBackbone:
    """Open ``path`` and check it against ``backbone``; raises ValueError (naming the file) if it fails either."""
    try:
        session = _session(ort, path, num_threads)
    except Exception as exc:  # onnxruntime's load errors (InvalidProtobuf, NoSuchFile, Fail) derive from Exception
        raise ValueError(f"{path}: ONNX Runtime cannot load it: {exc}") from None
    module = OnnxBackbone(session, names, backbone.out_channels, path)
    err = _check(module, backbone)
    if not err <= CHECK_RTOL:
        raise ValueError(f"{path}: its feature maps differ from the eager backbone's: max relative error {err:.3g} "
                         f"> {CHECK_RTOL:g}")
    return module


def onnx_backbone(
    backbone: nn.Module, model_sha256: str, cache_dir: str | Path | None = None, num_threads: int | None = None,
) -> OnnxBackbone:
    """The ONNX Runtime version of a trained backbone, exported once per model file into the cache.

    A cache file that exists is opened and checked against ``backbone``; one that does not load or fails the
    check is logged (naming it) and exported again, replacing it.

    Args:
        backbone: the model's eager backbone with its trained weights (``model.backbone``), with ``out_channels``.
        model_sha256: hex sha256 of the model file the weights came from (the cache key, with the PyTorch version).
        cache_dir: the cache folder (``None``: :func:`default_cache_dir`).
        num_threads: ONNX Runtime intra-op threads (``None``: torch's current number of threads).

    Returns:
        An :class:`OnnxBackbone` whose feature maps agree with ``backbone``'s within :data:`CHECK_RTOL`.

    Raises:
        ImportError: onnxruntime is not installed.
        ValueError: a fresh export does not load or does not agree with ``backbone``, or the cache folder cannot
            be written; the message names the file.
    """
    ort = import_onnxruntime()  # before any export: a missing package is the first thing to say
    path = cache_file(cache_dir if cache_dir is not None else default_cache_dir(), model_sha256)
    threads = num_threads or torch.get_num_threads()
    backbone = backbone.eval()
    with torch.inference_mode():
        names = list(backbone(torch.zeros((1, 3, 64, 64))).keys())
    if path.is_file():
        try:
            module = _open_checked(ort, path, backbone, names, threads)
            log.debug("ONNX backbone from the cache: %s", path)
            return module
        except ValueError as exc:
            log.warning("%s; exporting it again", exc)
    try:
        export_backbone(backbone, path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot write the ONNX export of the backbone ({exc}); name another cache "
                         f"folder") from None
    log.debug("onnxruntime %s, %d intra-op threads", ort.__version__, threads)
    return _open_checked(ort, path, backbone, names, threads)
