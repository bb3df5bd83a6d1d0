"""Saving and loading detector weights with their config, without executing pickled code.

A model file is a ``.safetensors`` file: tensors (fp16 or fp32) plus string metadata holding
``pepperq.config`` (the :class:`~pepperq.config.DetectorConfig` as JSON) and ``pepperq.info`` (free
JSON: training data, command, figures). safetensors never unpickles, so loading a file from
elsewhere cannot run code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from safetensors import safe_open

from pepperq.config import ConfigError, DetectorConfig, from_mapping

__all__ = ["FORMAT", "save_weights", "load_weights", "read_metadata", "file_sha256"]

FORMAT = "pepperq-detector-1"


def save_weights(
    path: str | Path,
    state_dict: Mapping[str, torch.Tensor],
    config: DetectorConfig,
    info: Mapping[str, Any] | None = None,
    half: bool = False,
) -> Path:
    """Write ``state_dict`` and ``config`` to a safetensors file atomically.

    Args:
        path: destination ``.safetensors`` file.
        state_dict: model tensors.
        config: the config the model was built with (stored as JSON metadata).
        info: extra JSON-serialisable metadata (data, command, results).
        half: store floating tensors as float16 (halves the size; loading converts back).

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for k, v in state_dict.items():
        t = v.detach().cpu().contiguous()
        if half and t.is_floating_point():
            t = t.half()
        tensors[k] = t
    meta = {
        "format": FORMAT,
        "pepperq.config": json.dumps(dataclasses.asdict(config)),
        "pepperq.info": json.dumps(dict(info or {})),
    }
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=meta)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a model file is meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_metadata(path: str | Path) -> tuple[DetectorConfig, dict]:
    """The config and info stored in a model file.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a safetensors file, or not a pepperq detector, or a bad config.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model file not found")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a safetensors model file: {exc}") from None
    if meta.get("format") != FORMAT or "pepperq.config" not in meta:
        raise ValueError(f"{path}: not a pepperq detector (metadata format {meta.get('format')!r}, expected {FORMAT!r})")
    try:
        config = from_mapping(DetectorConfig, json.loads(meta["pepperq.config"]), f"{path}:config")
        info = json.loads(meta.get("pepperq.info", "{}"))
    except (json.JSONDecodeError, ConfigError) as exc:
        raise ValueError(f"{path}: bad stored config: {exc}") from None
    return config, info


def load_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], DetectorConfig, dict]:
    """Load (state_dict as float32, config, info) from a model file.

    Raises:
        FileNotFoundError, ValueError: see :func:`read_metadata`.
    """
    config, info = read_metadata(path)
    tensors = load_file(str(path))
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in tensors.items()}
    return state, config, info


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
