"""The long-lived retrieval server and its client (README "Serving"): above the runtime, beside the
sim; no Prefect, no Beam. A robot process imports `serve.client` and nothing heavier."""
