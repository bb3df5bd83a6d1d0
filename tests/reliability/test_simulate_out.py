"""``pepperq simulate --out <an existing farm>`` never mixes two farms.

It used to replace the sub-regions it wrote and leave the rest of the old farm beside them (one new sub-region
among eleven old ones, all counted together). Now a non-empty ``--out`` is refused (exit 2, naming the folder)
unless ``--overwrite``, which replaces the whole farm: nothing of the old one is left. ``--overwrite`` only
replaces a folder that holds a farm (date folders, the preview): anything else in it is named and kept.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from pepperq.cli import main

DATE = "2026-11-01"


def _simulate(out: Path, rows: int, subs: int, *extra: str) -> int:
    return main(["simulate", "--out", str(out), "--start-date", DATE, "--days", "1", "--rows", str(rows),
                 "--sub-regions", str(subs), "--frames", "4", "--size", "64x48", *extra])


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


@pytest.fixture
def old_farm(tmp_path: Path) -> Path:
    out = tmp_path / "farm"
    assert _simulate(out, 2, 3) == 0  # 6 sub-regions
    return out


def test_simulate_into_an_existing_farm_is_refused_naming_the_folder(old_farm: Path, capsys) -> None:
    before = _tree(old_farm)
    capsys.readouterr()
    assert _simulate(old_farm, 1, 1) == 2
    err = capsys.readouterr().err
    assert str(old_farm) in err and "is not empty" in err and "--overwrite" in err
    assert _tree(old_farm) == before


def test_overwrite_replaces_the_whole_farm_leaving_nothing_of_the_old_one(old_farm: Path) -> None:
    assert _simulate(old_farm, 1, 1, "--seed", "3", "--preview", "--overwrite") == 0
    subs = sorted(str(p.parent.relative_to(old_farm)) for p in old_farm.rglob("manifest.json"))
    assert subs == [f"{DATE}/row-01/sub-01"]
    assert sorted(p.name for p in old_farm.iterdir()) == [DATE, "preview.png"]
    assert sorted(p.name for p in old_farm.parent.iterdir()) == ["farm"]  # no temp or old folder beside it


def test_overwrite_refuses_a_folder_that_holds_more_than_a_farm(old_farm: Path, capsys) -> None:
    notes = old_farm / "notes.txt"
    notes.write_text("season plan")
    before = _tree(old_farm)
    capsys.readouterr()
    assert _simulate(old_farm, 1, 1, "--overwrite") == 2
    err = capsys.readouterr().err
    assert str(old_farm) in err and "notes.txt" in err and "not a simulated farm" in err
    assert _tree(old_farm) == before


def test_an_empty_existing_folder_is_written_into(tmp_path: Path) -> None:
    out = tmp_path / "empty"
    out.mkdir()
    assert _simulate(out, 1, 2) == 0
    assert len(list(out.rglob("manifest.json"))) == 2


def test_out_that_is_a_file_is_refused(tmp_path: Path, capsys) -> None:
    out = tmp_path / "farm.txt"
    out.write_text("x")
    assert _simulate(out, 1, 1) == 2
    assert f"{out}: --out is a file" in capsys.readouterr().err
    assert out.read_text() == "x"
