-- Report query: fruit counted per sub-region per quality on each night of the trend window (published,
-- ok runs). TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_start DATE, p_night DATE (inclusive window; p_night is the report night).
CREATE OR REPLACE TEMP MACRO report_counts(p_start, p_night) AS TABLE
SELECT c.date, c.row, c.sub_region, c.quality, c.quality_name, c.count
FROM counts c
JOIN runs r USING (date, row, sub_region)
WHERE c.date BETWEEN p_start AND p_night
  AND r.status = 'ok'
ORDER BY c.date, c.row, c.sub_region, c.quality;
