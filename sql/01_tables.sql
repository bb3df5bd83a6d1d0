-- pepperq track store: one view per table.
--
-- Paths are relative to the store root: DuckDB resolves them against `file_search_path`
-- (pepperq sets it), or against the working directory, so any DuckDB client started in the store
-- folder can run this file:   cd <store> && duckdb -c ".read sql/01_tables.sql" -c "FROM counts"
-- In <store>/pepperq.duckdb pepperq writes them with the store's absolute path in front of
-- 'published/' (a database keeps no file_search_path), so it opens from any folder:
--     duckdb -readonly <store>/pepperq.duckdb -c "FROM counts"
-- A moved or copied store: `pepperq store rehome --store <new place>` (or its next night) re-points them.
--
-- The views read published/date=<YYYY-MM-DD>/<table>.parquet: per night, every sub-region's rows
-- (columns row, sub_region) concatenated from the source of truth data/date=*/row=*/sub_region=*/
-- (see pepperq/store/track_store.py). The night date=1970-01-01 holds zero-row files so the views
-- bind on an empty store.

-- One row per detection per frame (track_id = -1: the tracker did not assign it).
CREATE OR REPLACE VIEW detections AS
SELECT date, * EXCLUDE (date)
FROM read_parquet('published/date=*/detections.parquet', hive_partitioning = true, hive_types = {'date': DATE});

-- One row per tracked fruit: frames, box summary, scores, quality votes and final quality, position.
CREATE OR REPLACE VIEW tracks AS
SELECT date, * EXCLUDE (date)
FROM read_parquet('published/date=*/tracks.parquet', hive_partitioning = true, hive_types = {'date': DATE});

-- The fruit count per sub-region x quality (every quality class, zeros included).
CREATE OR REPLACE VIEW counts AS
SELECT date, * EXCLUDE (date)
FROM read_parquet('published/date=*/counts.parquet', hive_partitioning = true, hive_types = {'date': DATE});

-- The run record of each published sub-region (model, tracker parameters, frames, skips, durations).
CREATE OR REPLACE VIEW runs AS
SELECT date, * EXCLUDE (date)
FROM read_parquet('published/date=*/runs.parquet', hive_partitioning = true, hive_types = {'date': DATE});

-- Every processing attempt, ok or failed (failed ones say why in error_type / error).
CREATE OR REPLACE VIEW attempts AS
SELECT date, * EXCLUDE (date)
FROM read_parquet('published/date=*/attempts.parquet', hive_partitioning = true, hive_types = {'date': DATE});
