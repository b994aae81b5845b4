"""The local Prefect server rtcache starts on first use and reuses.

Prefect 3 without `PREFECT_API_URL` starts a temporary API server in every process and waits 20 s
for it; on a fresh `PREFECT_HOME` its first start migrates a SQLite database (25-35 s on 2 cores),
so a first command timed out, and every command paid a server start. Instead, the first pipeline
command starts one server for this `PREFECT_HOME` (waiting as long as a first migration takes) and
every later command connects to it: its runs, tasks and artifacts are in that server's UI.

- A user who sets `PREFECT_API_URL` (their own server, Prefect Cloud) gets exactly that, nothing
  is started.
- State lives under `PREFECT_HOME` (default ~/.prefect): `rtcache-server.json` (url, pids),
  `rtcache-server.log` (the server's output), `rtcache-server.lock` (one start at a time),
  `rtcache-server.inuse` (every command holds a shared lock on it while it runs).
- A small supervisor process owns the server (uvicorn over Prefect's own API app, the same command
  `prefect server start --background` runs). It stops the server after `$RTCACHE_SERVER_IDLE_S`
  (default 1800) without a command, never while one holds the in-use lock, and the server dies with
  its supervisor (PR_SET_PDEATHSIG): a killed rtcache never leaves a server of its own behind.
- `rtcache server status|start|stop`.

This module imports nothing of Prefect's: commands that run no flow stay light."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional

from lake.processes import die_with_parent, pid_alive, write_private
from schemas.errors import RTCacheError

STATE = "rtcache-server.json"
LOG = "rtcache-server.log"
LOCK = "rtcache-server.lock"
IN_USE = "rtcache-server.inuse"
IDLE_S = float(os.environ.get("RTCACHE_SERVER_IDLE_S", "1800"))
START_TIMEOUT_S = float(os.environ.get("RTCACHE_SERVER_START_TIMEOUT_S", "300"))
POLL_S = 2.0
# Server loop services a CLI run never needs (schedules, workers, automations are for a server you run
# yourself); off, the idle server costs ~0 CPU instead of ~5% of a core. Kept: the event persister
# and the task-run recorder, which put task runs and their states in the UI.
IDLE_SERVICES = (
    "scheduler",
    "late_runs",
    "foreman",
    "cancellation_cleanup",
    "pause_expirations",
    "repossessor",
    "cleanup_reconciler",
    "triggers",
    "event_logger",
)

_in_use_fd: Optional[int] = None  # this process's shared lock on IN_USE, held until it exits


@dataclass(frozen=True)
class ServerInfo:
    url: str  # the API URL (…/api)
    port: int
    supervisor_pid: int
    server_pid: int
    started: float
    prefect_home: str

    @property
    def ui(self) -> str:
        return self.url.removesuffix("/api")


def prefect_home() -> Path:
    return Path(os.environ.get("PREFECT_HOME") or Path.home() / ".prefect").expanduser()


def private_home(home: Optional[Path] = None) -> Path:
    """PREFECT_HOME as rtcache leaves it: the folder 0700 and every file rtcache or its server wrote
    there (state, logs, locks, Prefect's database) 0600: logs name commands and the database holds
    flow runs, neither is anyone else's to read."""
    home = home or prefect_home()
    home.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(home, 0o700)
    for path in home.iterdir():
        if path.is_file() and (path.name.startswith(("rtcache-", ".rtcache-", "prefect.db"))):
            os.chmod(path, 0o600)
    return home


def private_file(path: Path, mode: str = "ab"):
    """A file under PREFECT_HOME opened for appending, created 0600 (and made 0600 if it was older)."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    os.fchmod(fd, 0o600)
    return os.fdopen(fd, mode)


def healthy(url: str, timeout_s: float = 2.0) -> bool:
    try:
        with urllib.request.urlopen(url + "/health", timeout=timeout_s) as response:
            return response.status == 200
    except (OSError, ValueError):
        return False


def read_info(home: Optional[Path] = None) -> Optional[ServerInfo]:
    path = (home or prefect_home()) / STATE
    try:
        return ServerInfo(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None


def running(home: Optional[Path] = None) -> Optional[ServerInfo]:
    """The server of this PREFECT_HOME when it is up and answering."""
    info = read_info(home)
    if info and pid_alive(info.supervisor_pid) and healthy(info.url):
        return info
    return None


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _tail(path: Path, max_bytes: int = 400) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " ".join(text[-1:])[:max_bytes] if text else ""


def start(say: Callable[[str], None] = lambda _: None, timeout_s: float = START_TIMEOUT_S) -> ServerInfo:
    """Start (or find) the server of this PREFECT_HOME; one start at a time."""
    home = private_home()
    with open(os.open(home / LOCK, os.O_RDWR | os.O_CREAT, 0o600), "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        info = running(home)
        if info:
            return info
        first = not (home / "prefect.db").exists()
        say(
            "rtcache: starting a local Prefect server for "
            + str(home)
            + (" (its first start migrates a new database: about 30 s)" if first else "")
        )
        port = _free_port()
        log = private_file(home / LOG)
        proc = subprocess.Popen(
            [sys.executable, "-m", "flows.server", "--supervise", str(port)],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            start_new_session=True,
            cwd=str(Path(__file__).resolve().parents[1]),
            env={**os.environ, "PREFECT_HOME": str(home)},
            umask=0o077,  # the supervisor, the server and its database: 0600
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            info = read_info(home)
            if info and info.supervisor_pid == proc.pid and healthy(info.url):
                return info
            if proc.poll() is not None:
                raise RTCacheError(f"the local Prefect server exited at start ({home / LOG}: {_tail(home / LOG)})")
            time.sleep(0.25)
        proc.terminate()
        raise RTCacheError(
            f"the local Prefect server did not answer within {timeout_s:.0f} s "
            f"(RTCACHE_SERVER_START_TIMEOUT_S; its log: {home / LOG})"
        )


def _configured_api_url() -> Optional[str]:
    """The API URL Prefect would use already (the environment, or settings active in-process)."""
    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    if "prefect.settings" in sys.modules:
        from prefect.settings import get_current_settings

        return get_current_settings().api.url or None
    return None


def ensure_api(say: Callable[[str], None] = lambda _: None) -> str:
    """The Prefect API this process's flows report to: the one configured, else this PREFECT_HOME's
    local server (started if needed). Marks the server in use until the process exits."""
    global _in_use_fd
    url = _configured_api_url()
    if url:
        return url
    info = running() or start(say)
    os.environ["PREFECT_API_URL"] = info.url
    if "prefect.context" in sys.modules:  # Prefect read its settings at import: make it see the URL
        from prefect.context import refresh_global_settings_context

        refresh_global_settings_context()
    home = private_home()
    if _in_use_fd is None:
        _in_use_fd = os.open(home / IN_USE, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(_in_use_fd, fcntl.LOCK_SH)
    os.utime(home / IN_USE)
    return info.url


def stop(home: Optional[Path] = None, timeout_s: float = 20.0) -> Optional[ServerInfo]:
    """Stop the server of this PREFECT_HOME; returns what was stopped (None: nothing ran)."""
    home = home or prefect_home()
    info = read_info(home)
    if info is None or not pid_alive(info.supervisor_pid):
        (home / STATE).unlink(missing_ok=True)
        return None
    os.kill(info.supervisor_pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (pid_alive(info.supervisor_pid) or pid_alive(info.server_pid)):
        time.sleep(0.1)
    return info


def _start_in_progress(home: Path) -> bool:
    """A start holds the start lock until its server answers (or it gives up)."""
    if not (home / LOCK).exists():
        return False
    fd = os.open(home / LOCK, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def status(home: Optional[Path] = None) -> dict:
    home = home or prefect_home()
    info = read_info(home)
    running = bool(info and pid_alive(info.supervisor_pid) and healthy(info.url))
    out = {
        "running": running,
        "starting": not running and _start_in_progress(home),
        "prefect_home": str(home),
        "log": str(home / LOG),
        "idle_stop_s": IDLE_S,
        "api_url_from_environment": os.environ.get("PREFECT_API_URL"),
    }
    if info and running:
        used = (home / IN_USE).stat().st_mtime if (home / IN_USE).exists() else info.started
        out.update(asdict(info), ui=info.ui, uptime_s=round(time.time() - info.started, 1), idle_s=round(time.time() - used, 1))
    return out


# --- the supervisor (python -m flows.server --supervise PORT) ------------------------------------


def _die_with_parent() -> None:
    """In the server's process: receive SIGTERM when the supervisor dies (Linux PR_SET_PDEATHSIG)."""
    die_with_parent(signal.SIGTERM)


def _idle(home: Path, info: ServerInfo) -> bool:
    """No command has used the server for IDLE_S and none holds the in-use lock now."""
    path = home / IN_USE
    used = path.stat().st_mtime if path.exists() else info.started
    if time.time() - max(used, info.started) < IDLE_S:
        return False
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


def _server_command(port: int) -> list[str]:
    import importlib.util

    app_dir = Path(importlib.util.find_spec("prefect").origin).parent.parent
    return [
        sys.executable,
        "-m",
        "uvicorn",
        "--app-dir",
        str(app_dir),
        "--factory",
        "prefect.server.api.server:create_app",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--timeout-keep-alive",
        "5",
        "--log-level",
        "warning",
    ]


def _supervise(port: int) -> int:
    home = prefect_home()
    env = {
        **os.environ,
        "PREFECT__SERVER_FINAL": "1",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_SERVER_API_HOST": "127.0.0.1",
        "PREFECT_SERVER_API_PORT": str(port),
        **{f"PREFECT_SERVER_SERVICES_{name.upper()}_ENABLED": "false" for name in IDLE_SERVICES},
    }
    env.pop("PREFECT_API_URL", None)
    server = subprocess.Popen(_server_command(port), env=env, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
    info = ServerInfo(f"http://127.0.0.1:{port}/api", port, os.getpid(), server.pid, time.time(), str(home))
    stopping = False

    def on_term(signum, frame):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    write_private(home / STATE, json.dumps(asdict(info)))
    try:
        while not stopping and server.poll() is None and not _idle(home, info):
            time.sleep(POLL_S)
    finally:
        if server.poll() is None:
            server.terminate()
            try:
                server.wait(timeout=15)
            except subprocess.TimeoutExpired:
                server.kill()
        current = read_info(home)
        if current and current.supervisor_pid == os.getpid():
            (home / STATE).unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--supervise":
        sys.exit(_supervise(int(sys.argv[2])))
    sys.exit("usage: python -m flows.server --supervise PORT (rtcache starts it; see `rtcache server`)")
