"""Whether a process id is alive: how state left behind by a process (a staging folder named by its
pid, the local Prefect server's and the warm runner's state files) tells a live owner from a dead one;
and how such state files are written: private (0600) and atomically."""

from __future__ import annotations

import os
import signal


def pid_alive(pid: int) -> bool:
    """True when a process with this id exists (one of another user's counts: it cannot be signalled)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def write_private(path, text: str) -> None:
    """Write a state file readable by its owner only (0600), replacing any older one atomically."""
    tmp = f"{path}.tmp{os.getpid()}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(text)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """In a child process: get `sig` when the parent dies (Linux PR_SET_PDEATHSIG; elsewhere a no-op)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, sig)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
