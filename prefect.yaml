# The nightly deployment on a work pool, for `prefect deploy` (Prefect 3). Walk-through: flows/README.md,
# "A schedule that fires". Run every command from this folder (the checkout):
#
#   prefect server start                                         # or its systemd service (flows/README.md)
#   prefect config set PREFECT_API_URL=http://127.0.0.1:4200/api  # persistent (profile), until `prefect config unset`
#   prefect work-pool create pepperq --type process
#   prefect deploy --all                                         # registers pepperq-nightly with the values below
#   prefect worker start --pool pepperq                          # runs each scheduled night (keep it running)
#
# `python -m flows.deploy --work-pool pepperq --captures ... --store ... --farm-config ...` registers the same
# deployment from flags and takes the timezone from the farm config itself; this file cannot read the farm
# config, so keep `timezone` below equal to your farm config's `timezone` (tests check configs/farm.toml's).
# Every run picks "last night" in the farm config's timezone whatever the schedule's.
name: pepperq
prefect-version: 3.9.8

build: null
push: null
# No pull step: `prefect deploy` records this folder as the worker's working directory (set_working_directory),
# so the worker must run on this machine (or one with the checkout at the same path).

deployments:
  - name: pepperq-nightly
    description: "Process last night's captures: detect, track, count, store, report."
    entrypoint: flows/nightly.py:nightly
    tags: [pepperq, nightly]
    work_pool:
      name: pepperq
    schedules:
      - cron: "0 6 * * *"              # 06:00 every day, farm time: after the robot's night capture
        timezone: "Australia/Brisbane" # = configs/farm.toml's timezone
    # Every flow parameter, set at deploy time (the fields of flows/parameters.py's NightParameters; null = its
    # default). `date` is left out: each run processes last night. Relative paths are relative to this folder.
    parameters:
      params:
        captures: /data/captures        # <captures>/<date>/<row>/<sub_region>/manifest.json
        store: /data/store              # track store folder
        farm_config: configs/farm.toml  # [tracker], [capture], timezone, [labour]
        reports_dir: null               # null = <store>/reports; a night's reports go to <reports_dir>/<date>/
        model: null                     # null = the shipped model; "oracle"; or a .safetensors file
        detector_backend: torch         # torch | onnxruntime (the backbone in ONNX Runtime: ~1.4x faster on a core)
        rows: null                      # null = every row
        tracker: null                   # TrackerConfig values, overriding the farm config's [tracker]
        tracker_settings: auto          # auto | paper
        tracker_name: paper
        lock_wait_s: 0.0
        batch_size: 8
        max_parallel: 2
        dask_address: null
        dask_workers: null
