"""The farm's models: every detector the farm has used, which one counts now, and how it got there.

Layout under the store root::

    models/registry.json            {"models": [one record per model file, by sha256], "history": [events]}
    models/models.parquet           the same records as a table, for SQL clients (derived, rewritten each change)
    models/<sha256[:16]>/model.safetensors   the store's own copy of the model file
    models/<sha256[:16]>/model.json          its config: name, version, and "tracker", the settings tuned for it
    locks/models.lock               held (flock) by whoever changes the registry

A model's record holds its version (sha256[:12], what ``runs.model_version`` records), the full sha256,
name, classes, variant and backbone, the training data stored in the file, its evaluation results on the
farm's held-out labelled frames, and the tracker settings tuned for it (values and their hash,
:func:`settings_id`, the one the report and ``evaluate-counts`` show per run). ``history`` is the promotions and
rollbacks in order; the current model is the last one promoted that was not rolled back (a stack), so
``rollback`` returns to the previous one and, past the first, to none (the flows' default model).

Atomicity: the model file and its config are copied into their folder through temp files and renames
first; then ``registry.json`` is replaced in one ``os.replace`` (the commit point), then the derived
Parquet table. A crash leaves either the old or the new registry (an unreferenced copy at worst, reused by
the next registration of that file). Changes hold the ``flock`` so two promotions cannot interleave.
Nothing here touches ``data/`` or ``published/``: ``pepperq store verify`` is unaffected.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.config import TrackerConfig, from_mapping, settings_hash_of_record
from pepperq.store.errors import StoreError
from pepperq.store.layout import LOCKS_DIR, _fsync_path
from pepperq.store.locking import flock_within

__all__ = ["MODELS_DIR", "ModelRecord", "ModelRegistry", "settings_id"]

MODELS_DIR = "models"
REGISTRY = "registry.json"
TABLE = "models.parquet"


def settings_id(values: dict[str, Any] | str) -> str:
    """The id of tracker settings (values, or a run record's ``tracker_params`` JSON), without their source.

    :func:`pepperq.config.settings_hash_of_record`, the one id pepperq ties runs, tuned settings and measured
    errors to (``settings_source`` is left out, so the same values from another source get the same id).
    """
    return settings_hash_of_record(values)


@dataclass(frozen=True)
class ModelRecord:
    """One model the farm has used (a row of the ``models`` table)."""

    sha256: str
    version: str  # sha256[:12], as runs.model_version records it
    name: str
    qualities: tuple[str, ...]
    variant: str
    backbone: str
    file: str  # the store's copy, relative to the store root
    source_path: str  # where it was registered from
    registered_at: str
    training_data: dict = field(default_factory=dict)
    #: the latest evaluation on the farm's held-out frames: {"coco", "coco_sha256", "f1", ...}
    evaluation: dict = field(default_factory=dict)
    tracker: dict | None = None
    tracker_settings_id: str | None = None

    @classmethod
    def from_json(cls, doc: dict) -> "ModelRecord":
        doc = dict(doc)
        doc["qualities"] = tuple(doc.get("qualities", ()))
        return cls(**{k: doc[k] for k in cls.__dataclass_fields__ if k in doc})

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["qualities"] = list(self.qualities)
        return out


_TABLE_SCHEMA = pa.schema([
    ("sha256", pa.string()), ("version", pa.string()), ("name", pa.string()), ("qualities", pa.list_(pa.string())),
    ("variant", pa.string()), ("backbone", pa.string()), ("file", pa.string()), ("source_path", pa.string()),
    ("registered_at", pa.string()), ("training_data", pa.string()), ("evaluation", pa.string()),
    ("tracker", pa.string()), ("tracker_settings_id", pa.string()), ("current", pa.bool_()),
    ("promoted_at", pa.string()),
])


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def _atomic_copy(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        shutil.copyfile(src, tmp)
        _fsync_path(tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def _atomic_text(dst: Path, text: str) -> None:
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        _fsync_path(tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


class ModelRegistry:
    """The ``models`` table of one store (see the module doc).

    Args:
        store_root: the track store folder.
        lock_wait_s: how long a change waits for another one to finish, seconds.
    """

    def __init__(self, store_root: str | Path, lock_wait_s: float = 30.0) -> None:
        self.root = Path(store_root).absolute()
        self.dir = self.root / MODELS_DIR
        self.lock_wait_s = lock_wait_s

    # ------------------------------------------------------------------ reading
    def _doc(self) -> dict:
        path = self.dir / REGISTRY
        if not path.is_file():
            return {"models": [], "history": []}
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(doc.get("models"), list) or not isinstance(doc.get("history"), list):
                raise ValueError("expected lists 'models' and 'history'")
        except (OSError, ValueError, AttributeError) as exc:
            raise StoreError(f"{path}: unreadable models registry: {exc}") from None
        return doc

    def models(self) -> list[ModelRecord]:
        """Every model the farm has registered, oldest first."""
        return [ModelRecord.from_json(m) for m in self._doc()["models"]]

    def history(self) -> list[dict]:
        """The promotions and rollbacks, oldest first: ``{"at", "action", "sha256", "forced", "reason"}``."""
        return list(self._doc()["history"])

    def find(self, sha_or_version: str) -> ModelRecord | None:
        """The record whose sha256 starts with ``sha_or_version`` (at least 8 hex digits)."""
        key = sha_or_version.lower()
        hits = [m for m in self.models() if len(key) >= 8 and m.sha256.startswith(key)]
        return hits[0] if len(hits) == 1 else None

    @staticmethod
    def _stack(history: list[dict]) -> list[str]:
        stack: list[str] = []
        for e in history:
            if e["action"] == "promote":
                stack.append(e["sha256"])
            elif e["action"] == "rollback" and stack:
                stack.pop()
        return stack

    def current(self) -> ModelRecord | None:
        """The model the farm counts with now (the last promoted, not rolled back), or ``None``."""
        stack = self._stack(self.history())
        return self.find(stack[-1]) if stack else None

    def previous(self) -> ModelRecord | None:
        """The model a rollback would return to, or ``None`` (the flows' default model)."""
        stack = self._stack(self.history())
        return self.find(stack[-2]) if len(stack) >= 2 else None

    def current_model_path(self) -> Path | None:
        """The store's copy of the current model's file (its ``model.json`` beside it holds its tracker settings)."""
        cur = self.current()
        return None if cur is None else self.root / cur.file

    # ------------------------------------------------------------------ changes
    @contextlib.contextmanager
    def _locked(self) -> Iterator[dict]:
        (self.root / LOCKS_DIR).mkdir(parents=True, exist_ok=True)
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.root / LOCKS_DIR / "models.lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if not flock_within(fd, self.lock_wait_s, 0.2):
                raise StoreError(f"{path}: another process is changing the models registry; try again")
            doc = self._doc()
            yield doc
            self._commit(doc)
        finally:
            os.close(fd)

    def _commit(self, doc: dict) -> None:
        _atomic_text(self.dir / REGISTRY, json.dumps(doc, indent=1, sort_keys=True))  # the commit point
        stack = self._stack(doc["history"])
        promoted = {}
        for e in doc["history"]:
            if e["action"] == "promote":
                promoted[e["sha256"]] = e["at"]
        rows = []
        for m in doc["models"]:
            rows.append({**{k: m.get(k) for k in ("sha256", "version", "name", "variant", "backbone", "file",
                                                   "source_path", "registered_at", "tracker_settings_id")},
                         "qualities": list(m.get("qualities", [])),
                         "training_data": json.dumps(m.get("training_data") or {}, sort_keys=True),
                         "evaluation": json.dumps(m.get("evaluation") or {}, sort_keys=True),
                         "tracker": None if m.get("tracker") is None else json.dumps(m["tracker"], sort_keys=True),
                         "current": bool(stack) and m["sha256"] == stack[-1], "promoted_at": promoted.get(m["sha256"])})
        tmp = self.dir / f".{TABLE}.{uuid.uuid4().hex[:8]}.tmp"
        try:
            pq.write_table(pa.Table.from_pylist(rows, schema=_TABLE_SCHEMA), tmp)
            os.replace(tmp, self.dir / TABLE)
        finally:
            tmp.unlink(missing_ok=True)

    def register(self, path: str | Path, *, sha256: str, name: str, qualities: tuple[str, ...], variant: str,
                 backbone: str, training_data: dict | None = None, evaluation: dict | None = None,
                 tracker: dict | None = None) -> ModelRecord:
        """Add a model file (copied into the store) or update its record; returns the record.

        ``evaluation`` / ``tracker`` replace the stored ones when given (``None`` keeps them).

        Raises:
            ConfigError: ``tracker`` has unknown keys or bad values.
        """
        src = Path(path).absolute()
        folder = self.dir / sha256[:16]
        if tracker is not None:
            tracker = dataclasses.asdict(from_mapping(TrackerConfig, tracker, "tracker settings"))
        with self._locked() as doc:
            old = next((m for m in doc["models"] if m["sha256"] == sha256), None)
            rec = ModelRecord(
                sha256=sha256, version=sha256[:12], name=name, qualities=tuple(qualities), variant=variant,
                backbone=backbone, file=f"{MODELS_DIR}/{sha256[:16]}/model.safetensors", source_path=str(src),
                registered_at=old["registered_at"] if old else _now(),
                training_data=training_data if training_data is not None else (old or {}).get("training_data", {}),
                evaluation=evaluation if evaluation is not None else (old or {}).get("evaluation", {}),
                tracker=tracker if tracker is not None else (old or {}).get("tracker"),
            )
            rec = dataclasses.replace(rec, tracker_settings_id=None if rec.tracker is None else settings_id(rec.tracker))
            folder.mkdir(parents=True, exist_ok=True)
            if not (folder / "model.safetensors").is_file():
                _atomic_copy(src, folder / "model.safetensors")
            card = {"name": name, "version": rec.version, "sha256": sha256, "qualities": list(qualities)}
            if rec.tracker is not None:
                card["tracker"] = rec.tracker
            _atomic_text(folder / "model.json", json.dumps(card, indent=1, sort_keys=True))
            doc["models"] = [m for m in doc["models"] if m["sha256"] != sha256] + [rec.to_json()]
        return rec

    def promote(self, sha256: str, forced: bool = False, reason: str = "") -> ModelRecord:
        """Make a registered model the current one (checks are the caller's; ``forced`` records that they were waived)."""
        with self._locked() as doc:
            if not any(m["sha256"] == sha256 for m in doc["models"]):
                raise StoreError(f"model {sha256[:12]} is not registered in {self.dir / REGISTRY}")
            doc["history"].append({"at": _now(), "action": "promote", "sha256": sha256, "forced": forced,
                                   "reason": reason})
        return self.find(sha256)

    def rollback(self, reason: str = "") -> ModelRecord | None:
        """Return to the model promoted before the current one; returns it (``None``: back to the default model).

        Raises:
            StoreError: no model was promoted (nothing to roll back).
        """
        with self._locked() as doc:
            stack = self._stack(doc["history"])
            if not stack:
                raise StoreError(f"{self.root}: no promoted model to roll back (pepperq models list)")
            doc["history"].append({"at": _now(), "action": "rollback", "sha256": stack[-1], "forced": False,
                                   "reason": reason})
        return self.current()
