-- Summaries over the table views of 01_tables.sql (run that file first).

-- Fruit per row per day per quality, summed over the row's sub-regions, with the quality's share.
CREATE OR REPLACE VIEW quality_by_row_day AS
SELECT date, row, quality, quality_name,
       sum(count)::BIGINT AS count,
       coalesce(sum(count) / nullif(sum(sum(count)) OVER (PARTITION BY date, row), 0), 0)::DOUBLE AS share
FROM counts
GROUP BY date, row, quality, quality_name;

-- One line per row per day: fruit counted, sub-regions, frames, detections, tracks, processing time.
CREATE OR REPLACE VIEW row_day_summary AS
WITH c AS (
    SELECT date, row,
           sum(count)::BIGINT AS fruit,
           list({'quality': quality_name, 'count': count} ORDER BY quality) AS by_quality_sr
    FROM counts GROUP BY date, row
), q AS (
    SELECT date, row, list({'quality': quality_name, 'count': count} ORDER BY quality) AS by_quality
    FROM quality_by_row_day GROUP BY date, row
), r AS (
    SELECT date, row,
           count(*)::INTEGER AS sub_regions,
           sum(frames_read)::BIGINT AS frames_read,
           sum(frames_skipped)::BIGINT AS frames_skipped,
           sum(num_detections)::BIGINT AS detections,
           sum(num_tracks)::BIGINT AS tracks,
           sum(total_s)::DOUBLE AS processing_s,
           string_agg(DISTINCT model_name || '@' || model_version, ', ') AS models,
           max(finished_at) AS last_finished_at
    FROM runs GROUP BY date, row
)
SELECT r.date, r.row, r.sub_regions, coalesce(c.fruit, 0) AS fruit, q.by_quality,
       r.frames_read, r.frames_skipped, r.detections, r.tracks, r.processing_s, r.models, r.last_finished_at
FROM r LEFT JOIN c USING (date, row) LEFT JOIN q USING (date, row);

-- One line per sub-region per day: its counts by quality next to its run record.
CREATE OR REPLACE VIEW sub_region_summary AS
SELECT r.date, r.row, r.sub_region, r.run_id, r.night_run_id,
       c.fruit, c.by_quality,
       r.frames_expected, r.frames_read, r.frames_skipped, r.skip_reasons,
       r.num_detections, r.num_tracks, r.model_name, r.model_version, r.total_s, r.finished_at
FROM runs r
LEFT JOIN (SELECT date, row, sub_region, sum(count)::BIGINT AS fruit,
                  list({'quality': quality_name, 'count': count} ORDER BY quality) AS by_quality
           FROM counts GROUP BY ALL) c USING (date, row, sub_region);

-- Each nightly flow run: how many sub-regions it processed, how many failed (after retries), its status.
CREATE OR REPLACE VIEW night_runs AS
WITH last AS (
    SELECT night_run_id, date, row, sub_region,
           arg_max(status, finished_at) AS status,
           min(started_at) AS started_at, max(finished_at) AS finished_at
    FROM attempts
    WHERE night_run_id IS NOT NULL
    GROUP BY night_run_id, date, row, sub_region
)
SELECT night_run_id, min(date) AS date,
       count(*)::INTEGER AS sub_regions,
       count(*) FILTER (WHERE status = 'ok')::INTEGER AS ok,
       count(*) FILTER (WHERE status = 'failed')::INTEGER AS failed,
       CASE WHEN count(*) FILTER (WHERE status = 'failed') = 0 THEN 'complete'
            WHEN count(*) FILTER (WHERE status = 'ok') = 0 THEN 'failed'
            ELSE 'partial' END AS status,
       min(started_at) AS started_at, max(finished_at) AS finished_at
FROM last
GROUP BY night_run_id;

-- Slices whose latest attempt failed (the published data, if any, is from an earlier run).
CREATE OR REPLACE VIEW failures AS
SELECT date, row, sub_region, run_id, night_run_id, error_type, error, finished_at
FROM (SELECT *, row_number() OVER (PARTITION BY date, row, sub_region ORDER BY finished_at DESC, run_id DESC) AS rn
      FROM attempts)
WHERE rn = 1 AND status = 'failed';
