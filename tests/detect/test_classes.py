"""Category names against quality classes: resolution order, case, stored maps, and the class check."""

import logging

import pytest

from pepperq.detect.classes import ClassMismatchError, check_classes, merge_category_maps, resolve_category
from pepperq.detect.data import ImportReport

Q = ("green", "mixed", "red")


@pytest.mark.parametrize(
    "name, cmap, expected, warned",
    [
        ("green", {}, "green", False),
        ("Green", {}, "green", True),
        ("ripe", {"ripe": "red"}, "red", False),
        ("Ripe", {"ripe": "red"}, "red", True),
        ("green", {"GREEN": "mixed"}, "mixed", True),  # a map key (of any case) wins over a quality's own name
        ("flower", {}, None, False),
    ],
    ids=["same-name", "name-other-case", "map-key", "map-key-other-case", "map-before-name", "unmapped"],
)
def test_resolve_category(caplog, name, cmap, expected, warned):
    with caplog.at_level(logging.WARNING, logger="pepperq.detect"):
        assert resolve_category(name, cmap, Q, "x.json") == expected
    assert ("differ in case only" in caplog.text) == warned


def test_map_keys_differing_only_in_case_with_other_qualities_are_refused():
    with pytest.raises(ValueError, match="differing only in case"):
        resolve_category("RIPE", {"ripe": "red", "Ripe": "green"}, Q)


def test_a_given_map_replaces_a_stored_key_of_any_case():
    assert merge_category_maps({"Ripe": "red", "Unripe": "green"}, {"ripe": "mixed"}) == \
        {"Unripe": "green", "ripe": "mixed"}


def _report(boxes, categories, cmap, used=None, total=None):
    return ImportReport(annotations_used=sum(boxes.values()) if used is None else used,
                        annotations_total=sum(categories.values()) if total is None else total,
                        boxes_per_quality=boxes, categories=categories, category_map=cmap)


def test_evaluation_data_lacking_a_class_is_logged_not_refused_when_every_category_maps(caplog):
    rep = _report({"green": 3, "mixed": 0, "red": 2}, {"green": 3, "red": 2}, {"green": "green", "red": "red"})
    with caplog.at_level(logging.WARNING, logger="pepperq.detect"):
        check_classes(Q, [rep], "the model's", every_class=False)
    assert "no box for class 'mixed'" in caplog.text
    with pytest.raises(ClassMismatchError, match="no box for class 'mixed'"):
        check_classes(Q, [rep], "requested")  # training needs every class


def test_classes_are_checked_over_all_exports_together():
    a = _report({"green": 3, "mixed": 0, "red": 0}, {"green": 3}, {"green": "green"})
    b = _report({"green": 0, "mixed": 2, "red": 1}, {"mixed": 2, "red": 1}, {"mixed": "mixed", "red": "red"})
    check_classes(Q, [a, b])


def test_no_usable_annotation_says_whether_categories_mapped_or_boxes_were_skipped():
    skipped = _report({"green": 0, "mixed": 0, "red": 0}, {"green": 4}, {"green": "green"}, used=0)
    with pytest.raises(ClassMismatchError, match="0/4 annotations usable: the 4 annotations of categories that map "
                                                 "were all skipped"):
        check_classes(Q, [skipped])
