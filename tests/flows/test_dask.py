"""The same nightly flow with its sub-region tasks on a real dask.distributed LocalCluster."""

from __future__ import annotations

from pathlib import Path

import pytest

from pepperq.store import TrackStore
from tests.store.captures import make_night

DATE = "2026-12-01"


@pytest.mark.slow
def test_nightly_on_a_local_dask_cluster(prefect_harness, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    from flows.nightly import NightParameters, nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    expected = make_night(captures, DATE, num_frames=40)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        state = nightly(date=DATE, params=NightParameters(captures=str(captures), store=str(store), model="oracle",
                                                 dask_address=cluster.scheduler_address), return_state=True)
        assert state.is_completed(), state.message
        with distributed.Client(cluster) as client:
            # The tasks ran in the workers' processes, each writing its own slice to the shared store.
            worker_pids = set(client.run(lambda: __import__("os").getpid()).values())
    assert len(worker_pids) == 2
    rows = TrackStore(store).query(
        "SELECT row, quality_name, sum(count)::INT AS n FROM counts GROUP BY ALL ORDER BY ALL").to_pylist()
    got: dict = {}
    for r in rows:
        got.setdefault(r["row"], {})[r["quality_name"]] = r["n"]
    assert got == expected
    hosts = TrackStore(store).query("SELECT DISTINCT host FROM runs").column("host").to_pylist()
    assert {int(h.rsplit(":", 1)[1]) for h in hosts} <= worker_pids
