"""Prefect flows: orchestration only. Each flow wires transforms, catalog and warehouse steps as
tasks; the `rtcache` CLI calls these same flows, and flows/evaluation/ drives the simulated
evaluation through them. The only room that creates flows or tasks."""
