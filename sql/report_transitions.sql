-- Report query: quality changes seen between consecutive nights of each row, within the window.
-- Fruit on two consecutive nights of a row are taken to be the same fruit when they are mutual nearest
-- neighbours, at most p_tolerance_m apart along the row and at most one fruit height apart vertically in
-- the picture. Only counted tracks with a known, usable position take part (finite and within 1e6 m, as
-- in report_positions.sql). TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_start DATE, p_night DATE, p_tolerance_m DOUBLE (metres, > 0).
CREATE OR REPLACE TEMP MACRO report_transitions(p_start, p_night, p_tolerance_m) AS TABLE
WITH t AS MATERIALIZED (
    SELECT date, row, sub_region, track_id, position_m, quality_name,
           (first_cy_px + last_cy_px) / 2 AS cy_px, mean_height_px
    FROM tracks
    JOIN runs USING (date, row, sub_region)
    WHERE counted AND isfinite(position_m) AND abs(position_m) <= 1e6 AND status = 'ok'
      AND date BETWEEN p_start AND p_night
), nights AS (
    SELECT row, date, lag(date) OVER (PARTITION BY row ORDER BY date) AS prev_date
    FROM (SELECT DISTINCT row, date FROM t)
), a_side AS (
    -- Earlier night's fruit, each put in its own and both neighbouring tolerance-wide buckets along the
    -- row, so candidates are found by an equality join instead of comparing every pair.
    SELECT t.*, n.date AS next_date, TRY_CAST(floor(t.position_m / p_tolerance_m) AS BIGINT) + k AS bucket
    FROM t JOIN nights n ON n.row = t.row AND n.prev_date = t.date, (SELECT unnest([-1, 0, 1]) AS k)
), b_side AS (
    SELECT t.*, n.prev_date, TRY_CAST(floor(t.position_m / p_tolerance_m) AS BIGINT) AS bucket
    FROM t JOIN nights n ON n.row = t.row AND n.date = t.date
    WHERE n.prev_date IS NOT NULL
), candidates AS (
    SELECT b.row, b.prev_date, b.date,
           a.sub_region AS a_sr, a.track_id AS a_id, b.sub_region AS b_sr, b.track_id AS b_id,
           a.quality_name AS from_quality, b.quality_name AS to_quality,
           abs(a.position_m - b.position_m) / p_tolerance_m
             + abs(a.cy_px - b.cy_px) / greatest(a.mean_height_px, b.mean_height_px, 1) AS cost
    FROM b_side b
    JOIN a_side a ON a.row = b.row AND a.date = b.prev_date AND a.next_date = b.date AND a.bucket = b.bucket
    WHERE abs(a.position_m - b.position_m) <= p_tolerance_m
      AND abs(a.cy_px - b.cy_px) <= greatest(a.mean_height_px, b.mean_height_px, 1)
), ranked AS (
    SELECT *,
           row_number() OVER (PARTITION BY row, date, a_sr, a_id ORDER BY cost, b_sr, b_id) AS rank_a,
           row_number() OVER (PARTITION BY row, date, b_sr, b_id ORDER BY cost, a_sr, a_id) AS rank_b
    FROM candidates
)
SELECT row, prev_date, date, from_quality, to_quality, count(*)::BIGINT AS fruit
FROM ranked
WHERE rank_a = 1 AND rank_b = 1
GROUP BY ALL
ORDER BY row, date, from_quality, to_quality;
