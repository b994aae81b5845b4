"""A warm process that runs rtcache's pipeline commands, so a command pays no import of Prefect,
Beam, TensorFlow or torch (3, 1.5, 12 and 4 s on our 2-core machines; Prefect's alone is most of a
no-op ingest).

The runner imports them once, then serves each command as a forked child that takes the caller's
argv, environment, working directory and terminal (stdin, stdout and stderr passed over a Unix
socket with SCM_RIGHTS): output, progress bars and exit codes are exactly the in-process ones.
The `rtcache` process stays the command as the user sees it: Ctrl-C (or SIGTERM, SIGHUP) is
forwarded to the child, and a caller killed outright (kill -9) gets its child SIGKILLed, as if it
had run in-process; a child killed by a signal kills the caller with the same signal.

- Fork safety: the runner is single-threaded when it forks (one select loop, no thread); the
  preloaded libraries have only imported (no thread pool, device or event loop started).
- Freshness: the runner records a fingerprint of the Python executable and of the project's source
  files (path, size, mtime); a caller whose fingerprint differs, or finds no runner, runs the command
  in-process and starts a fresh runner in the background when it exits (not during: on 2 cores
  the preload would slow the command).
- State under PREFECT_HOME: `rtcache-runner.sock` (mode 0600), `rtcache-runner.json`,
  `rtcache-runner.log`. It exits after `$RTCACHE_SERVER_IDLE_S` without a command.
- `RTCACHE_RUNNER=off` runs every command in-process (the tests do, but for the runner's own);
  `RTCACHE_RUNNER_PRELOAD=light` preloads Prefect and the flows only (less memory: ~1.5 GB with
  everything, shared copy-on-write by the children).

This module imports nothing heavy: the caller's path through it costs milliseconds."""

from __future__ import annotations

import atexit
import hashlib
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

from lake.processes import die_with_parent, pid_alive, write_private

SOCKET = "rtcache-runner.sock"
STATE = "rtcache-runner.json"
STARTING = "rtcache-runner.starting"
LOG = "rtcache-runner.log"
CHILD = "RTCACHE_RUNNER_CHILD"  # set in a command the runner runs: it runs in-process, never nested
REPO = Path(__file__).resolve().parents[1]
PACKAGES = (
    "flows",
    "serve",
    "sim",
    "runtime",
    "warehouse",
    "transforms",
    "catalog",
    "lake",
    "schemas",
)  # the rooms (pyproject.toml)
LIGHT = (
    "prefect.main",
    "flows.cli",
    "flows.ingest",
    "flows.embed",
    "flows.index",
    "flows.publish",
    "flows.build_memory",
    "flows.append_episodes",
)
HEAVY = (
    "apache_beam",
    "apache_beam.ml.inference.base",
    "tensorflow_datasets",
    "tensorflow.core.example.example_pb2",
    "torch",
    "transformers",
    "scipy.spatial.transform",
    "pyarrow.parquet",
    "duckdb",
    "flows.evaluate",
)
FORWARDED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _home() -> Path:
    from flows.server import prefect_home

    return prefect_home()


def fingerprint() -> str:
    """The Python executable and every project source file (path, size, mtime): a runner serves only
    callers that would run the very same code."""
    digest = hashlib.sha1(sys.executable.encode())
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*")):
            if path.suffix in (".py", ".json") and "__pycache__" not in path.parts:
                stat = path.stat()
                digest.update(f"{path.relative_to(REPO)}|{stat.st_size}|{stat.st_mtime_ns}".encode())
    return digest.hexdigest()


def socket_path(home: Path) -> Path:
    """PREFECT_HOME/rtcache-runner.sock, or, where that path is over a Unix socket's limit (107
    bytes: a deep PREFECT_HOME), a socket named by a hash of the home in a 0700 folder of this
    user's under /tmp (refused if another user owns it)."""
    path = home / SOCKET
    if len(os.fsencode(str(path))) < 100:
        return path
    short = Path("/tmp") / f"rtcache-{os.getuid()}"
    short.mkdir(mode=0o700, exist_ok=True)
    if short.stat().st_uid != os.getuid() or short.is_symlink():
        raise OSError(f"{short} belongs to another user: no warm runner for {home}")
    os.chmod(short, 0o700)
    return short / f"{hashlib.sha1(str(home.resolve()).encode()).hexdigest()[:16]}.sock"


