-- Report query: the fruit report_transitions.sql matches between consecutive nights, for the report's
-- matching in numpy (pepperq/report/transitions.py gives the rows of report_transitions, faster: a
-- season's 28-night window is ~0.5 M fruit). The same fruit as there: counted tracks of ok sub-regions
-- with a known, usable position. s numbers the window's sub-regions in (row, date, sub_region) order, so
-- (s, track_id) orders fruit as report_transitions breaks ties. Unordered. TEMP table macro, see
-- report_sub_regions.sql. Parameters: p_start DATE, p_night DATE.
CREATE OR REPLACE TEMP MACRO report_transition_fruit(p_start, p_night) AS TABLE
SELECT s.s, tr.row, tr.date, tr.track_id, tr.position_m, tr.quality_name,
       (tr.first_cy_px + tr.last_cy_px) / 2 AS cy_px, tr.mean_height_px
FROM tracks tr
JOIN (SELECT date, row, sub_region, row_number() OVER (ORDER BY row, date, sub_region) AS s
      FROM runs
      WHERE status = 'ok' AND date BETWEEN p_start AND p_night) s USING (date, row, sub_region)
WHERE tr.counted AND isfinite(tr.position_m) AND abs(tr.position_m) <= 1e6
  AND tr.date BETWEEN p_start AND p_night;
