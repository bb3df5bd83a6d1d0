"""The detector's measured count error, read from its model card (``pepperq/models/*.json``).

A model card is a JSON object naming the model (``"name"`` or ``"model_name"``, or the file stem) and
holding ``"count_error_pct"``: the absolute count error in percent of the true count, measured on
validation data, at the top level or under ``"validation"`` / ``"metrics"``. A card without it, or no
card, means "not measured": the report says so and draws no band.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from pepperq.report.model import ModelInfo

__all__ = ["DEFAULT_MODELS_DIR", "COUNT_ERROR_KEY", "find_count_error", "model_info"]

log = logging.getLogger(__name__)

DEFAULT_MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
COUNT_ERROR_KEY = "count_error_pct"
_NESTED = ("validation", "metrics", "evaluation")


def _card_error(doc: dict[str, Any], path: Path) -> float | None:
    for holder in [doc] + [doc[k] for k in _NESTED if isinstance(doc.get(k), dict)]:
        if COUNT_ERROR_KEY in holder:
            value = holder[COUNT_ERROR_KEY]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{path}: {COUNT_ERROR_KEY} must be a number >= 0 (percent), got {value!r}")
            return float(value)
    return None


def find_count_error(model_name: str, model_version: str = "", models_dir: str | Path | None = None):
    """Look up the model card of ``model_name`` in ``models_dir``.

    Returns:
        ``(count_error_pct or None, card path or '', card version or '')``.

    Raises:
        ValueError: a matching card is not valid JSON or holds a malformed ``count_error_pct``.
    """
    folder = Path(models_dir) if models_dir is not None else DEFAULT_MODELS_DIR
    if not folder.is_dir() or not model_name:
        return None, "", ""
    matches = []
    for path in sorted(folder.glob("*.json")):
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            log.warning("model card %s unreadable, ignored: %s", path, exc)
            continue
        if not isinstance(doc, dict):
            continue
        names = {str(doc.get("name", "")), str(doc.get("model_name", "")), path.stem}
        if model_name in names:
            matches.append((path, doc))
    # Prefer the card of the exact version, then any card that has the number.
    matches.sort(key=lambda m: (str(m[1].get("version", m[1].get("model_version", ""))) != model_version,))
    for path, doc in matches:
        err = _card_error(doc, path)
        if err is not None:
            return err, str(path), str(doc.get("version", doc.get("model_version", "")))
    return None, (str(matches[0][0]) if matches else ""), ""


def model_info(model_name: str, model_version: str = "", models_dir: str | Path | None = None) -> ModelInfo:
    """A :class:`ModelInfo` with the measured count error when a card has it.

    The ``source`` names the card, and says so when the card is for another version of the model.
    """
    err, path, card_version = find_count_error(model_name, model_version, models_dir)
    source = path
    if err is not None and card_version and model_version and card_version != model_version:
        source = f"{path} (measured for version {card_version}, tonight's is {model_version})"
    return ModelInfo(name=model_name, version=model_version, count_error_pct=err, source=source)