def read_runner_state(home: Optional[Path] = None) -> Optional[dict]:
    """The runner's state file; one left by a runner that died (kill -9) is removed, with its socket."""
    home = home or _home()
    try:
        state = json.loads((home / STATE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(state, dict) or not isinstance(state.get("pid"), int) or not pid_alive(state["pid"]):
        (home / STATE).unlink(missing_ok=True)
        socket_path(home).unlink(missing_ok=True)
        return None
    return state


def enabled() -> bool:
    return os.environ.get("RTCACHE_RUNNER", "on").lower() not in ("off", "0", "false", "no") and not os.environ.get(CHILD)


# --- the caller ----------------------------------------------------------------------------------

_spawn_registered = False


def _starting_pid(home: Path) -> Optional[int]:
    try:
        pid = int((home / STARTING).read_text())
    except (OSError, ValueError):
        return None
    return pid if pid_alive(pid) else None


def _spawn() -> None:
    home = _home()
    state = read_runner_state(home)
    if (state and pid_alive(state["pid"]) and state.get("fingerprint") == fingerprint()) or _starting_pid(home):
        return
    if state and pid_alive(state["pid"]):  # a stale runner (the code changed): replace it
        os.kill(state["pid"], signal.SIGTERM)
    from flows.server import private_file, private_home

    private_home(home)
    log = private_file(home / LOG)
    env = {k: v for k, v in os.environ.items() if k not in (CHILD, "PREFECT_API_URL")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "flows.runner_process"],
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=log,
        start_new_session=True,
        cwd=str(REPO),
        env={**env, "PREFECT_HOME": str(home)},
    )
    write_private(home / STARTING, str(proc.pid))


def _start_later() -> None:
    """At this process's exit, start a runner in the background (unless one is fresh or starting)."""
    global _spawn_registered
    if not _spawn_registered:
        _spawn_registered = True
        atexit.register(_spawn)


def run(argv: list[str]) -> Optional[int]:
    """Run `rtcache ARGV` in the warm runner: its exit code, or None when there is no fresh runner
    (the caller then runs in-process; a runner is started for next time)."""
    if not enabled():
        return None
    home = _home()
    state = read_runner_state(home)
    if not state or not pid_alive(state["pid"]) or state.get("fingerprint") != fingerprint():
        _start_later()
        return None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(2.0)
        sock.connect(str(socket_path(home)))
        sock.settimeout(None)
        header = json.dumps({"argv": argv, "env": dict(os.environ), "cwd": os.getcwd(), "fingerprint": state["fingerprint"]})
        socket.send_fds(sock, [header.encode() + b"\n"], [0, 1, 2])
    except OSError:
        sock.close()
        _start_later()
        return None
    return _wait(sock)


def _wait(sock: socket.socket) -> int:
    """Forward signals to the child until it reports how it ended; then end the same way."""

    def forward(signum, frame):
        try:
            sock.sendall(json.dumps({"signal": signum}).encode() + b"\n")
        except OSError:
            pass

    previous = {signum: signal.signal(signum, forward) for signum in FORWARDED}
    buf = b""
    try:
        while b"\n" not in buf:
            try:
                chunk = sock.recv(4096)
            except InterruptedError:
                continue
            if not chunk:
                print(
                    "rtcache: the warm runner went away while running the command, and the command died with it "
                    "(a commit it had not finished never lands; `rtcache versions` shows the current version)",
                    file=sys.stderr,
                )
                return 3
            buf += chunk
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        sock.close()
    end = json.loads(buf.split(b"\n", 1)[0])
    if "signal" in end:
        signal.signal(end["signal"], signal.SIG_DFL)
        os.kill(os.getpid(), end["signal"])
    return int(end.get("exit", 3))


# --- the runner ----------------------------------------------------------------------------------


class Runner:
    """One select loop: accept a command, fork its child, forward signals, report how it ended."""

    def __init__(self, home: Path, command):
        self.home = home
        self.command = command  # argv -> exit code: flows/cli.py main, given by flows/runner_process.py
        self.sel = selectors.DefaultSelector()
        self.children: dict[int, socket.socket] = {}
        self.by_sock: dict[socket.socket, int] = {}
        self.last_active = time.time()
        self.idle_s = float(os.environ.get("RTCACHE_SERVER_IDLE_S", "1800"))
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_w, False)
        signal.set_wakeup_fd(self.wake_w)
        signal.signal(signal.SIGCHLD, lambda *_: None)
        self.stopping = False
        signal.signal(signal.SIGTERM, self._stop)
        signal.signal(signal.SIGINT, self._stop)

    def _stop(self, *_):
        self.stopping = True

    def serve(self, listener: socket.socket) -> None:
        self.listener = listener
        self.sel.register(listener, selectors.EVENT_READ, "accept")
        self.sel.register(self.wake_r, selectors.EVENT_READ, "wake")
        while not (self.stopping and not self.children):
            for key, _ in self.sel.select(timeout=5.0):
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    os.read(self.wake_r, 512)
                else:
                    self._from_caller(key.fileobj)
            self._reap()
            if not self.children and time.time() - self.last_active > self.idle_s:
                self.stopping = True

    def _accept(self) -> None:
        conn, _ = self.listener.accept()
        try:
            msg, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
            while not msg.endswith(b"\n"):
                more = conn.recv(1 << 20)
                if not more:
                    break
                msg += more
            request = json.loads(msg)
        except (OSError, ValueError):
            conn.close()
            return
        self.last_active = time.time()
        runner_pid = os.getpid()
        pid = os.fork()
        if pid == 0:
            self._child(request, fds, conn, runner_pid)  # never returns
        for fd in fds:
            os.close(fd)
        from warehouse.secrets import redact_argv

        print(f"rtcache runner: pid {pid} runs {' '.join(redact_argv(request['argv']))}", file=sys.stderr, flush=True)
        self.children[pid] = conn
        self.by_sock[conn] = pid
        self.sel.register(conn, selectors.EVENT_READ, "caller")

    def _child(self, request: dict, fds: list[int], conn: socket.socket, runner_pid: int) -> None:
        code = 3
        die_with_parent(signal.SIGKILL)  # a command never outlives its runner (its caller was told it died)
        if os.getppid() != runner_pid:  # the runner died before the line above
            os._exit(3)
        try:
            self.listener.close()
            for other in list(self.by_sock):
                other.close()
            conn.close()
            signal.set_wakeup_fd(-1)
            for signum in (signal.SIGCHLD, signal.SIGTERM, signal.SIGHUP):
                signal.signal(signum, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.default_int_handler)
            for target, fd in zip((0, 1, 2), fds):
                os.dup2(fd, target)
                os.close(fd)
            os.chdir(request["cwd"])
            os.environ.clear()
            os.environ.update(request["env"])
            os.environ[CHILD] = "1"
            sys.argv = ["rtcache", *request["argv"]]
            _reopen_std_streams()
            if "prefect.context" in sys.modules:
                from prefect.context import refresh_global_settings_context

                refresh_global_settings_context()
            code = self.command(request["argv"])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:  # the command's own errors are handled by main; this is a last resort
            import traceback

            traceback.print_exc()
        finally:
            try:
                atexit._run_exitfuncs()
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code if isinstance(code, int) else 3)

    def _from_caller(self, conn: socket.socket) -> None:
        pid = self.by_sock.get(conn)
        try:
            data = conn.recv(4096)
        except OSError:
            data = b""
        if pid is None:
            return
        if not data:  # the caller is gone (killed): so is its command
            self._send_signal(pid, signal.SIGKILL)
            self.sel.unregister(conn)
            return
        for line in data.splitlines():
            try:
                self._send_signal(pid, int(json.loads(line)["signal"]))
            except (ValueError, KeyError, TypeError):
                pass

    @staticmethod
    def _send_signal(pid: int, sig: int) -> None:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass

    def _reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            conn = self.children.pop(pid, None)
            if conn is None:
                continue
            self.by_sock.pop(conn, None)
            end = {"signal": os.WTERMSIG(status)} if os.WIFSIGNALED(status) else {"exit": os.WEXITSTATUS(status)}
            try:
                conn.sendall(json.dumps(end).encode() + b"\n")
            except OSError:
                pass
            try:
                self.sel.unregister(conn)
            except (KeyError, ValueError):
                pass
            conn.close()
            self.last_active = time.time()


