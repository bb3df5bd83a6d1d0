"""Test harness only: run one night with a SIGKILL (or a pause) armed at a chosen point, then die there.

The hooks are installed by monkeypatching in this process before the night starts; no library code
reads them. ``--mode library`` runs :func:`tests.reliability.night.run_night` (the nightly flow's
steps without Prefect); ``--mode flow`` runs ``flows.nightly.main`` (real Prefect, ephemeral server).

    python tests/reliability/killer.py --point detect --after 5 --mode library \
        --captures C --store S --date 2026-12-01

Points (the ``--after``-th time the process reaches it, counting from 1):

    detect              after a detector batch returns (mid sub-region, the slice's temp folder open)
    parquet-detections  after a detections row group is written (the Parquet file has no footer yet)
    parquet-tracks      tracks.parquet written, then cut to half its size (a torn write)
    commit-gen          the slice's temp folder renamed to its generation, before the symlink swap
    commit-link         just before the slice's symlink swap (the commit point)
    attempt             an attempt record's temp file written, before its rename
    publish             a night's published folder fully written, before its rename
    publish-link        just before the published night's symlink swap
    views               after the N-th statement of the DuckDB view refresh
    checkpoint          just before the view refresh's CHECKPOINT
    pause               after a sub-region finished: create --ready, wait for --go (then go on)
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

POINTS = ("detect", "parquet-detections", "parquet-tracks", "commit-gen", "commit-link", "attempt", "publish",
          "publish-link", "views", "checkpoint", "pause")


class Trigger:
    def __init__(self, after: int, action) -> None:
        self.after, self.action, self.hits = after, action, 0

    def hit(self) -> None:
        self.hits += 1
        if self.hits == self.after:
            self.action()


def die() -> None:
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def arm(point: str, after: int, ready: Path | None = None, go: Path | None = None) -> None:
    import pepperq.store.queries as store_queries  # where refresh_views opens the database
    import pepperq.store.track_store as ts

    def pause() -> None:
        assert ready is not None and go is not None
        ready.touch()
        deadline = time.monotonic() + 120
        while not go.exists() and time.monotonic() < deadline:
            time.sleep(0.05)

    t = Trigger(after, pause if point == "pause" else die)
    if point == "detect":
        from pepperq.evaluate.oracle import GroundTruthDetector

        real_detect = GroundTruthDetector.detect_batch

        def detect_batch(self, images, frame_indices):
            out = real_detect(self, images, frame_indices)
            t.hit()
            return out

        GroundTruthDetector.detect_batch = detect_batch
    elif point == "parquet-detections":
        real_wd = ts.SliceWriter.write_detections

        def write_detections(self, table):
            real_wd(self, table)
            if table.num_rows:
                t.hit()

        ts.SliceWriter.write_detections = write_detections
    elif point == "parquet-tracks":
        real_wt = ts.pq.write_table

        def write_table(table, where, *a, **kw):
            real_wt(table, where, *a, **kw)
            if Path(str(where)).name == "tracks.parquet":
                size = os.path.getsize(where)
                with open(where, "r+b") as fh:
                    fh.truncate(size // 2)
                t.hit()

        ts.pq.write_table = write_table
    elif point in ("commit-gen", "commit-link", "attempt", "publish", "publish-link"):
        real_replace = os.replace

        def matches(src: Path, dst: Path) -> bool:
            if point == "commit-gen":
                return dst.name.startswith(".gen~")
            if point == "commit-link":
                return dst.name.startswith("sub_region=")
            if point == "attempt":
                return "attempts" in dst.parts
            if point == "publish":
                return src.parent.name == "published" and src.name.endswith(".tmp")
            return dst.parent.name == "published" and dst.name.startswith("date=")

        def replace(src, dst, *a, **kw):
            hit = matches(Path(str(src)), Path(str(dst)))
            if hit and point != "commit-gen":
                t.hit()
            real_replace(src, dst, *a, **kw)
            if hit and point == "commit-gen":
                t.hit()

        ts.os.replace = replace
    elif point in ("views", "checkpoint"):
        real_connect = store_queries._connect_with_retry

        class Connection:
            def __init__(self, con) -> None:
                self._con = con

            def execute(self, sql, *a, **kw):
                if point == "checkpoint" and sql.strip().upper() == "CHECKPOINT":
                    t.hit()
                out = self._con.execute(sql, *a, **kw)
                if point == "views":
                    t.hit()
                return out

            def __getattr__(self, name):
                return getattr(self._con, name)

        def connect(path, read_only, retries, delay_s):
            con = real_connect(path, read_only, retries, delay_s)
            return con if read_only else Connection(con)

        store_queries._connect_with_retry = connect
    elif point == "pause":
        from pepperq import pipeline

        real_run = pipeline.run_sub_region

        def run_sub_region(*a, **kw):
            out = real_run(*a, **kw)
            t.hit()
            return out

        pipeline.run_sub_region = run_sub_region
    else:
        raise SystemExit(f"unknown point {point!r}; expected one of {POINTS}")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--point", choices=POINTS + ("none",), default="none")
    p.add_argument("--after", type=int, default=1)
    p.add_argument("--mode", choices=("library", "flow"), default="library")
    p.add_argument("--captures", required=True)
    p.add_argument("--store", required=True)
    p.add_argument("--date", required=True)
    p.add_argument("--ready", type=Path)
    p.add_argument("--go", type=Path)
    p.add_argument("--max-parallel", type=int, default=1)
    args = p.parse_args()
    if args.point != "none":
        arm(args.point, args.after, args.ready, args.go)
    if args.mode == "flow":
        from flows.nightly import main as flow_main

        return flow_main(["--date", args.date, "--captures", args.captures, "--store", args.store,
                          "--model", "oracle", "--max-parallel", str(args.max_parallel)])
    from tests.reliability.night import run_night

    out = run_night(args.captures, args.date, args.store)
    print(json.dumps({"night_run_id": out["night_run_id"], "failures": out["failures"]}))
    return 0 if not out["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
