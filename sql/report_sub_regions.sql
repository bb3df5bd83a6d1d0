-- Report query: the sub-regions of one night, one line each, with their run record.
--
-- Every sql/report_*.sql file defines one TEMP table macro named after the file: the store applies every
-- sql/*.sql file when it refreshes its views (a TEMP macro leaves nothing in the database), and the
-- report defines it on its own read-only connection, then calls it with bound parameters:
--     SELECT * FROM report_sub_regions(?)
--
-- A published slice gives its run (status 'ok'); a slice with attempts but nothing published gives its
-- latest attempt (status 'failed'). `latest_status` is the status of the slice's latest attempt (a
-- re-run that failed after an earlier success leaves the earlier result published).
-- Parameters: p_night DATE, the capture night.
CREATE OR REPLACE TEMP MACRO report_sub_regions(p_night) AS TABLE
WITH latest AS (
    SELECT *, row_number() OVER (PARTITION BY row, sub_region ORDER BY finished_at DESC, run_id DESC) AS rn
    FROM attempts
    WHERE date = p_night
      AND NOT (row = 'refused-folders' AND sub_region = 'planning')  -- refused folders: report_refused.sql
), published AS (
    SELECT * FROM runs WHERE date = p_night
)
SELECT p.row, p.sub_region, TRUE AS published, p.status, p.error_type, p.error,
       p.model_name, p.model_version, p.qualities,
       p.frames_expected, p.frames_read, p.frames_skipped, p.frames_missing, p.skip_reasons,
       p.num_tracks, p.num_counted, p.started_at, p.finished_at,
       coalesce(l.status, p.status) AS latest_status, l.error AS latest_error
FROM published p
LEFT JOIN latest l ON l.row = p.row AND l.sub_region = p.sub_region AND l.rn = 1
UNION ALL
SELECT l.row, l.sub_region, FALSE AS published, l.status, l.error_type, l.error,
       l.model_name, l.model_version, l.qualities,
       l.frames_expected, l.frames_read, l.frames_skipped, l.frames_missing, l.skip_reasons,
       l.num_tracks, l.num_counted, l.started_at, l.finished_at,
       l.status AS latest_status, l.error AS latest_error
FROM latest l
WHERE l.rn = 1
  AND NOT EXISTS (SELECT 1 FROM published p WHERE p.row = l.row AND p.sub_region = l.sub_region)
ORDER BY row, sub_region;