def _reopen_std_streams() -> None:
    """sys.std* of the caller's terminal (buffering and isatty decided anew, as at a start)."""
    import io

    for fd, name, mode in ((0, "stdin", "r"), (1, "stdout", "w"), (2, "stderr", "w")):
        raw = io.FileIO(fd, mode, closefd=False)
        tty = os.isatty(fd)
        stream = io.TextIOWrapper(
            io.BufferedReader(raw) if mode == "r" else io.BufferedWriter(raw),
            encoding="utf-8",
            errors="backslashreplace" if fd == 2 else "strict",
            line_buffering=tty or fd == 2,
        )
        setattr(sys, name, stream)
        setattr(sys, f"__{name}__", stream)


def stop(home: Optional[Path] = None, timeout_s: float = 20.0) -> bool:
    """Stop the runner (and one still preloading); True when one was running."""
    home = home or _home()
    state = read_runner_state(home)
    pids = [p for p in ((state or {}).get("pid"), _starting_pid(home)) if p and pid_alive(p)]
    for pid in pids:
        os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(pid_alive(p) for p in pids):
        time.sleep(0.1)
    (home / STARTING).unlink(missing_ok=True)
    return bool(pids)


def status(home: Optional[Path] = None) -> dict:
    home = home or _home()
    state = read_runner_state(home)
    running = bool(state and pid_alive(state["pid"]))
    out = {"enabled": enabled(), "running": running, "log": str(home / LOG)}
    if running:
        out.update(
            pid=state["pid"],
            fresh=state.get("fingerprint") == fingerprint(),
            preload=state.get("preload"),
            uptime_s=round(time.time() - state["started"], 1),
        )
    return out


