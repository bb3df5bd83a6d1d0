-- Hand counts and their comparison with the estimates (run after 01_tables.sql).
--
-- pepperq hand-counts import FILE.csv --store S loads a scout's counts into hand_counts/date=<date>/; they are
-- published with their night (published/date=<date>/hand_counts.parquet, under the night's manifest), so the
-- views, pinned readers and pepperq sql read them as they read the estimates.

-- One row per quality class per hand-counted sub-region and night: what the scout counted.
CREATE OR REPLACE VIEW hand_counts AS
SELECT date, * EXCLUDE (date)
FROM read_parquet('published/date=*/hand_counts.parquet', hive_partitioning = true, hive_types = {'date': DATE});

-- The hand counts beside the estimates of the same night, sub-region and quality (matched by quality name), and
-- the run that made the estimate (model, tracker settings). estimated is NULL when the night has no published
-- estimate of that sub-region (its run failed, or it was not processed). error = estimated - hand_count;
-- error_pct = 100 * error / hand_count (NULL when hand_count is 0).
CREATE OR REPLACE VIEW count_validation AS
SELECT h.date, h.row, h.sub_region, h.quality, h.quality_name,
       h.count AS hand_count,
       c.count AS estimated,
       (c.count - h.count)::BIGINT AS error,
       CASE WHEN h.count > 0 THEN 100.0 * (c.count - h.count) / h.count END AS error_pct,
       h.who, h.note, r.run_id, r.model_name, r.model_version, r.tracker_params
FROM hand_counts h
LEFT JOIN counts c ON c.date = h.date AND c.row = h.row AND c.sub_region = h.sub_region
                  AND c.quality_name = h.quality_name
LEFT JOIN runs r ON r.date = h.date AND r.row = h.row AND r.sub_region = h.sub_region;
