"""The catalog: immutable dataset versions of the lake, and DuckDB views over a version."""
