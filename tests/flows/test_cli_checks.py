"""The flows' command lines refuse what cannot work in one line, before Prefect starts and before anything is written.

``python -m flows.nightly`` / ``flows.deploy``: a bad date, model, captures folder or farm config is exit 2
and one line naming the flag; a configured Prefect API that does not answer is exit 3 and one line saying
what to start and how to go back to Prefect's ephemeral mode; a schedule without a server is refused (exit 2)
because Prefect's temporary server creates no scheduled runs.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DATE = "2026-12-01"


@pytest.fixture
def farm(tmp_path: Path) -> dict[str, Path]:
    """A captures folder holding one (empty) night, a farm config, and where the store would go (not created)."""
    captures = tmp_path / "captures"
    (captures / DATE).mkdir(parents=True)
    config = tmp_path / "farm.toml"
    config.write_text('timezone = "UTC"\n')
    return {"captures": captures, "store": tmp_path / "store", "farm_config": config, "root": tmp_path}


def _argv(farm: dict[str, Path], **change: str | None) -> list[str]:
    values = {"--date": DATE, "--captures": str(farm["captures"]), "--store": str(farm["store"]),
              "--model": "oracle", "--farm-config": str(farm["farm_config"])}
    values.update({"--" + k.replace("_", "-"): v for k, v in change.items()})
    return [x for k, v in values.items() if v is not None for x in (k, v)]


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize(("change", "says"), [
    ({"date": "01-12-2026"}, "--date '01-12-2026' is not a date YYYY-MM-DD"),
    ({"date": "2026-02-30"}, "--date '2026-02-30' is not a date"),
    ({"date": "2999-01-01"}, "--date 2999-01-01 is in the future"),
    ({"model": "orcale"}, "did you mean 'oracle'?"),
    ({"model": "missing.safetensors"}, "no such weights file"),
    ({"captures": "nowhere"}, "--captures nowhere: no such folder"),
    ({"date": "2026-11-30"}, "no capture folder for the night 2026-11-30"),
    ({"farm_config": "nowhere.toml"}, "nowhere.toml"),
    ({"end": "2026-11-01"}, "--end 2026-11-01 is before --date 2026-12-01"),
    ({"date": None, "end": "2026-12-01"}, "--end needs --date"),
    ({"batch_size": "0"}, "--batch-size: Input should be greater than or equal to 1"),
], ids=["date-format", "date-not-real", "date-future", "model-typo", "model-missing", "captures-missing",
        "night-missing", "farm-config-missing", "end-before-date", "end-without-date", "batch-size"])
def test_nightly_refuses_a_bad_argument_in_one_line_and_writes_nothing(farm, change, says, capsys) -> None:
    from flows import nightly

    assert nightly.main(_argv(farm, **change)) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("python -m flows.nightly: error: ") and says in line, line
    assert not farm["store"].exists()


def test_a_farm_config_with_a_bad_timezone_is_refused(farm, capsys) -> None:
    from flows import deploy, nightly

    farm["farm_config"].write_text('timezone = "Mars/Olympus"\n')
    assert nightly.main(_argv(farm)) == 2
    assert "'Mars/Olympus' is not an IANA time zone" in _one_line(capsys.readouterr().err)
    argv = _argv(farm, date=None)
    assert deploy.main(argv) == 2
    assert "'Mars/Olympus' is not an IANA time zone" in _one_line(capsys.readouterr().err)
    assert not farm["store"].exists()


def test_the_future_is_the_farms_future() -> None:
    """A date is in the future when it is after today *on the farm* (here: its timezone east of UTC)."""
    import datetime as dt

    from flows.checks import ArgumentError, check_date

    now = dt.datetime(2026, 12, 1, 20, 0, tzinfo=dt.timezone.utc)  # 2 Dec 06:00 in Brisbane
    assert check_date("2026-12-02", "--date", "Australia/Brisbane", now) == dt.date(2026, 12, 2)
    with pytest.raises(ArgumentError, match="in the future"):
        check_date("2026-12-02", "--date", "UTC", now)


@pytest.mark.parametrize(("change", "says"), [
    ({"model": "orcale"}, "did you mean 'oracle'?"),
    ({"captures": "nowhere"}, "--captures nowhere: no such folder"),
    ({"cron": "every night"}, "--cron 'every night'"),
], ids=["model-typo", "captures-missing", "cron"])
def test_deploy_refuses_a_bad_argument_in_one_line(farm, change, says, capsys, monkeypatch) -> None:
    import flows.deploy as deploy

    monkeypatch.setattr(deploy, "serve", lambda *a: pytest.fail("served a deployment that cannot work"))
    assert deploy.main(_argv(farm, date=None, **change)) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("python -m flows.deploy: error: ") and says in line, line
    assert not farm["store"].exists()


def _env(home: Path, **more: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PYTHONPATH=str(REPO), PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false", **more)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_a_bad_argument_costs_no_prefect_server_as_a_command(farm) -> None:
    """The real command line: exit 2, one line, no temporary Prefect server started, no store folder."""
    proc = _run(["flows.nightly", *_argv(farm, date="01-12-2026")], _env(farm["root"] / "prefect"), farm["root"])
    assert proc.returncode == 2, proc.stderr
    assert "--date '01-12-2026' is not a date YYYY-MM-DD" in _one_line(proc.stderr)
    assert "temporary server" not in proc.stdout + proc.stderr
    assert not farm["store"].exists()


def test_an_api_that_does_not_answer_is_one_line_saying_how_to_go_back(farm) -> None:
    """``prefect config set PREFECT_API_URL=...`` persists; with the server down a night is one line and exit 3."""
    home = farm["root"] / "prefect"
    env = _env(home)
    url = f"http://127.0.0.1:{_free_port()}/api"  # nothing listens there
    proc = subprocess.run([str(Path(sys.executable).parent / "prefect"), "config", "set", f"PREFECT_API_URL={url}"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = _run(["flows.nightly", *_argv(farm)], env, farm["root"])
    assert proc.returncode == 3, proc.stderr
    line = _one_line(proc.stderr)
    assert url in line and "does not answer" in line and "prefect server start" in line
    assert "prefect config unset PREFECT_API_URL" in line, line  # the way back to the ephemeral mode
    assert "Traceback" not in proc.stderr and not farm["store"].exists()
    # The same from the environment variable: the way back is to unset it.
    proc = _run(["flows.deploy", *_argv(farm, date=None)], _env(farm["root"] / "prefect2", PREFECT_API_URL=url),
                farm["root"])
    assert proc.returncode == 3, proc.stderr
    line = _one_line(proc.stderr)
    assert "environment variable PREFECT_API_URL" in line and "unset" in line


def test_a_schedule_without_a_server_is_refused_saying_what_to_start(farm) -> None:
    """Prefect's ephemeral mode runs no scheduler (its own runner warns 'Cannot schedule flows on an ephemeral
    server'): ``flows.deploy`` without PREFECT_API_URL refuses, instead of serving a schedule that never fires."""
    proc = _run(["flows.deploy", *_argv(farm, date=None)], _env(farm["root"] / "prefect"), farm["root"])
    assert proc.returncode == 2, proc.stderr
    line = _one_line(proc.stderr)
    assert "a schedule needs a Prefect server" in line and "prefect server start" in line
    assert "PREFECT_API_URL" in line and "temporary server" not in proc.stdout
    assert not farm["store"].exists()


def test_a_temporary_server_too_slow_to_start_is_one_line(farm) -> None:
    """Prefect's ephemeral server gets PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS (default 20 s) to answer;
    on a loaded machine it may not: one line saying how to allow longer, exit 3, no store (here: a 1 s limit)."""
    env = _env(farm["root"] / "prefect", PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="1")
    proc = _run(["flows.nightly", *_argv(farm)], env, farm["root"])
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1 and "did not start within 1 s" in lines[0], proc.stderr
    assert "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=120" in lines[0]
    assert "Traceback" not in proc.stderr and not farm["store"].exists()
