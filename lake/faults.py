"""Named kill points for crash tests: with RTCACHE_KILL_AT=<name> the process dies there (SIGKILL,
no cleanup), as a power cut would; RTCACHE_KILL_SIGNAL=INT (or TERM, ...) sends that signal instead,
as a user's Ctrl-C would. Unset, a kill point costs one environment lookup."""

from __future__ import annotations

import os
import signal


def kill_point(name: str) -> None:
    if os.environ.get("RTCACHE_KILL_AT") == name:
        os.kill(os.getpid(), getattr(signal, "SIG" + os.environ.get("RTCACHE_KILL_SIGNAL", "KILL").upper()))
