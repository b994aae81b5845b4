"""Prefect flows: orchestration only. Each flow wires transforms, catalog and warehouse steps as
tasks; the `rtcache` CLI calls these same flows."""
