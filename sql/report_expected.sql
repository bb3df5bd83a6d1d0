-- Report query: the sub-regions seen (processed or attempted) on nights before the report night within
-- the window, with the last night each was seen. One seen before but absent tonight is reported missing.
-- TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_start DATE, p_night DATE.
CREATE OR REPLACE TEMP MACRO report_expected(p_start, p_night) AS TABLE
SELECT row, sub_region, max(date) AS last_seen
FROM (SELECT row, sub_region, date FROM attempts WHERE date >= p_start AND date < p_night
        AND NOT (row = 'refused-folders' AND sub_region = 'planning')  -- refused folders: report_refused.sql
      UNION ALL
      SELECT row, sub_region, date FROM runs WHERE date >= p_start AND date < p_night)
GROUP BY row, sub_region
ORDER BY row, sub_region;
