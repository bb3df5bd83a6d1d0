-- Report query: where tonight's counted fruit are along each row (tracks with a known position).
-- A position that is not finite or beyond 1e6 m (a corrupt manifest's row_offset_m / length_m) is
-- unknown: left out here and named by report_unusable.sql. TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_night DATE.
CREATE OR REPLACE TEMP MACRO report_positions(p_night) AS TABLE
SELECT t.row, t.sub_region, t.track_id, t.position_m, t.quality, t.quality_name,
       (t.first_cy_px + t.last_cy_px) / 2 AS cy_px
FROM tracks t
JOIN runs r USING (date, row, sub_region)
WHERE t.date = p_night
  AND r.status = 'ok'
  AND t.counted
  AND isfinite(t.position_m) AND abs(t.position_m) <= 1e6
ORDER BY t.row, t.position_m, t.sub_region, t.track_id;
