"""Errors that reach the user as one line (the CLI prints them without a trace)."""


class RTCacheError(Exception):
    """A problem the user can fix: bad input, a missing file, a wrong option."""


class SourceError(RTCacheError):
    """A whole source cannot be used; nothing is committed. The message names the path."""

    def __init__(self, path: str, cause: str):
        super().__init__(f"{path}: {cause}")
        self.path = path
        self.cause = cause


class EpisodeError(Exception):
    """A single episode cannot be unified; it goes to quarantine with this reason."""


def check_choice(kind: str, value: str, allowed: tuple[str, ...]) -> str:
    """`value` when it is one of `allowed`; else the one-line error naming the choices."""
    if value not in allowed:
        raise RTCacheError(f"unknown {kind} {value!r} (choose from: {', '.join(allowed)})")
    return value
