"""One parameter set for nightly, backfill, the deployment and both CLIs, and every parameter reaches its use."""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import threading
import time
import typing
from pathlib import Path

import pytest
from pydantic import ValidationError

from flows.parameters import NightParameters, from_arguments
from pepperq import pipeline
from pepperq.config import CaptureConfig, TrackerConfig
from pepperq.store import TrackStore
from tests.store.captures import make_night

DATE = "2026-12-01"
FIELDS = set(NightParameters.model_fields)
#: A value other than the default for every field, as a command line gives it and as the field holds it.
NON_DEFAULT = {
    "captures": (["/c"], "/c"), "store": (["/s"], "/s"), "model": (["oracle"], "oracle"),
    "detector_backend": (["onnxruntime"], "onnxruntime"),
    "rows": (["r01", "r02"], ["r01", "r02"]), "farm_config": (["/f.toml"], "/f.toml"),
    "tracker": (['{"min_score": 0.6}'], {"min_score": 0.6}), "tracker_settings": (["paper"], "paper"),
    "tracker_name": (["bytetrack"], "bytetrack"), "reports_dir": (["/r"], "/r"),
    "lock_wait_s": (["2.5"], 2.5), "batch_size": (["3"], 3), "max_parallel": (["4"], 4),
    "dask_address": (["tcp://h:8786"], "tcp://h:8786"), "dask_workers": (["5"], 5),
}


def _dests(parser) -> set[str]:
    return {a.dest for a in parser._actions if a.dest != "help"}


def test_nightly_backfill_and_deploy_take_the_same_parameter_set() -> None:
    from flows import deploy, nightly

    for fn, own in ((nightly.nightly.fn, {"date"}), (nightly.backfill.fn, {"start", "end"})):
        sig = inspect.signature(fn)
        assert set(sig.parameters) == own | {"params"}
        assert all(p.kind is p.KEYWORD_ONLY for p in sig.parameters.values())
        assert typing.get_type_hints(fn)["params"] is NightParameters
    schema = nightly.nightly.parameters.model_dump()
    assert set(schema["definitions"]["NightParameters"]["properties"]) == FIELDS  # what the UI and server see
    assert _dests(nightly.build_parser()) == FIELDS | {"date", "end"}
    assert _dests(deploy.build_parser()) == FIELDS | {"cron", "name", "work_pool"}
    d = deploy.build_deployment(params=NightParameters(model="oracle"))
    assert set(d.parameters) == {"params"} and set(d.parameters["params"]) == FIELDS
    assert set(NON_DEFAULT) == FIELDS  # a new field gets a value in this test too


@pytest.mark.parametrize("command", ["nightly", "deploy"])
def test_every_flag_sets_its_parameter(command: str) -> None:
    from flows import deploy, nightly

    parser = (nightly if command == "nightly" else deploy).build_parser()
    argv = [x for name, (flag, _) in NON_DEFAULT.items() for x in ["--" + name.replace("_", "-"), *flag]]
    got = from_arguments(parser.parse_args(argv))
    assert got == NightParameters(**{name: value for name, (_, value) in NON_DEFAULT.items()})
    assert all(getattr(got, k) != f.default for k, f in NightParameters.model_fields.items())


def test_the_parameters_are_validated() -> None:
    with pytest.raises(ValidationError, match="lock_wait"):
        NightParameters.model_validate({"captures": "/c", "lock_wait": 30})  # misspelt: refused, not ignored
    with pytest.raises(ValidationError, match="batch_size"):
        NightParameters(batch_size=0)
    with pytest.raises(ValidationError, match="tracker_settings"):
        NightParameters(tracker_settings="tuned")
    assert typing.get_args(NightParameters.model_fields["tracker_settings"].annotation) == pipeline.TRACKER_SETTINGS
    with pytest.raises(ValidationError):
        NightParameters().batch_size = 4  # frozen


