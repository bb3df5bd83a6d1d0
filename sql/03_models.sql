-- Which model and which tracker settings counted each published sub-region (run on top of 01_tables.sql).

-- The hash of a run's tracker settings: sha256 of its tracker_params JSON without the settings_source prose, so
-- the same values hash alike whatever their source says. pepperq.store.models_registry.settings_sha256 uses this
-- macro too (the models table's tracker_sha256), so a run and the model's tuned settings compare by hash.
CREATE OR REPLACE MACRO settings_sha256(p) AS
    sha256(json_merge_patch(p::JSON, '{"settings_source": null}')::VARCHAR);

-- One line per published sub-region: the model (name, version = sha256[:12] of its file) and the tracker
-- settings (hash, source, JSON) that made its counts.
CREATE OR REPLACE VIEW counted_by AS
SELECT date, row, sub_region, run_id, night_run_id, model_name, model_version,
       settings_sha256(tracker_params) AS settings_sha256,
       coalesce(tracker_params ->> '$.settings_source', 'not recorded') AS settings_source,
       tracker_params
FROM runs;
