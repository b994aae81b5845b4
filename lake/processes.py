"""Whether a process id is alive: how state left behind by a process (a staging folder named by its
pid, the local Prefect server's and the warm runner's state files) tells a live owner from a dead one."""

from __future__ import annotations

import os


def pid_alive(pid: int) -> bool:
    """True when a process with this id exists (one of another user's counts: it cannot be signalled)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
