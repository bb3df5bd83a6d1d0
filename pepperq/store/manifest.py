"""The manifest of a published night: each file's size, mtime and sha256, so a change behind the store's back shows.

A published night folder (``published/.night~<date>~<id>/``) is written once and never modified; its
``manifest.json`` is written last, before the folder is renamed into place::

    {"files": {"counts.parquet": {"size": 1234, "mtime_ns": ..., "sha256": "..."}, ..., "sources.json": {...}}}

Two checks (:func:`manifest_problems`): the quick one compares size and mtime and hashes only a file
whose mtime moved (what every view refresh runs: a file rewritten in place gets a new mtime); the deep one
(``pepperq store verify``) hashes every file, so it also finds a change that kept the size and put the
old mtime back.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["MANIFEST_NAME", "write_manifest", "manifest_problems", "empty_file_problems", "sha256_file"]

MANIFEST_NAME = "manifest.json"


def sha256_file(path: Path) -> str:
    """The hex sha256 of a file, read in 1 MiB pieces."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def write_manifest(folder: Path, names: Iterable[str]) -> Path:
    """Write ``folder/manifest.json`` for the files ``names`` of ``folder`` (fsynced); returns its path."""
    files = {}
    for name in sorted(names):
        st = (folder / name).stat()
        files[name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256_file(folder / name)}
    path = folder / MANIFEST_NAME
    with open(path, "w", encoding="utf-8") as f:
        json.dump({"files": files}, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    return path


def manifest_problems(folder: Path, shown_as: str, names: Iterable[str], deep: bool) -> list[str]:
    """What differs between ``folder``'s files and its manifest; ``[]`` when they match.

    Args:
        folder: the night folder (resolved, so every file is read from one generation).
        shown_as: how to name the folder in the messages (``published/date=<date>``).
        names: the files the folder must hold, each listed in the manifest; any other file is a problem too.
        deep: hash every file; else only those whose size or mtime differs from the manifest.
    """
    names = sorted(names)
    try:
        listed = json.loads((folder / MANIFEST_NAME).read_text(encoding="utf-8"))["files"]
    except FileNotFoundError:
        return [f"{shown_as}/{MANIFEST_NAME}: missing (published before manifests were kept, or removed)"]
    except (ValueError, KeyError, TypeError) as exc:
        return [f"{shown_as}/{MANIFEST_NAME}: unreadable ({type(exc).__name__}: {exc})"]
    problems = [f"{shown_as}/{name}: not listed in the manifest" for name in names if name not in listed]
    for name in names:
        if name in listed:
            problems += _file_problems(folder / name, f"{shown_as}/{name}", listed[name], deep)
    try:
        extra = sorted(set(os.listdir(folder)) - set(names) - {MANIFEST_NAME})
    except FileNotFoundError:
        extra = []
    problems += [f"{shown_as}/{name}: a file the store did not publish" for name in extra]
    return problems


def _file_problems(path: Path, shown_as: str, want: dict, deep: bool) -> list[str]:
    try:
        st = path.stat()
        if st.st_size != want["size"]:
            return [f"{shown_as}: {st.st_size} bytes, the manifest says {want['size']}"]
        if not deep and st.st_mtime_ns == want["mtime_ns"]:
            return []
        got = sha256_file(path)
    except FileNotFoundError:
        return [f"{shown_as}: missing"]
    except (KeyError, TypeError) as exc:
        return [f"{shown_as}: the manifest's entry is unreadable ({exc})"]
    if got != want["sha256"]:
        return [f"{shown_as}: sha256 {got[:16]}... differs from the manifest's {str(want['sha256'])[:16]}..."]
    return []


def empty_file_problems(folder: Path, shown_as: str, schemas: dict[str, pa.Schema]) -> list[str]:
    """What is wrong with the zero-row seed files (each ``<name>.parquet`` empty, of exactly its schema)."""
    problems = []
    for name, schema in schemas.items():
        path = folder / f"{name}.parquet"
        try:
            meta = pq.read_metadata(path)
            ok = meta.num_rows == 0 and meta.schema.to_arrow_schema().remove_metadata().equals(schema)
        except FileNotFoundError:
            problems.append(f"{shown_as}/{name}.parquet: missing")
            continue
        except (OSError, pa.ArrowException) as exc:
            problems.append(f"{shown_as}/{name}.parquet: unreadable ({exc})")
            continue
        if not ok:
            problems.append(f"{shown_as}/{name}.parquet: holds {meta.num_rows} row(s) or another schema; "
                            "the seed night must be empty")
    return problems
