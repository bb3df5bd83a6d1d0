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

-- Capture folders refused at planning (a row or sub-region name that is not allowed, a sub-region linked outside
-- the captures): such a name is never a store key, so each planning of a night records them in one attempt under
-- the key row 'refused-folders', sub_region 'planning' (pepperq.pipeline.REFUSED_KEY), the folders listed in its
-- skipped_frames as [{"path", "reason"}]. The night's latest planning record counts: a folder renamed or removed
-- and the night re-run is no longer listed. `folder` is the path inside the night folder, as data.
CREATE OR REPLACE VIEW refused_folders AS
WITH latest AS (
    SELECT * FROM attempts
    WHERE row = 'refused-folders' AND sub_region = 'planning'
    QUALIFY row_number() OVER (PARTITION BY date ORDER BY finished_at DESC, run_id DESC) = 1
)
SELECT date, f.path AS folder, f.reason, run_id, night_run_id, finished_at AS refused_at
FROM latest, unnest(from_json(skipped_frames, '[{"path": "VARCHAR", "reason": "VARCHAR"}]')) AS t(f)
WHERE status = 'failed';

-- Each nightly flow run: how many sub-regions it processed, how many failed (after retries), how many capture
-- folders it refused, its status (partial when a sub-region failed or a folder was refused).
CREATE OR REPLACE VIEW night_runs AS
WITH last AS (
    SELECT night_run_id, date, row, sub_region,
           arg_max(status, finished_at) AS status,
           min(started_at) AS started_at, max(finished_at) AS finished_at
    FROM attempts
    WHERE night_run_id IS NOT NULL AND NOT (row = 'refused-folders' AND sub_region = 'planning')
    GROUP BY night_run_id, date, row, sub_region
), runs_of_night AS (
    SELECT night_run_id, min(date) AS date,
           count(*)::INTEGER AS sub_regions,
           count(*) FILTER (WHERE status = 'ok')::INTEGER AS ok,
           count(*) FILTER (WHERE status = 'failed')::INTEGER AS failed,
           min(started_at) AS started_at, max(finished_at) AS finished_at
    FROM last
    GROUP BY night_run_id
), refused AS (
    SELECT night_run_id, min(date) AS date,
           max(CASE WHEN status = 'failed' THEN json_array_length(skipped_frames) ELSE 0 END)::INTEGER AS n,
           min(started_at) AS started_at, max(finished_at) AS finished_at
    FROM attempts
    WHERE night_run_id IS NOT NULL AND row = 'refused-folders' AND sub_region = 'planning'
    GROUP BY night_run_id
)
SELECT night_run_id, coalesce(r.date, f.date) AS date,
       coalesce(r.sub_regions, 0) AS sub_regions, coalesce(r.ok, 0) AS ok, coalesce(r.failed, 0) AS failed,
       coalesce(f.n, 0) AS refused_folders,
       CASE WHEN coalesce(r.failed, 0) = 0 AND coalesce(f.n, 0) = 0 THEN 'complete'
            WHEN coalesce(r.ok, 0) = 0 THEN 'failed'
            ELSE 'partial' END AS status,
       least(r.started_at, f.started_at) AS started_at, greatest(r.finished_at, f.finished_at) AS finished_at
FROM runs_of_night r
FULL OUTER JOIN refused f USING (night_run_id)
WHERE coalesce(r.sub_regions, 0) > 0 OR coalesce(f.n, 0) > 0;

-- Slices whose latest attempt failed (the published data, if any, is from an earlier run), then the capture
-- folders refused at planning (row and sub_region NULL where the name is not allowed; `folder` names them).
CREATE OR REPLACE VIEW failures AS
SELECT date, row, sub_region, run_id, night_run_id, error_type, error, finished_at, row || '/' || sub_region AS folder
FROM (SELECT *, row_number() OVER (PARTITION BY date, row, sub_region ORDER BY finished_at DESC, run_id DESC) AS rn
      FROM attempts
      WHERE NOT (row = 'refused-folders' AND sub_region = 'planning'))
WHERE rn = 1 AND status = 'failed'
UNION ALL
SELECT date, CASE WHEN contains(folder, '/') THEN split_part(folder, '/', 1) END AS row, NULL AS sub_region,
       run_id, night_run_id, 'RefusedFolder' AS error_type,
       'capture folder ' || folder || ' refused at planning, not counted: ' || reason AS error,
       refused_at AS finished_at, folder
FROM refused_folders;

-- The tracker settings each night's published counts were made with, and where they came from (a model's
-- tuned settings, a farm config, the paper's defaults): tracker_params is their JSON, source its settings_source.
CREATE OR REPLACE VIEW tracker_settings AS
SELECT date, coalesce(tracker_params ->> '$.settings_source', 'not recorded') AS source, tracker_params,
       count(*)::INTEGER AS sub_regions
FROM runs
GROUP BY ALL;
