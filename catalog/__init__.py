"""The catalog: immutable dataset versions of the lake (manifests, drafts, commits), their typed
artifacts, the key invariants every commit checks, DuckDB views over a version, and gc. Above the
lake's file layer (lake/), below everything that reads or writes a version."""
