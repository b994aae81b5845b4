"""Storage: the Parquet lake's files, and (later) Qdrant and MongoDB."""