def main(command) -> int:
    """Preload, listen, serve commands with `command(argv) -> exit code` until idle or stopped."""
    home = _home()
    # no umask of its own: the commands it forks write the user's lake, with the user's umask; its
    # own files are written 0600 one by one (write_private, the socket's bind below)
    from flows.server import private_home

    private_home(home)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    mode = os.environ.get("RTCACHE_RUNNER_PRELOAD", "all")
    import importlib

    for name in LIGHT + (HEAVY if mode != "light" else ()):
        try:
            importlib.import_module(name)
        except Exception as exc:  # a module that cannot preload is imported by the child instead
            print(f"rtcache runner: not preloaded: {name}: {exc}", file=sys.stderr)
    path = socket_path(home)
    path.unlink(missing_ok=True)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)
    try:
        listener.bind(str(path))
    finally:
        os.umask(old)
    listener.listen(16)
    state = {"pid": os.getpid(), "fingerprint": fingerprint(), "python": sys.executable, "started": time.time(), "preload": mode}
    write_private(home / STATE, json.dumps(state))
    (home / STARTING).unlink(missing_ok=True)
    try:
        Runner(home, command).serve(listener)
    finally:
        current = read_runner_state(home)
        if current and current.get("pid") == os.getpid():
            (home / STATE).unlink(missing_ok=True)
            path.unlink(missing_ok=True)
    return 0
