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
  - name: ingest
    description: Ingest RLDS builder directories into a new lake version (a no-op when nothing changed).
    entrypoint: flows/ingest.py:ingest_flow
    work_pool:
      name: rtcache-process
    parameters:
      sources: []
      specs: []
      root: ".rtcache"
