"""``pepperq sql``: SQL from a file or stdin, Markdown output, per-quality counts as columns in table mode."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from pepperq.cli import main
from tests.store.test_cli import store  # noqa: F401  (the fixture: a store of two rows, one night)

SUMMARY = "SELECT row, fruit, by_quality FROM row_day_summary ORDER BY row"


def _json(store: Path, capsys) -> list[dict]:
    assert main(["sql", SUMMARY, "--store", str(store), "--format", "json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_table_shows_per_quality_counts_as_columns(store: Path, capsys) -> None:
    doc = _json(store, capsys)
    qualities = [e["quality"] for e in doc[0]["by_quality"]]
    assert main(["sql", SUMMARY, "--store", str(store)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["row", "fruit", *qualities] and "…" not in "".join(out)
    for line, r in zip(out[2:4], doc):
        got = dict(zip(qualities, (int(x) for x in line.split()[2:])))
        assert got == {e["quality"]: e["count"] for e in r["by_quality"]}
        assert sum(got.values()) == r["fruit"]


def test_markdown_output(store: Path, capsys) -> None:
    doc = _json(store, capsys)
    assert main(["sql", SUMMARY, "--store", str(store), "--format", "markdown"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[:2] == ["row", "fruit"] and len(header) == 2 + len(doc[0]["by_quality"])
    assert lines[1].startswith("| --- | ---: |")  # text left, numbers right
    assert [c.strip() for c in lines[2].strip("|").split("|")][:2] == ["r01", str(doc[0]["fruit"])]
    assert len(lines) == 4  # header, rule, two rows
    # A '|' inside a value is escaped, so the table keeps its columns.
    assert main(["sql", "SELECT 'a|b' AS x, 1 AS n", "--store", str(store), "--format", "markdown"]) == 0
    assert "| a\\|b | 1 |" in capsys.readouterr().out


def test_sql_from_a_file_and_from_stdin(store: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    q = tmp_path / "q.sql"
    q.write_text("-- fruit per row\nSELECT row, fruit FROM row_day_summary\nORDER BY row\n")
    assert main(["sql", "--file", str(q), "--store", str(store), "--format", "json"]) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert [r["row"] for r in from_file] == ["r01", "r02"]
    monkeypatch.setattr("sys.stdin", io.StringIO(q.read_text()))
    assert main(["sql", "-", "--store", str(store), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == from_file
    monkeypatch.setattr("sys.stdin", io.StringIO(q.read_text()))
    assert main(["sql", "-f", "-", "--store", str(store), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == from_file


@pytest.mark.parametrize("argv, message", [
    (["sql"], "give the SQL as the argument or with --file (one of them"),
    (["sql", "SELECT 1", "--file", "q.sql"], "give the SQL as the argument or with --file, not both"),
    (["sql", "--file", "missing.sql"], "--file missing.sql: no such file"),
    (["sql", "   "], "no SQL in it"),
])
def test_bad_sql_sources_exit_2_with_the_reason(store: Path, capsys, argv, message, monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv + ["--store", str(store)]) == 2
    assert message in capsys.readouterr().err

