"""The work-pool deployment: the repository's prefect.yaml and ``python -m flows.deploy --work-pool`` register the
same deployment (entrypoint, schedule in the farm's timezone, every night parameter) on a Prefect server."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from flows.parameters import NightParameters

REPO = Path(__file__).resolve().parents[2]


def _yaml_deployment() -> dict:
    doc = yaml.safe_load((REPO / "prefect.yaml").read_text(encoding="utf-8"))
    (dep,) = doc["deployments"]
    return dep


def test_prefect_yaml_sets_every_night_parameter_and_the_farms_timezone() -> None:
    from flows.deploy import DEPLOYMENT_NAME, ENTRYPOINT

    dep = _yaml_deployment()
    assert (dep["name"], dep["entrypoint"]) == (DEPLOYMENT_NAME, ENTRYPOINT)
    path, _, name = dep["entrypoint"].partition(":")
    assert (REPO / path).is_file() and f"def {name}(" in (REPO / path).read_text(encoding="utf-8")
    assert set(dep["parameters"]) == {"params"}  # no date: each run processes last night
    given = dep["parameters"]["params"]
    assert set(given) == set(NightParameters.model_fields)  # every parameter settable at deploy time
    NightParameters.model_validate({k: v for k, v in given.items() if v is not None})
    (schedule,) = dep["schedules"]
    farm = tomllib.loads((REPO / given["farm_config"]).read_text(encoding="utf-8"))
    assert schedule["timezone"] == farm["timezone"]
    assert dep["work_pool"]["name"]


def _api_env(home: Path) -> dict[str, str]:
    from prefect.settings import PREFECT_API_URL

    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PYTHONPATH=str(REPO), PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               PREFECT_API_URL=PREFECT_API_URL.value())  # the test harness's temporary server
    return env


def _read(name: str):
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        return client.read_deployment_by_name(f"nightly/{name}")


def _make_pool(name: str) -> None:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate

    with get_client(sync_client=True) as client:
        client.create_work_pool(WorkPoolCreate(name=name, type="process"), overwrite=True)


@pytest.mark.slow
def test_prefect_deploy_registers_the_yaml_deployment(prefect_harness, tmp_path: Path) -> None:
    """``prefect deploy --all`` with prefect.yaml, run from the checkout as flows/README says."""
    dep = _yaml_deployment()
    _make_pool(dep["work_pool"]["name"])
    proc = subprocess.run([str(Path(sys.executable).parent / "prefect"), "--no-prompt", "deploy", "--all"],
                          cwd=REPO, env=_api_env(tmp_path / "home"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    got = _read(dep["name"])
    assert got.work_pool_name == dep["work_pool"]["name"] and got.entrypoint == dep["entrypoint"]
    (sched,) = got.schedules
    assert (sched.schedule.cron, sched.schedule.timezone) == (dep["schedules"][0]["cron"],
                                                             dep["schedules"][0]["timezone"])
    assert got.parameters["params"]["store"] == "/data/store"
    assert got.pull_steps == [{"prefect.deployments.steps.set_working_directory": {"directory": str(REPO)}}]


@pytest.mark.slow
def test_flows_deploy_registers_on_a_work_pool_in_the_farms_timezone(prefect_harness, tmp_path: Path,
                                                                     monkeypatch, capsys) -> None:
    import flows.deploy as deploy

    _make_pool("farm-pool")
    monkeypatch.setattr(deploy, "schedule_problem", lambda: None)  # the harness's server runs no scheduler
    captures = tmp_path / "captures"
    captures.mkdir()
    farm = tmp_path / "farm.toml"
    farm.write_text('timezone = "America/Lima"\n')
    argv = ["--work-pool", "farm-pool", "--name", "farm-a", "--cron", "15 6 * * *", "--captures", str(captures),
            "--store", str(tmp_path / "store"), "--model", "oracle", "--farm-config", str(farm), "--batch-size", "4",
            "--reports-dir", str(tmp_path / "reports")]
    assert deploy.main(argv) == 0
    assert "prefect worker start --pool farm-pool" in capsys.readouterr().out
    got = _read("farm-a")
    assert got.work_pool_name == "farm-pool" and got.entrypoint == deploy.ENTRYPOINT
    (sched,) = got.schedules
    assert (sched.schedule.cron, sched.schedule.timezone) == ("15 6 * * *", "America/Lima")
    stored = NightParameters.model_validate(got.parameters["params"])
    assert stored == NightParameters(captures=str(captures), store=str(tmp_path / "store"), model="oracle",
                                     farm_config=str(farm), batch_size=4, reports_dir=str(tmp_path / "reports"))
    assert not (tmp_path / "store").exists()  # registering writes nothing of the farm's
    # A work pool that does not exist: one line saying how to create it, nothing registered.
    assert deploy.main([*argv[:1], "no-such-pool", *argv[2:3], "farm-b", *argv[4:]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "prefect work-pool create no-such-pool --type process" in err, err
