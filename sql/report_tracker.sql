-- Report query: where the tracker settings of one night's published counts came from (usually one source;
-- a sub-region whose re-run failed keeps counts made with earlier settings), from the tracker_settings view.
-- TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_night DATE.
CREATE OR REPLACE TEMP MACRO report_tracker(p_night) AS TABLE
SELECT source, sum(sub_regions)::INTEGER AS sub_regions
FROM tracker_settings
WHERE date = p_night
GROUP BY source
ORDER BY sub_regions DESC, source;
