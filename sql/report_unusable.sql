-- Report query: values of one night that the report cannot use, per sub-region and field, so the report
-- can say which numbers were left out instead of failing on them. A fruit's position_m comes from the
-- manifest's row_offset_m and length_m; NaN, Infinity or a value beyond 1e6 m (a corrupt manifest, or
-- one written before manifests were validated) is unusable: report_positions.sql and
-- report_transitions.sql leave it out. TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_night DATE.
CREATE OR REPLACE TEMP MACRO report_unusable(p_night) AS TABLE
SELECT t.row, t.sub_region, 'position_m' AS field, count(*)::BIGINT AS n_values,
       any_value(t.position_m)::VARCHAR AS example
FROM tracks t
JOIN runs r USING (date, row, sub_region)
WHERE t.date = p_night
  AND r.status = 'ok'
  AND t.counted
  AND t.position_m IS NOT NULL
  AND NOT (isfinite(t.position_m) AND abs(t.position_m) <= 1e6)
GROUP BY t.row, t.sub_region
ORDER BY t.row, t.sub_region;
