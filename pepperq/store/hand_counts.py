"""Hand counts: a scout's per-quality counts of some sub-regions, loaded from a CSV into the store.

The CSV (UTF-8, comma-separated, one header line; blank lines and lines starting with ``#`` are skipped)::

    date,row,sub_region,green,mixed,red,who,note
    2026-12-14,row-01,sub-02,7,1,5,anna,counted both sides
    2026-12-14,row-03,sub-01,3,0,9,ben,

- ``date``, ``row``, ``sub_region``: a sub-region of a night the store has (a run or an attempt of it).
- one column per quality class, exactly the classes the night was counted with (``runs.qualities``, e.g.
  ``green,mixed,red``; names match regardless of case): whole numbers >= 0 (write 0 for none).
- ``who`` (the scout) and ``note``: free text, may be empty.

Every line is checked before anything is written; all problems are reported together, each with the file, the
line, the column and what is wrong (:class:`HandCountsError`). A (date, row, sub_region) given twice is an error.

Import is idempotent and replaces by key: a night's new hand counts are its old ones with every (row,
sub_region) of the file replaced by the file's line, so importing the same file twice gives the same table (the
second import writes nothing), and a corrected file replaces the sub-regions it names and keeps the others.
Each night is written under its night lock (:meth:`TrackStore.night_lock`: never while a nightly run writes
that night), as one new version (:mod:`pepperq.store.hand_counts_files`), then the night is re-published, so
readers see the night's hand counts before or after, never a mix. A CSV spanning several nights is written
night by night: a crash between nights leaves each night complete (old or new); import the file again.
"""

from __future__ import annotations

import csv
import datetime as dt
import difflib
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import pyarrow as pa

from pepperq.store.errors import StoreError
from pepperq.store.hand_counts_files import (current_hand_counts, read_hand_counts_file, remove_old_versions,
                                             remove_temp_versions, write_hand_counts_version)
from pepperq.store.layout import new_run_id
from pepperq.store.schema import HAND_COUNTS
from pepperq.types import validate_name

__all__ = ["HandCount", "HandCountsError", "ImportReport", "KEY_COLUMNS", "TEXT_COLUMNS", "import_hand_counts",
           "list_hand_counts", "read_hand_counts_csv"]

log = logging.getLogger(__name__)

KEY_COLUMNS = ("date", "row", "sub_region")
TEXT_COLUMNS = ("who", "note")
#: A count above this is a typo, not a sub-region (the simulated ones hold 5-30 fruit, real ones a few hundred).
MAX_COUNT = 100_000
_MAX_TEXT = {"who": 200, "note": 2000}
#: At most this many problems are listed (the rest are counted).
MAX_LISTED_PROBLEMS = 50
_WHOLE = re.compile(r"^\d+$")
_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}$")


