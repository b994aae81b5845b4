"""The stores a version is published to: Qdrant (vectors) and MongoDB (step records), each a small
target object, with publish, verify, retry and credential handling. Above the catalog: it reads
versions, never writes them. Never Prefect (Secret blocks are resolved in flows/secrets.py)."""
