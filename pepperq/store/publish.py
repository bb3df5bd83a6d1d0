"""Publishing a night: the per-night concatenation of its slices that the views read, and its checks.

See :mod:`pepperq.store.track_store` for why a night is published (one file per table per night, swapped
in with one symlink replace) and :mod:`pepperq.store.manifest` for the manifest each night folder carries.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.store.layout import (
    ATTEMPTS_DIR, DATA_DIR, NIGHT_FILES, PUBLISHED_DIR, SEED_DATE, SOURCES_NAME, STALE_TMP_AGE_S, StoreLayout,
    _date_text, _file_metadata, _fsync_path, _is_date, _read_json, _remove_entry, _with_keys, new_run_id,
)
from pepperq.store.hand_counts_files import HAND_COUNTS_DIR, current_hand_counts, read_hand_counts_file
from pepperq.store.manifest import empty_file_problems, manifest_problems, write_manifest
from pepperq.store.schema import PUBLISHED, RUNS, SLICE_TABLES, TABLES

#: The store's one logger: its warnings (a night changed behind its back, ...) are filtered by this name.
log = logging.getLogger("pepperq.store.track_store")


class NightPublisher(StoreLayout):
    """Builds, swaps in and checks each night's ``published/`` folder from the slices and attempts in ``data/``."""

    def _night_sources(self, date: str) -> dict[str, Any]:
        """What a night's published files are built from: slice generations and attempt files.

        Read with ``os.scandir`` (every refresh reads every night's: pathlib's glob made that cost grow
        with the season, ~30 ms of CPU per night of 200 sub-regions).
        """
        slices: dict[str, str] = {}
        ddir = self.root / DATA_DIR / f"date={date}"
        for row_name, rdir in _entries(ddir, "row=", dirs=True):
            for name, link in _entries(rdir, "sub_region="):
                if os.path.islink(link):
                    slices[f"{row_name[4:]}/{name[len('sub_region='):]}"] = os.readlink(link)
        attempts: list[str] = []
        adir = self.root / ATTEMPTS_DIR / f"date={date}"
        for row_name, rdir in _entries(adir, "row=", dirs=True):
            for sr_name, sdir in _entries(rdir, "sub_region=", dirs=True):
                attempts += [f"{row_name}/{sr_name}/{name}" for name, _ in _entries(sdir, "") if name.endswith(".parquet")]
        return {"slices": slices, "attempts": sorted(attempts), "hand_counts": current_hand_counts(self.root, date)}

    def publish_night(self, date: dt.date | str, force: bool = False, retries: int = 3, deep: bool = False) -> bool:
        """Rebuild a night's published files (what the views read) if its slices or attempts changed,
        or if they were changed behind the store's back.

        Concatenates every published slice's tables (with ``row`` and ``sub_region`` columns) and
        every attempt record into ``published/.night~<date>~<id>/``, writes its manifest (size, mtime,
        sha256 of each file: :mod:`pepperq.store.manifest`), then swaps the ``published/date=<date>``
        symlink: readers see the night before or after, never a mix. Views then read one file per
        table per night instead of one per sub-region, which keeps a season's queries fast.
        Concurrent publishers are safe (the last swap wins, and a stale one is rebuilt by the next
        call, since the night's sources differ).

        A night whose sources did not change is checked against its manifest (size and mtime, hashing
        a file whose mtime moved; every file's hash with ``deep``); a mismatch is logged as a warning
        naming the files, and the night is rebuilt from its slices. A ``published/date=<date>`` that is
        a real folder or a link elsewhere is not the store's: it is logged and removed.

        Returns:
            Whether the night was (re)built.
        """
        day = _date_text(date)
        self.init()
        link = self.published_dir(day)
        self._remove_foreign(link)
        for attempt in range(retries):
            sources = self._night_sources(day)
            if not force and _read_json(link / SOURCES_NAME) == sources:
                problems = self._manifest_problems(day, deep)
                if not problems:
                    return False
                log.warning("night %s: published files changed behind the store's back (%s); republishing the "
                            "night from its slices", day, "; ".join(problems))
            if not sources["slices"] and not sources["attempts"] and not sources["hand_counts"]:
                existed = link.is_symlink()
                if existed:
                    os.unlink(link)
                    self._cleanup_nights(day, keep=set())
                return existed
            try:
                self._build_night(day, sources, link)
                return True
            except FileNotFoundError:
                # A slice was rewritten twice while we read it (its generation is gone): read again.
                if attempt == retries - 1:
                    raise
        return False

    def _build_night(self, day: str, sources: dict[str, Any], link: Path) -> None:
        pub_root = self.root / PUBLISHED_DIR
        gen_name = f".night~{day}~{new_run_id()}"
        tmp = pub_root / (gen_name + ".tmp")
        tmp.mkdir(parents=True)
        try:
            parts: dict[str, list[pa.Table]] = {name: [] for name in PUBLISHED}
            ddir = self.root / DATA_DIR / f"date={day}"
            for key, target in sources["slices"].items():
                row, sub_region = key.split("/")
                gen_dir = ddir / f"row={row}" / target
                for name in SLICE_TABLES:
                    t = pq.read_table(gen_dir / f"{name}.parquet", schema=TABLES[name])
                    parts[name].append(_with_keys(t, row, sub_region))
            adir = self.root / ATTEMPTS_DIR / f"date={day}"
            for rel in sources["attempts"]:
                row_part, sr_part, _ = rel.split("/", 2)
                t = pq.read_table(adir / rel, schema=RUNS)
                parts["attempts"].append(_with_keys(t, row_part[4:], sr_part[len("sub_region="):]))
            if sources["hand_counts"]:
                parts["hand_counts"].append(read_hand_counts_file(self.root, day, sources["hand_counts"]))
            for name, schema in PUBLISHED.items():
                table = pa.concat_tables(parts[name]) if parts[name] else schema.empty_table()
                pq.write_table(table.cast(schema).replace_schema_metadata(_file_metadata()),
                               tmp / f"{name}.parquet", compression="zstd")
                _fsync_path(tmp / f"{name}.parquet")
            (tmp / SOURCES_NAME).write_text(json.dumps(sources, indent=1, sort_keys=True), encoding="utf-8")
            write_manifest(tmp, NIGHT_FILES)
            os.replace(tmp, pub_root / gen_name)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        previous = os.readlink(link) if link.is_symlink() else None
        tmp_link = pub_root / f".lnk~{day}~{uuid.uuid4().hex[:8]}"
        os.symlink(gen_name, tmp_link)
        os.replace(tmp_link, link)
        _fsync_path(pub_root)
        self._cleanup_nights(day, keep={gen_name, previous})
        log.debug("night %s published: %d slice(s), %d attempt(s)", day, len(sources["slices"]),
                  len(sources["attempts"]))

    def _cleanup_nights(self, day: str, keep: set) -> None:
        now = time.time()
        for p in (self.root / PUBLISHED_DIR).glob(f".*~{day}~*"):
            if p.name in keep:
                continue
            try:
                if p.name.startswith(".night") and not p.name.endswith(".tmp"):
                    shutil.rmtree(p, ignore_errors=True)
                elif now - p.lstat().st_mtime > STALE_TMP_AGE_S:
                    p.unlink() if p.is_symlink() else shutil.rmtree(p, ignore_errors=True)
            except FileNotFoundError:
                continue

    def publish_all(self, force: bool = False, deep: bool = False) -> list[str]:
        """:meth:`publish_night` for every night with slices, attempts or published files; returns those rebuilt.

        Also rewrites the seed night's files if they are not empty, and removes ``published/date=<x>``
        entries whose ``<x>`` is not a date (both logged as warnings: the views would read them).
        """
        for name in self._undated_published():
            log.warning("published/%s: not a night (not a date), removed: the views would read it", name)
            _remove_entry(self.root / PUBLISHED_DIR / name)
        seed = self._seed_problems()
        if seed:
            log.warning("seed night changed behind the store's back (%s); rewritten", "; ".join(seed))
            self._write_seed(rewrite=True)
        return [d for d in self._days() if self.publish_night(d, force=force, deep=deep)]

    def _days(self) -> list[str]:
        """Every night (YYYY-MM-DD) with slices, attempts or a published entry, sorted; the seed excluded."""
        days: set[str] = set()
        for sub in (DATA_DIR, ATTEMPTS_DIR, PUBLISHED_DIR, HAND_COUNTS_DIR):
            base = self.root / sub
            if base.is_dir():
                days |= {p.name[5:] for p in base.glob("date=*") if _is_date(p.name[5:])}
        days.discard(SEED_DATE)
        return sorted(days)

    def _undated_published(self) -> list[str]:
        base = self.root / PUBLISHED_DIR
        return sorted(p.name for p in base.glob("date=*") if not _is_date(p.name[5:])) if base.is_dir() else []

    def _seed_problems(self) -> list[str]:
        shown = f"{PUBLISHED_DIR}/date={SEED_DATE}"
        return empty_file_problems(self.root / shown, shown, PUBLISHED)

    def _remove_foreign(self, link: Path) -> None:
        """Remove ``published/date=<date>`` if the store did not make it (a real folder, a link elsewhere)."""
        problem = self._foreign_problem(link)
        if problem:
            log.warning("%s; removed (the night is republished from its slices)", problem)
            _remove_entry(link)

    def _foreign_problem(self, link: Path) -> str | None:
        day = link.name[5:]
        if day == SEED_DATE:
            return None
        shown = f"{PUBLISHED_DIR}/{link.name}"
        if link.is_symlink():
            target = os.readlink(link)
            if "/" in target or not target.startswith(f".night~{day}~") or target.endswith(".tmp"):
                return f"{shown}: links to {target!r}, not to a night folder of the store"
            return None
        if link.exists():
            return f"{shown}: a real folder, not a night published by the store (a link to .night~{day}~<id>)"
        return None

    def _manifest_problems(self, day: str, deep: bool) -> list[str]:
        link = self.published_dir(day)
        if not link.is_symlink():
            return []
        folder = link.parent / os.readlink(link)  # resolved once: every file from the same generation
        return manifest_problems(folder, f"{PUBLISHED_DIR}/{link.name}", NIGHT_FILES, deep)

    def night_problems(self, date: dt.date | str, deep: bool = True) -> list[str]:
        """Everything wrong with one night's published copy; ``[]`` when it is what the slices give.

        Checked: ``published/date=<date>`` is the store's link; it exists exactly when the night has
        slices or attempts; its files match its manifest (every file's sha256, or size and mtime
        first unless ``deep``); it was built from the slices and attempts now in ``data/``.
        """
        day = _date_text(date)
        link = self.published_dir(day)
        shown = f"{PUBLISHED_DIR}/{link.name}"
        foreign = self._foreign_problem(link)
        if foreign:
            return [foreign]
        sources = self._night_sources(day)
        has_data = bool(sources["slices"] or sources["attempts"] or sources["hand_counts"])
        if not link.is_symlink():
            return [f"{shown}: not published, though the night has slices or attempts"] if has_data else []
        if not has_data:
            return [f"{shown}: published, but the night has no slices or attempts any more"]
        problems = self._manifest_problems(day, deep)
        if not problems and _read_json(link / SOURCES_NAME) != sources:
            problems.append(f"{shown}: stale (built from other slices or attempts than data/ and attempts/ hold)")
        return problems


def _entries(folder: Path, prefix: str, dirs: bool = False) -> list[tuple[str, str]]:
    """(name, path) of ``folder``'s entries named ``prefix*``, sorted by name (only folders, links to them
    included, with ``dirs``); ``[]`` if ``folder`` is not a folder."""
    try:
        with os.scandir(folder) as it:
            found = [(e.name, e.path) for e in it if e.name.startswith(prefix) and (not dirs or e.is_dir())]
    except (FileNotFoundError, NotADirectoryError):
        return []
    return sorted(found)
