# Prefect deployments of RT-Cache's flows. Offline:
#   prefect server start &                       # local API + UI at http://127.0.0.1:4200
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create rtcache-process --type process
#   RTCACHE_REPO=$PWD prefect deploy --all       # from the repo root
#   prefect worker start --pool rtcache-process
name: rtcache
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $RTCACHE_REPO }}"

deployments:
  - name: build-memory-weekly
    description: Rebuild the memory from its sources (ingest, embed, index, publish); a no-op when nothing changed.
    entrypoint: flows/build_memory.py:build_memory_flow
    work_pool:
      name: rtcache-process
    schedules:
      - cron: "0 3 * * 0"      # Sundays 03:00
        timezone: UTC
    parameters:
      sources: []              # tfds builder directories, e.g. ["/data/oxe/bridge/0.1.0"]
      specs: []
      root: ".rtcache"
      encoder: dinov2-siglip
      model_dir: null          # else $RTCACHE_MODEL_DIR on the worker
      sample_size: 5000
      sampling: random
      seed: 0
      qdrant_url: null         # null: embedded Qdrant under ROOT
      mongo_uri: null
  - name: append-episodes
    description: Append a lab's new episodes (a tfds RLDS directory) to the memory; run on demand.
    entrypoint: flows/append_episodes.py:append_episodes_flow
    work_pool:
      name: rtcache-process
    parameters:
      source: ""               # required: the new episodes' builder directory
      specs: []
      root: ".rtcache"
      model_dir: null
      qdrant_url: null
      mongo_uri: null
  - name: ingest
    description: Ingest RLDS builder directories into a new lake version (a no-op when nothing changed).
    entrypoint: flows/ingest.py:ingest_flow
    work_pool:
      name: rtcache-process
    parameters:
      sources: []
      specs: []
      root: ".rtcache"
  - name: evaluate-sim
    description: RT-Cache vs VINN on the simulated Panda (few-shot protocol); builds the memory it needs on an empty root.
    entrypoint: flows/evaluate.py:evaluate_flow
    work_pool:
      name: rtcache-process
    parameters:
      root: ".rtcache-sim"
      out: "eval-report"
      protocol: few-shot
      trials: 3
      seed: 0
      encoder: dinov2-siglip
