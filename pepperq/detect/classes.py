"""COCO category names against quality classes: which quality a category is, and data that gives a class nothing.

A category maps to a quality through the category map (``Ripe=red``) or by its own name; a name that
differs from a map key or a quality only in case (``Green`` for ``green``) matches, with a warning.
Data that leaves a quality without a box, or no usable annotation at all, would train or evaluate to
F1 0.0: :func:`check_classes` refuses it, naming the classes on both sides and a close name if any.
"""

from __future__ import annotations

import difflib
import logging
from collections import Counter
from typing import Iterable, Mapping, Sequence

__all__ = ["ClassMismatchError", "check_classes", "merge_category_maps", "resolve_category"]

log = logging.getLogger(__name__)


class ClassMismatchError(ValueError):
    """The data's categories do not give the quality classes their boxes (the message names both sides)."""


def _folded(names: Iterable[str], to: Mapping[str, str] | None = None) -> dict[str, str]:
    """casefold(name) -> its target (``to[name]``, or the name itself); a fold with two targets is refused."""
    out: dict[str, str] = {}
    for name in names:
        target = name if to is None else to[name]
        key = name.casefold()
        if out.setdefault(key, target) != target:
            raise ValueError(f"category map keys differing only in case map to different qualities: "
                             f"{[k for k in names if k.casefold() == key]}")
    return out


def resolve_category(
    name: str, category_map: Mapping[str, str], qualities: Sequence[str], where: str = ""
) -> str | None:
    """The quality a category name stands for, or ``None``.

    Tried in order: a map key equal to the name, a map key equal ignoring case, a quality equal to
    the name, a quality equal ignoring case. A match ignoring case is logged as a warning.

    Args:
        name: the COCO category name.
        category_map: category name -> quality name.
        qualities: the quality names.
        where: prefix of the warning (the COCO file).

    Raises:
        ValueError: two map keys differing only in case map to different qualities.
    """
    if name in category_map:
        return category_map[name]
    key = name.casefold()
    quality = _folded(category_map, category_map).get(key)
    if quality is None and name in qualities:
        return name
    quality = quality or _folded(qualities).get(key)
    if quality is not None:
        log.warning("%scategory %r taken as quality %r (names differ in case only)",
                    f"{where}: " if where else "", name, quality)
    return quality


def merge_category_maps(stored: Mapping[str, str], given: Mapping[str, str]) -> dict[str, str]:
    """A model's stored category map overridden by a given one (a given key replaces a stored one of any case)."""
    folded = {k.casefold() for k in given}
    return {**{k: v for k, v in stored.items() if k.casefold() not in folded}, **given}


def _categories_text(categories: Mapping[str, int], category_map: Mapping[str, str]) -> str:
    return ", ".join(f"{name} ({n} annotations) -> {category_map.get(name, 'no class')}"
                     for name, n in categories.items()) or "none"


def _close_category(quality: str, unused: Sequence[str]) -> str | None:
    """The unused category whose name is closest to ``quality`` (difflib ratio >= 0.6), if any."""
    by_fold = {c.casefold(): c for c in unused}
    hit = difflib.get_close_matches(quality.casefold(), list(by_fold), n=1, cutoff=0.6)
    return by_fold[hit[0]] if hit else None


def check_classes(
    qualities: Sequence[str],
    reports: Sequence,
    whose: str = "requested",
    every_class: bool = True,
    hint: str = "",
) -> None:
    """Refuse data that leaves no usable annotation, or a quality class without a box.

    Args:
        qualities: the quality names (those asked for training, or a model's).
        reports: :class:`pepperq.detect.data.ImportReport` s of the data, one per COCO file.
        whose: who the classes are, for the message ("requested", "the model's").
        every_class: refuse any class with no box (training). ``False`` (evaluation): a class with no
            box is refused only when some category of the data maps to no class (the names disagree);
            otherwise it is logged (a held-out set may lack a class).
        hint: appended to the message (e.g. which option fixes it).

    Raises:
        ClassMismatchError: naming the classes, the data's categories with their counts and mapping,
            and a close category name for a class with no box.
    """
    used = sum(r.annotations_used for r in reports)
    total = sum(r.annotations_total for r in reports)
    boxes = Counter()
    categories: Counter[str] = Counter()
    cmap: dict[str, str] = {}
    for r in reports:
        boxes.update(r.boxes_per_quality)
        categories.update(r.categories)
        cmap.update(r.category_map)
    unused = [c for c, n in categories.items() if n and c not in cmap]
    sides = (f"{whose} classes {list(qualities)}; the data's categories: "
             f"{_categories_text(dict(categories), cmap)}")
    tail = f". {hint}" if hint else ""
    if used == 0:
        mapped = sum(n for c, n in categories.items() if c in cmap)
        why = (f"the {mapped} annotations of categories that map were all skipped (see the import summary)"
               if mapped else "no annotated category of the data maps to a class")
        raise ClassMismatchError(f"{used}/{total} annotations usable: {why}; {sides}{tail}")
    missing = [q for q in qualities if not boxes.get(q)]
    if not missing:
        return
    parts = []
    for q in missing:
        close = _close_category(q, unused)
        parts.append(f"{q!r}" + (f" (did you mean {close!r}, a category of the data?)" if close else ""))
    message = f"no box for class {', '.join(parts)}; {sides}{tail}"
    if every_class or unused:
        raise ClassMismatchError(message)
    log.warning("%s", message)
