"""SQL text built from values we hold (lake paths), quoted so that no value can end its literal."""


def sql_string_list(values: list[str]) -> str:
    """A DuckDB list literal of strings: ['a', 'b''s']."""
    return "[" + ", ".join("'" + v.replace("'", "''") + "'" for v in values) + "]"