class HandCountsError(ValueError):
    """A hand-counts CSV has problems; ``problems`` lists each as ``FILE:LINE: column 'x': what is wrong``."""

    def __init__(self, path: Path, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        shown = self.problems[:MAX_LISTED_PROBLEMS]
        more = len(self.problems) - len(shown)
        super().__init__(f"{path}: {len(self.problems)} problem(s), nothing imported:\n  " + "\n  ".join(shown)
                         + (f"\n  ... and {more} more" if more else ""))


@dataclass(frozen=True)
class HandCount:
    """One line of the CSV: a sub-region of a night counted by hand, per quality (the night's class order)."""

    date: str
    row: str
    sub_region: str
    counts: tuple[tuple[str, int], ...]
    who: str
    note: str
    line: int

    @property
    def key(self) -> tuple[str, str, str]:
        return self.date, self.row, self.sub_region


@dataclass
class ImportReport:
    """What an import did, per night: sub-regions added, replaced, unchanged (their keys ``row/sub_region``)."""

    path: Path
    nights: dict[str, dict[str, list[str]]] = field(default_factory=dict)

    @property
    def written(self) -> list[str]:
        """The nights that got a new version."""
        return [d for d, v in self.nights.items() if v["added"] or v["replaced"]]

    def lines(self) -> list[str]:
        out = []
        for day, v in self.nights.items():
            out.append(f"{day}: {len(v['added'])} sub-region(s) added, {len(v['replaced'])} replaced, "
                       f"{len(v['unchanged'])} unchanged")
        return out


# ------------------------------------------------------------------------------------------------ what the store has
@dataclass(frozen=True)
class _StoreNights:
    """The nights the store knows: each night's sub-regions (``row -> {sub_region}``) and its quality classes."""

    sub_regions: dict[str, dict[str, set[str]]]
    qualities: dict[str, tuple[str, ...]]


def _store_nights(store) -> _StoreNights:
    """Every (date, row, sub_region) with a run or an attempt in the store, and each night's quality classes."""
    table = store.query(
        "SELECT date::VARCHAR AS date, row, sub_region, qualities FROM runs "
        "UNION ALL SELECT date::VARCHAR, row, sub_region, qualities FROM attempts "
        "WHERE NOT (row = 'refused-folders' AND sub_region = 'planning')")
    subs: dict[str, dict[str, set[str]]] = {}
    classes: dict[str, dict[tuple[str, ...], int]] = {}
    for r in table.to_pylist():
        subs.setdefault(r["date"], {}).setdefault(r["row"], set()).add(r["sub_region"])
        if r["qualities"]:
            q = tuple(r["qualities"])
            classes.setdefault(r["date"], {}).setdefault(q, 0)
            classes[r["date"]][q] += 1
    # A night counted with two class lists (a model change mid-night) takes the list most of its runs used.
    qualities = {d: max(c.items(), key=lambda kv: kv[1])[0] for d, c in classes.items()}
    return _StoreNights(subs, qualities)


# ------------------------------------------------------------------------------------------------ reading the CSV
def _suggest(name: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _header(path: Path, header: list[str], line: int) -> tuple[dict[str, int], list[str], list[str]]:
    """Column name -> index of the fixed columns, the quality columns in file order, and header problems."""
    names = [h.strip().lower() for h in header]
    problems = []
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if not n:
            problems.append(f"{path}:{line}: column {i + 1} of the header has no name")
        elif n in seen:
            problems.append(f"{path}:{line}: column {n!r} appears twice in the header")
        seen.setdefault(n, i)
    fixed = {n: seen[n] for n in KEY_COLUMNS + TEXT_COLUMNS if n in seen}
    for n in KEY_COLUMNS:
        if n not in seen:
            problems.append(f"{path}:{line}: the header has no {n!r} column (need {', '.join(KEY_COLUMNS)}, "
                            "one column per quality class, who, note)")
    qualities = [n for n in seen if n and n not in KEY_COLUMNS + TEXT_COLUMNS]
    if not qualities:
        problems.append(f"{path}:{line}: the header has no quality column (one per quality class, e.g. green,mixed,red)")
    return fixed, qualities, problems


def _count(text: str, where: str) -> tuple[int | None, str | None]:
    t = text.strip()
    if not t:
        return None, f"{where}: empty (write 0 when there is no such fruit)"
    if _WHOLE.match(t):
        n = int(t)
        return (n, None) if n <= MAX_COUNT else (None, f"{where}: {t} is more than {MAX_COUNT:,} fruit (a typo?)")
    try:
        value = float(t)
    except ValueError:
        return None, f"{where}: {t!r} is not a number"
    if value < 0:
        return None, f"{where}: {t} is negative (counts are >= 0)"
    return None, f"{where}: {t} is not a whole number of fruit"


def _date(text: str, where: str) -> tuple[str | None, str | None]:
    t = text.strip()
    if not _DATE.match(t):
        return None, f"{where}: {t!r} is not a date (expected YYYY-MM-DD)"
    try:
        return dt.date.fromisoformat(t).isoformat(), None
    except ValueError:
        return None, f"{where}: {t!r} is not a date (no such day)"


def _check_line(path: Path, line: int, cells: list[str], fixed: dict[str, int], qualities: list[str],
                nights: _StoreNights) -> tuple[HandCount | None, list[str]]:
    """One data line: a :class:`HandCount`, or ``None`` and what is wrong with it."""
    at = f"{path}:{line}"
    problems: list[str] = []
    get = {n: cells[i] for n, i in fixed.items()}
    day, p = _date(get["date"], f"{at}: column 'date'")
    problems += [p] if p else []
    names = {}
    for col, what in (("row", "row"), ("sub_region", "sub-region")):
        try:
            names[col] = validate_name(get[col].strip(), what)
        except ValueError as exc:
            problems.append(f"{at}: column {col!r}: {exc}")
    if day is not None and not problems:
        problems += _known_key(at, day, names["row"], names["sub_region"], nights)
    counts = []
    for q in qualities:
        n, p = _count(cells[fixed[f"q:{q}"]], f"{at}: column {q!r}")
        if p:
            problems.append(p)
        counts.append((q, n))
    texts = {}
    for col in TEXT_COLUMNS:
        value = get.get(col, "").strip()
        if len(value) > _MAX_TEXT[col]:
            problems.append(f"{at}: column {col!r}: {len(value)} characters, at most {_MAX_TEXT[col]}")
        texts[col] = value
    if problems:
        return None, problems
    order = [c.lower() for c in nights.qualities.get(day, qualities)]
    by_name = dict(counts)
    return HandCount(day, names["row"], names["sub_region"], tuple((q, int(by_name[q])) for q in order),
                     texts["who"], texts["note"], line), []


def _class_problem(path: Path, line: int, day: str, qualities: list[str], nights: _StoreNights) -> str | None:
    """Why the file's quality columns are not the classes the night was counted with (``None``: they are)."""
    if day not in nights.qualities:
        return None
    want = [c.lower() for c in nights.qualities[day]]
    if sorted(want) == sorted(qualities):
        return None
    unknown = [q for q in qualities if q not in want]
    missing = [q for q in want if q not in qualities]
    return (f"{path}:{line}: the quality columns {qualities} are not the classes night {day} was counted with "
            f"({list(nights.qualities[day])}; shown once per night)"
            + (f"; unknown column(s): {', '.join(repr(u) + _suggest(u, want) for u in unknown)}" if unknown else "")
            + (f"; missing column(s): {missing}" if missing else ""))


def _known_key(at: str, day: str, row: str, sub_region: str, nights: _StoreNights) -> list[str]:
    if day not in nights.sub_regions:
        have = sorted(nights.sub_regions)
        shown = ", ".join(have[-5:]) if have else "none"
        return [f"{at}: column 'date': night {day} is not in the store (no run or attempt of it; "
                f"the store's latest nights: {shown})"]
    rows = nights.sub_regions[day]
    if row not in rows:
        return [f"{at}: column 'row': row {row!r} is not in night {day} of the store{_suggest(row, sorted(rows))} "
                f"(rows: {', '.join(sorted(rows)[:10])})"]
    if sub_region not in rows[row]:
        subs = sorted(rows[row])
        return [f"{at}: column 'sub_region': sub-region {sub_region!r} of {row} is not in night {day} of the store"
                f"{_suggest(sub_region, subs)} (has: {', '.join(subs[:10])})"]
    return []


def read_hand_counts_csv(path: str | Path, store) -> list[HandCount]:
    """Read and check a hand-counts CSV against the store (see the module doc for the format).

    Args:
        path: the CSV file.
        store: the :class:`~pepperq.store.TrackStore` whose nights, sub-regions and quality classes the lines
            must name.

    Returns:
        One :class:`HandCount` per data line, in file order.

    Raises:
        FileNotFoundError: no such file.
        HandCountsError: any problem in the file (all of them listed, each with its line and column).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such hand-counts file")
    _check_store(store)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise HandCountsError(path, [f"{path}: not UTF-8 text ({exc})"]) from None
    nights = _store_nights(store)
    reader = csv.reader(text.splitlines(keepends=True))
    fixed: dict[str, int] | None = None
    qualities: list[str] = []
    width = 0
    class_checked: set[str] = set()
    problems: list[str] = []
    out: list[HandCount] = []
    first_line: dict[tuple[str, str, str], int] = {}
    try:
        for cells in reader:
            line = reader.line_num
            if not any(c.strip() for c in cells) or cells[0].lstrip().startswith("#"):
                continue
            if fixed is None:
                fixed, qualities, head_problems = _header(path, cells, line)
                problems += head_problems
                if head_problems:
                    break
                lowered = [c.strip().lower() for c in cells]
                fixed.update({f"q:{q}": lowered.index(q) for q in qualities})
                width = len(cells)
                continue
            if len(cells) != width:
                problems.append(f"{path}:{line}: {len(cells)} fields, the header has {width} "
                                "(a comma inside a note must be quoted: \"like, this\")")
                continue
            count, line_problems = _check_line(path, line, cells, fixed, qualities, nights)
            problems += line_problems
            day = cells[fixed["date"]].strip()
            if day not in class_checked:
                class_checked.add(day)
                problem = _class_problem(path, line, day, qualities, nights)
                problems += [problem] if problem else []
                count = None if problem else count
            if count is None:
                continue
            if count.key in first_line:
                problems.append(f"{path}:{line}: {'/'.join(count.key)} is counted twice (also on line "
                                f"{first_line[count.key]}); give each sub-region of a night once")
                continue
            first_line[count.key] = line
            out.append(count)
    except csv.Error as exc:
        problems.append(f"{path}:{reader.line_num}: not valid CSV: {exc}")
    if fixed is None and not problems:
        problems.append(f"{path}: empty (no header line)")
    elif not out and not problems:
        problems.append(f"{path}: no hand counts (only a header)")
    if problems:
        raise HandCountsError(path, problems)
    return out


# ------------------------------------------------------------------------------------------------ writing
def _night_table(counts: Sequence[HandCount], source: str, imported_at: dt.datetime) -> pa.Table:
    rows: dict[str, list[Any]] = {name: [] for name in HAND_COUNTS.names}
    for c in counts:
        for i, (q, n) in enumerate(c.counts):
            for name, value in (("row", c.row), ("sub_region", c.sub_region), ("quality", i), ("quality_name", q),
                                ("count", n), ("who", c.who), ("note", c.note), ("source_file", source),
                                ("source_line", c.line), ("imported_at", imported_at)):
                rows[name].append(value)
    return pa.table(rows, schema=HAND_COUNTS)


def _by_key(table: pa.Table) -> dict[tuple[str, str], list[dict[str, Any]]]:
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in table.to_pylist():
        out.setdefault((r["row"], r["sub_region"]), []).append(r)
    return out


def _same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    """Two keys' rows hold the same counts and text (the import time and the CSV line may differ)."""
    def strip(rows):
        return sorted(tuple((k, v) for k, v in r.items() if k not in ("imported_at", "source_line")) for r in rows)

    return strip(a) == strip(b)


def _merge_night(store, day: str, new: Sequence[HandCount], source: str, now: dt.datetime
                 ) -> tuple[pa.Table | None, dict[str, list[str]]]:
    """The night's next version (``None``: nothing changed) and which keys were added, replaced, unchanged."""
    current_name = current_hand_counts(store.root, day)
    current = read_hand_counts_file(store.root, day, current_name) if current_name else HAND_COUNTS.empty_table()
    old = _by_key(current)
    fresh = _by_key(_night_table(new, source, now))
    what: dict[str, list[str]] = {"added": [], "replaced": [], "unchanged": []}
    merged = dict(old)
    for key, rows in fresh.items():
        name = "/".join(key)
        if key not in old:
            what["added"].append(name)
            merged[key] = rows
        elif _same(old[key], rows):
            what["unchanged"].append(name)
        else:
            what["replaced"].append(name)
            merged[key] = rows
    if not what["added"] and not what["replaced"]:
        return None, what
    rows = [r for key in sorted(merged) for r in sorted(merged[key], key=lambda r: r["quality"])]
    return pa.Table.from_pylist(rows, schema=HAND_COUNTS), what


def import_hand_counts(path: str | Path, store, *, lock_wait_s: float = 0.0, dry_run: bool = False) -> ImportReport:
    """Check a hand-counts CSV and load it into the store (see the module doc: idempotent, by key, atomic per night).

    Args:
        path: the CSV file.
        store: the :class:`~pepperq.store.TrackStore`.
        lock_wait_s: how long to wait for a nightly run holding a night's lock, seconds (0: refuse at once).
        dry_run: check and report what would change, write nothing.

    Returns:
        An :class:`ImportReport`.

    Raises:
        FileNotFoundError: no such file.
        HandCountsError: the file has problems (nothing is written).
        StoreError: not a store, or a night is locked by a nightly run for longer than ``lock_wait_s``.
    """
    path = Path(path)
    counts = read_hand_counts_csv(path, store)
    report = ImportReport(path)
    now = dt.datetime.now(dt.timezone.utc)
    for day in sorted({c.date for c in counts}):
        night = [c for c in counts if c.date == day]
        if dry_run:
            _, report.nights[day] = _merge_night(store, day, night, path.name, now)
            continue
        with store.night_lock(day, wait_s=lock_wait_s):
            remove_temp_versions(store.root, day)
            table, report.nights[day] = _merge_night(store, day, night, path.name, now)
            if table is None:
                continue
            write_hand_counts_version(store.root, day, table, new_run_id())
            store.publish_night(day)
            remove_old_versions(store.root, day)
        log.info("hand counts of %s from %s: %s", day, path, report.nights[day])
    if report.written:
        store.refresh_views()  # the database file gets the hand_counts and count_validation views
    return report


def list_hand_counts(store, date: str | None = None) -> pa.Table:
    """The hand counts in the store, one row per sub-region and night: date, row, sub_region, one column per
    quality (in the night's order), total, who, note, source (``file:line``).

    Raises:
        StoreError: not a store (nothing published yet).
    """
    _check_store(store)
    where = "WHERE date = ?::DATE " if date else ""
    table = store.query(
        "SELECT date::VARCHAR AS date, row, sub_region, list(quality_name ORDER BY quality) AS qualities, "
        "list(count ORDER BY quality) AS counts, sum(count)::BIGINT AS total, any_value(who) AS who, "
        "any_value(note) AS note, any_value(source_file || ':' || source_line) AS source "
        f"FROM hand_counts {where}GROUP BY ALL ORDER BY date, row, sub_region", [date] if date else None)
    return table


def _check_store(store) -> None:
    if not (store.root / "store.json").is_file():
        raise StoreError(f"{store.root}: not a pepperq store (no store.json); run a night first")