def test_paths_are_made_absolute(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    p = NightParameters(captures="c", store="s", farm_config="f.toml", reports_dir="r").absolute()
    assert (p.captures, p.store, p.farm_config, p.reports_dir) == tuple(str(tmp_path / n) for n in ("c", "s", "f.toml", "r"))
    assert NightParameters().absolute().model == NightParameters().model


def test_detector_threads_are_decided_from_this_machine_and_the_parallelism(monkeypatch) -> None:
    from flows import nightly

    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert [nightly.detector_threads_here(n) for n in (1, 2, 3, 8, 16)] == [8, 4, 2, 1, 1]
    monkeypatch.setattr(nightly, "_in_dask_worker", lambda: True)
    assert nightly.detector_threads_here(1) == 1  # a single-threaded Dask worker: one torch thread


@pytest.fixture
def spy_runs(monkeypatch) -> list[dict]:
    """The keyword arguments of every ``pipeline.run_sub_region`` call (the thread pool runs them in-process)."""
    calls: list[dict] = []
    real = pipeline.run_sub_region

    def spy(**kwargs):
        calls.append(kwargs)
        return real(**kwargs)

    monkeypatch.setattr(pipeline, "run_sub_region", spy)
    return calls


@pytest.mark.slow
def test_backfill_uses_every_parameter(prefect_harness, tmp_path: Path, spy_runs: list[dict], monkeypatch) -> None:
    """reports_dir, lock_wait_s, farm_config ([tracker], [capture]), batch_size, rows, the detector backend and the
    tracker reach their use."""
    import shutil

    from flows.nightly import backfill

    captures, store, reports = tmp_path / "captures", tmp_path / "store", tmp_path / "reports"
    make_night(captures, DATE, num_frames=40)
    linked = captures / DATE / "r01" / "s01"  # read only with the farm config's [capture] follow_symlinks
    shutil.move(linked / "frames", tmp_path / "elsewhere")
    (linked / "frames").symlink_to(tmp_path / "elsewhere")
    farm = tmp_path / "farm.toml"
    farm.write_text("[capture]\nfollow_symlinks = true\n[tracker]\nmin_score = 0.55\n")
    monkeypatch.setattr(os, "cpu_count", lambda: 6)
    params = NightParameters(captures=str(captures), store=str(store), model="oracle", rows=["r01"], batch_size=3,
                             farm_config=str(farm), reports_dir=str(reports), lock_wait_s=60, max_parallel=3,
                             detector_backend="onnxruntime")
    held = threading.Event()

    def hold_the_night() -> None:  # another run of the night: the backfill must wait for it, not be refused
        with TrackStore(store).night_lock(DATE):
            held.set()
            time.sleep(3)

    holder = threading.Thread(target=hold_the_night)
    holder.start()
    held.wait()
    t0 = time.monotonic()
    statuses = backfill(start=DATE, end=DATE, params=params)
    holder.join()
    assert statuses == {DATE: "complete"} and time.monotonic() - t0 >= 3
    assert sorted((c["row"], c["sub_region"]) for c in spy_runs) == [("r01", "s01"), ("r01", "s02")]
    for call in spy_runs:
        assert call["batch_size"] == 3 and call["model"] == "oracle" and call["detector_threads"] == 2
        assert call["detector_backend"] == "onnxruntime"
        assert call["capture"] == dataclasses.asdict(CaptureConfig(follow_symlinks=True))
        assert call["tracker"] == dataclasses.asdict(TrackerConfig(min_score=0.55))
        assert str(farm) in call["tracker_source"] and call["store_root"] == str(store)
    runs = TrackStore(store).query("SELECT batch_size, tracker_params FROM runs").to_pylist()
    assert [r["batch_size"] for r in runs] == [3, 3]
    assert {json.loads(r["tracker_params"])["min_score"] for r in runs} == {0.55}
    assert any((reports / DATE).iterdir()), "the night's reports go to reports_dir"
    assert not (store / "reports").exists()


@pytest.mark.slow
def test_the_default_tracker_is_not_named(prefect_harness, tmp_path: Path, spy_runs: list[dict]) -> None:
    """Without --tracker-name the sub-region runs the pipeline's default tracker (no keyword passed)."""
    from flows.nightly import nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    make_night(captures, DATE, {"r01": {"s01": ["red"]}}, num_frames=40)
    state = nightly(date=DATE, params=NightParameters(captures=str(captures), store=str(store), model="oracle"),
                    return_state=True)
    assert state.is_completed(), state.message
    assert [c.get("tracker_name", "paper") for c in spy_runs] == ["paper"]


@pytest.mark.slow
@pytest.mark.skipif("tracker_name" not in inspect.signature(pipeline.run_sub_region).parameters,
                    reason="pipeline.run_sub_region has no tracker_name yet: it comes with the tracker registry "
                           "(issue 18, branch w18a); run this test after that branch is merged")
def test_a_named_tracker_reaches_the_sub_region(prefect_harness, tmp_path: Path, spy_runs: list[dict]) -> None:
    from flows.nightly import nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    make_night(captures, DATE, {"r01": {"s01": ["red", "green"]}}, num_frames=40)
    params = NightParameters(captures=str(captures), store=str(store), model="oracle", tracker_name="bytetrack")
    state = nightly(date=DATE, params=params, return_state=True)
    assert state.is_completed(), state.message
    assert [c["tracker_name"] for c in spy_runs] == ["bytetrack"]
    (record,) = TrackStore(store).query("SELECT * FROM runs").to_pylist()
    assert "bytetrack" in json.dumps(record, default=str).lower()
