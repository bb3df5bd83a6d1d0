-- Which model and which tracker settings counted each published sub-region (run on top of 01_tables.sql).
-- The settings' id is pepperq.config.settings_hash_of_record(tracker_params) (computed in Python: the report and
-- evaluate-counts show it; the models table's tracker_settings_id is the same id of a model's tuned settings).
CREATE OR REPLACE VIEW counted_by AS
SELECT date, row, sub_region, run_id, night_run_id, model_name, model_version,
       coalesce(tracker_params ->> '$.settings_source', 'not recorded') AS settings_source,
       tracker_params
FROM runs;
