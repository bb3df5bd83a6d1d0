-- Report query: which tracker settings (source, the records' JSON) and which models (name, version = sha256[:12] of the file)
-- made one night's published counts (usually one of each; a sub-region whose re-run failed keeps counts made
-- earlier), from the counted_by view (03_models.sql). TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_night DATE.
CREATE OR REPLACE TEMP MACRO report_tracker(p_night) AS TABLE
SELECT settings_source AS source, count(*)::INTEGER AS sub_regions,
       list_sort(list_distinct(list(tracker_params))) AS settings,
       list_sort(list_distinct(list(model_name || ' ' || model_version))) AS models
FROM counted_by
WHERE date = p_night
GROUP BY settings_source
ORDER BY sub_regions DESC, source;
