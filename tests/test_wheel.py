"""The built wheel works outside the checkout: a simulated night, ``pepperq sql`` and ``pepperq report``.

The wheel is installed into a fresh venv (no pip, no access to the checkout); the heavy dependencies come
from this test's own environment through a plain path entry, so the checkout's editable install is never
on the path (its ``.pth`` hook is not run for a folder added that way).
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATE = "2026-12-01"


def _run(python: Path, *args: str, cwd: Path, timeout: float = 600) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_HOME=str(cwd / "prefect-home"))
    proc = subprocess.run([str(python), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{args}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # Build from a copy of the tracked files: setuptools reuses a build/ folder, whose stale modules would ship.
    src = tmp_path_factory.mktemp("src") / "pepperq"
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True).stdout
    for name in filter(None, tracked.decode().split("\0")):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        if (REPO / name).is_symlink():
            (src / name).symlink_to(os.readlink(REPO / name))
        elif (REPO / name).is_file():
            shutil.copy2(REPO / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(src)], check=True, capture_output=True, timeout=300)
    (path,) = out.glob("pepperq-*.whl")
    return path


def test_wheel_carries_the_sql(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in sorted((REPO / "sql").rglob("*.sql")):
        assert f"pepperq/_sql/{f.relative_to(REPO / 'sql').as_posix()}" in names, f"{f.name} missing from {wheel.name}"
    assert "pepperq/models/parallel_frcnn_pepper.safetensors" in names
    listed = subprocess.run(["git", "ls-files", "pepperq/*.py", "flows/*.py"], cwd=REPO, check=True,
                            capture_output=True, text=True).stdout.split()
    assert {n for n in names if n.endswith(".py")} == set(listed)  # every module, and no stale one


@pytest.mark.slow
def test_installed_wheel_runs_a_night_outside_the_checkout(wheel: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (target,) = (venv / "lib").glob("python3*/site-packages")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    (target / "_deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    python = venv / "bin" / "python"
    work = tmp_path / "work"
    work.mkdir()

    where = _run(python, "-c", "import pepperq, flows; print(pepperq.__file__); print(flows.__file__)", cwd=work)
    assert all(line.startswith(str(target)) for line in where.split()), where

    _run(python, "-m", "pepperq.cli", "simulate", "--out", "captures", "--start-date", DATE, "--days", "1",
         "--rows", "1", "--sub-regions", "1", "--frames", "30", "--seed", "3", cwd=work)
    _run(python, "-m", "flows.nightly", "--date", DATE, "--captures", "captures", "--store", "store",
         "--model", "oracle", cwd=work)
    out = _run(python, "-m", "pepperq.cli", "sql", "SELECT sum(count)::INT AS n FROM counts", "--store", "store",
               "--format", "csv", cwd=work)
    assert int(out.split()[-1]) > 0, out
    _run(python, "-m", "pepperq.cli", "report", "--date", DATE, "--store", "store", "--out", "reports", cwd=work)
    assert (work / "reports" / DATE / "index.html").is_file()
