"""The nightly flow with its sub-region tasks on real dask.distributed worker processes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pepperq.store import TrackStore
from tests.store.captures import make_night

DATE = "2026-12-01"


def _counts(store: Path) -> dict:
    got: dict = {}
    for r in TrackStore(store).query(
            "SELECT row, quality_name, sum(count)::INT AS n FROM counts GROUP BY ALL ORDER BY ALL").to_pylist():
        got.setdefault(r["row"], {})[r["quality_name"]] = r["n"]
    return got


def _writer_pids(store: Path) -> list[int]:
    """The pid of the process that wrote each sub-region's run record (``host`` is ``<hostname>:<pid>``)."""
    hosts = TrackStore(store).query("SELECT host FROM runs ORDER BY row, sub_region").column("host").to_pylist()
    return [int(h.rsplit(":", 1)[1]) for h in hosts]


def _task_runs(night_run_id: str) -> list[str]:
    """States of the ``process-sub-region`` task runs the flow's Prefect API knows of, under this night."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId, TaskRunFilter, \
        TaskRunFilterName

    with get_client(sync_client=True) as client:
        subflows = client.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[night_run_id])))
        runs = client.read_task_runs(
            flow_run_filter=FlowRunFilter(id={"any_": [str(f.id) for f in subflows]}),
            task_run_filter=TaskRunFilter(name=TaskRunFilterName(like_="/")))
    return sorted(r.state.name for r in runs if r.task_key.startswith("process_task"))


@pytest.mark.slow
def test_nightly_on_an_existing_dask_cluster(prefect_harness, tmp_path: Path) -> None:
    """Sub-regions run in two different worker processes (not the flow's) and the counts are the truth."""
    distributed = pytest.importorskip("distributed")
    from prefect.settings import PREFECT_API_URL

    from flows.nightly import NightParameters, nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    expected = make_night(captures, DATE, {"r01": {"s01": ["red"], "s02": ["green"]}, "r02": {"s01": ["red"]},
                                           "r03": {"s01": ["mixed", "red"]}}, num_frames=120)
    # As flows/README says for a cluster of its own: the workers get the flow's Prefect API in their environment.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  env={"PREFECT_API_URL": PREFECT_API_URL.value()}) as cluster:
        params = NightParameters(captures=str(captures), store=str(store), model="oracle",
                                 dask_address=cluster.scheduler_address)
        state = nightly(date=DATE, params=params, return_state=True)
        assert state.is_completed(), state.message
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
    assert _counts(store) == expected
    pids = _writer_pids(store)
    assert len(pids) == 4 and set(pids) == worker_pids and len(worker_pids) == 2 and os.getpid() not in pids
    assert _task_runs(state.result(raise_on_failure=False)["night_run_id"]) == ["Completed"] * 4


@pytest.mark.slow
def test_nightly_on_a_local_cluster_of_its_own(prefect_harness, tmp_path: Path) -> None:
    """``dask_workers=2``: two worker processes do the sub-regions and report them to the flow's API."""
    pytest.importorskip("distributed")
    from flows.nightly import NightParameters, nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    expected = make_night(captures, DATE, num_frames=120)
    params = NightParameters(captures=str(captures), store=str(store), model="oracle", dask_workers=2)
    state = nightly(date=DATE, params=params, return_state=True)
    assert state.is_completed(), state.message
    assert _counts(store) == expected
    pids = _writer_pids(store)
    assert len(set(pids)) == 2 and os.getpid() not in pids
    assert _task_runs(state.result(raise_on_failure=False)["night_run_id"]) == ["Completed"] * 3


def test_a_local_cluster_is_told_the_flows_api(prefect_harness) -> None:
    """The local cluster's workers get the flow's API address in their environment.

    In Prefect's ephemeral mode (no ``PREFECT_API_URL``: ``python -m flows.nightly`` without a server) a
    worker not told it starts a temporary Prefect server of its own in each process (~20 s each,
    benchmarks/results/dask.json) and records its task runs there. The test harness hands its URL to the
    workers through Prefect's settings, so this is checked on the runner the flow builds.
    """
    pytest.importorskip("prefect_dask")
    from prefect import flow

    from flows.nightly import NightParameters, make_task_runner

    @flow
    def runner_and_api() -> tuple[dict, str]:
        from prefect.context import FlowRunContext

        runner = make_task_runner(NightParameters(dask_workers=3))
        return runner.cluster_kwargs, str(FlowRunContext.get().client.api_url).rstrip("/")

    kwargs, api = runner_and_api()
    assert kwargs["env"] == {"PREFECT_API_URL": api} and api.startswith("http")
    assert (kwargs["n_workers"], kwargs["threads_per_worker"], kwargs["processes"]) == (3, 1, True)
    assert make_task_runner(NightParameters(max_parallel=3))._max_workers == 3
