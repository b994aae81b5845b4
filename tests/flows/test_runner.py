"""The warm runner (flows/runner.py) as a user meets it: `rtcache` processes in a Prefect home of
their own, the first command run in-process and leaving a runner behind, the next ones served by it
with the same output and exit code; Ctrl-C and kill -9 of the caller reach the command; a code
change makes the runner stale and it is not used."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def env(tmp_path, prefect_harness):
    home = tmp_path / "prefect"
    e = {
        **os.environ,
        "RTCACHE_RUNNER": "on",
        "RTCACHE_RUNNER_PRELOAD": "light",
        "PREFECT_HOME": str(home),
        "PREFECT_API_URL": prefect_harness,
        "HOME": str(tmp_path / "home"),
        "PYTHONPATH": str(REPO),
    }
    (tmp_path / "home").mkdir()
    yield e
    subprocess.run([sys.executable, "-m", "flows.cli", "server", "stop"], env=e, cwd=REPO, capture_output=True, timeout=60)


def rtcache(env, *args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "flows.cli", *args], env=env, cwd=REPO, capture_output=True, text=True, timeout=300, **kw
    )


def served(env) -> list[tuple[int, str]]:
    log = Path(env["PREFECT_HOME"]) / "rtcache-runner.log"
    text = log.read_text() if log.exists() else ""
    return [(int(m[0]), m[1]) for m in re.findall(r"rtcache runner: pid (\d+) runs (.*)", text)]


def wait_for_runner(env, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = json.loads(rtcache(env, "server", "status", "--json").stdout)["runner"]
        if st["running"] and st["fresh"]:
            return st
        time.sleep(0.5)
    raise AssertionError("no warm runner came up: " + (Path(env["PREFECT_HOME"]) / "rtcache-runner.log").read_text())


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_runner_serves_the_same_command_with_the_same_output_and_exit_code(env, tmp_path):
    missing = str(tmp_path / "no-such-builder")
    first = rtcache(env, "ingest", "--root", str(tmp_path / "root"), "--source", missing)
    assert first.returncode == 2 and missing in first.stderr and served(env) == []
    wait_for_runner(env)
    second = rtcache(env, "ingest", "--root", str(tmp_path / "root"), "--source", missing)
    assert (second.returncode, second.stdout, second.stderr) == (first.returncode, first.stdout, first.stderr)
    assert [argv for _, argv in served(env)] == [f"ingest --root {tmp_path / 'root'} --source {missing}"]


def test_runner_ingest_lands_a_version(env, tmp_path, fixtures_dir):
    from tests.conftest import builder

    wait_for_runner(env) if served(env) else rtcache(env, "server", "start")
    wait_for_runner(env)
    root = tmp_path / "root"
    done = rtcache(env, "ingest", "--root", str(root), "--source", str(builder(fixtures_dir, "fractal20220817_data")), "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["version"] and len(served(env)) == 1
    versions = rtcache(env, "versions", "--root", str(root), "--json")
    assert len(json.loads(versions.stdout)) == 1
    # the runner's own files are private; the lake a command writes keeps the caller's umask (022 here)
    umask = os.umask(0)
    os.umask(umask)
    manifest = next((root / "lake" / "versions").glob("*.json"))
    assert (manifest.stat().st_mode & 0o777) == 0o666 & ~umask, oct(manifest.stat().st_mode)


def _long_ingest(env, tmp_path) -> tuple[subprocess.Popen, int]:
    out = tmp_path / "many"
    assert (
        rtcache(
            env, "fixtures", "--out", str(out), "--datasets", "fractal20220817_data", "--episodes", "300", "--image-size", "16"
        ).returncode
        == 0
    )
    rtcache(env, "server", "start")
    wait_for_runner(env)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flows.cli",
            "ingest",
            "--root",
            str(tmp_path / "root"),
            "--source",
            str(out / "fractal20220817_data" / "0.1.0"),
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not served(env) and time.monotonic() < deadline:
        time.sleep(0.1)
    ((child, _),) = served(env)
    time.sleep(1.0)
    assert proc.poll() is None and alive(child), "the command ended before the test could interrupt it"
    return proc, child


def test_ctrl_c_reaches_the_command_and_its_exit_code_comes_back(env, tmp_path):
    proc, child = _long_ingest(env, tmp_path)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert not alive(child)
    assert rtcache(env, "versions", "--root", str(tmp_path / "root"), "--json").stdout.strip() in ("[]", "")


def test_a_killed_caller_takes_its_command_with_it(env, tmp_path):
    proc, child = _long_ingest(env, tmp_path)
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(child)
    assert wait_for_runner(env)["running"]  # the runner itself survives and serves the next command


def test_a_code_change_makes_the_runner_stale(env, tmp_path, monkeypatch):
    from flows import runner

    rtcache(env, "server", "start")
    wait_for_runner(env)
    monkeypatch.setenv("PREFECT_HOME", env["PREFECT_HOME"])
    state = runner.read_runner_state(Path(env["PREFECT_HOME"]))
    state["fingerprint"] = "0" * 40  # as if a source file changed after the runner started
    (Path(env["PREFECT_HOME"]) / runner.STATE).write_text(json.dumps(state))
    before = len(served(env))
    res = rtcache(env, "ingest", "--root", str(tmp_path / "root"), "--source", str(tmp_path / "missing"))
    assert res.returncode == 2 and len(served(env)) == before  # ran in-process
    status = json.loads(rtcache(env, "server", "status", "--json").stdout)["runner"]
    assert not status.get("fresh", False) or status["pid"] != state["pid"]


def test_the_runner_fingerprints_every_room_the_layer_contracts_name():
    """A stale runner is detected by hashing the sources of every room: the same list the
    import-linter contracts (pyproject.toml) name, so a new room cannot be left out of either."""
    import tomllib

    from flows.runner import PACKAGES

    config = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert tuple(config["tool"]["importlinter"]["root_packages"]) == PACKAGES
    assert set(config["tool"]["setuptools"]["packages"]) >= set(PACKAGES)


def test_a_killed_runner_takes_its_command_with_it_and_the_caller_says_so(env, tmp_path):
    proc, child = _long_ingest(env, tmp_path)
    runner_pid = json.loads(rtcache(env, "server", "status", "--json").stdout)["runner"]["pid"]
    os.kill(runner_pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 3 and "died with it" in err, err
    deadline = time.monotonic() + 30
    while alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(child)  # it commits nothing behind the caller's back
    time.sleep(2.0)
    assert rtcache(env, "versions", "--root", str(tmp_path / "root"), "--json").stdout.strip() in ("[]", "")
    status = json.loads(rtcache(env, "server", "status", "--json").stdout)["runner"]
    assert not status["running"] and not (Path(env["PREFECT_HOME"]) / "rtcache-runner.json").exists()


def test_no_secret_reaches_a_file_under_prefect_home_and_every_file_there_is_private(env, tmp_path):
    secret = "hunter2-Zq9"
    root = str(tmp_path / "root")
    env = {**env, "RTCACHE_RETRY_ATTEMPTS": "1", "RTCACHE_MONGO_TIMEOUT_MS": "200"}
    rtcache(env, "server", "start")
    wait_for_runner(env)
    commands = [  # a secret passed every way a user can: option, option=value, URL, pipeline option, environment
        ("publish", "--root", root, "--mongo-uri", f"mongodb://u:{secret}@127.0.0.1:9/"),
        ("publish", "--root", root, f"--mongo-uri=mongodb://u:{secret}@127.0.0.1:9/"),
        ("publish", "--root", root, "--qdrant-url", f"http://u:{secret}@127.0.0.1:9"),
        ("ingest", "--root", root, "--source", str(tmp_path / "none"), "--pipeline-option", f"api_key={secret}"),
    ]
    for argv in commands:
        assert rtcache(env, *argv).returncode != 0
    assert rtcache({**env, "RTCACHE_MONGO_URI": f"mongodb://u:{secret}@127.0.0.1:9/"}, "publish", "--root", root).returncode
    home = Path(env["PREFECT_HOME"])
    assert len(served(env)) == len(commands) + 1 and "***" in (home / "rtcache-runner.log").read_text()
    assert (home.stat().st_mode & 0o777) == 0o700
    for path in home.rglob("*"):
        if path.is_file() and not path.is_socket():
            assert secret.encode() not in path.read_bytes(), path
            if path.parent == home:
                assert (path.stat().st_mode & 0o077) == 0, f"{path} is {oct(path.stat().st_mode)}"
