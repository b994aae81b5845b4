"""`rtcache serve` as a robot meets it: a separate server process over a memory, the client with the
in-process controller's interface, live appends while a client queries in a loop, health and
readiness, the token, bounds on what a request may carry, and the faults (a killed server, a killed
client, a version that cannot be opened)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import builder, run_cli

REPO = Path(__file__).resolve().parents[2]
NAMES = ["jaco_play", "bridge"]


@pytest.fixture(scope="module")
def served_root(fixtures_dir, prefect_harness, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("served") / "root"
    args = ["build", *[f"--source={builder(fixtures_dir, n)}" for n in NAMES], "--encoder", "pixels", "--no-publish"]
    code, _, err = run_cli([*args, "--sample-size", "15", "--root", str(root)])
    assert code == 0, err
    return root


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    def __init__(self, root: Path, *extra: str, env: dict | None = None, port: int | None = None):
        self.port = port or _free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self.args = [sys.executable, "-m", "flows.cli", "serve", "--root", str(root), "--port", str(self.port), *extra]
        self.env = {**os.environ, "RTCACHE_SERVE_POLL_S": "0.1", **(env or {})}
        self.start()

    def start(self) -> None:
        self.proc = subprocess.Popen(self.args, cwd=REPO, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"rtcache serve exited {self.proc.returncode}: {self.proc.stderr.read()[-1500:]}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/readyz", timeout=1) as resp:
                    if resp.status == 200:
                        return
            except OSError:
                time.sleep(0.2)
        raise AssertionError("rtcache serve did not become ready")

    def info(self) -> dict:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/info", timeout=5) as resp:
            return json.loads(resp.read())

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture
def server(served_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(served_root, root)
    srv = ServerProcess(root)
    yield srv, root
    srv.stop()


def _frame(root: Path, dataset: str = "jaco_play", camera: str = "front") -> np.ndarray:
    code, out, err = run_cli(
        [
            "frames",
            "export",
            "--root",
            str(root),
            "--dataset",
            dataset,
            "--camera",
            camera,
            "--out",
            str(root.parent / "q.png"),
            "--json",
        ]
    )
    assert code == 0, err
    from PIL import Image

    return np.asarray(Image.open(root.parent / "q.png").convert("RGB")), json.loads(out)


def test_search_through_the_server_equals_the_in_process_search(server):
    from runtime.factory import make_record_store
    from runtime.memory import Memory
    from runtime.search import SearchParams, search_vector
    from serve.client import ServeClient
    from transforms.encoders import load_encoder, resolve_encoder

    srv, root = server
    image, meta = _frame(root)
    client = ServeClient(srv.url)
    remote = client.search(image=image, params={"k": 10, "m": 2, "camera": "front", "mode": "filtered"})
    assert "late_rows" not in remote  # no --cold-wait-ms: a query waits for the disk
    memory = Memory.open(str(root), "pixels")
    vector = load_encoder(resolve_encoder("pixels"), "cpu").embed([image])[0]
    local = search_vector(
        memory, make_record_store(str(root), None), vector, SearchParams(k=10, m=2, camera="front", mode="filtered")
    )
    assert [(n["episode_id"], n["step_id"]) for n in remote["neighbours"]] == [
        (n["episode_id"], n["step_id"]) for n in local["neighbours"]
    ]
    np.testing.assert_allclose(remote["snippet"], local["snippet"])
    top = remote["neighbours"][0]
    assert (top["episode_id"], top["step_id"]) == (meta["episode_id"], meta["step_id"]) and top["score"] > 0.999
    by_vector = client.search(vector=vector, params={"k": 10, "m": 2, "camera": "front", "mode": "filtered"})
    assert by_vector["neighbours"][0]["episode_id"] == top["episode_id"]
    with open(root.parent / "q.png", "rb") as handle:
        assert (
            client.request("search", image_bytes=handle.read(), params={"camera": "front", "mode": "filtered"})["neighbours"][0][
                "score"
            ]
            > 0.999
        )
    client.close()


def test_a_server_with_a_cold_wait_says_how_many_rows_each_answer_ranked_by_their_codes(served_root, tmp_path):
    """`rtcache serve --cold-wait-ms`: every memory it opens bounds a cold query's wait on the disk
    (lake/ann.py `query_deadline`), and each answer carries `late_rows` (0 here: a small memory's
    segments are scanned whole); without the flag an answer has no such field. A negative wait is
    a one-line error."""
    from serve.client import ServeClient

    root = tmp_path / "root"
    shutil.copytree(served_root, root)
    image, _ = _frame(root)
    srv = ServerProcess(root, "--cold-wait-ms", "10")
    try:
        client = ServeClient(srv.url)
        got = client.search(image=image, params={"k": 5, "camera": "front", "mode": "filtered"})
        assert got["late_rows"] == 0 and "late_rows" not in got["timing_ms"] and got["neighbours"]
        assert srv.info()["cold_wait_ms"] == 10.0
        client.close()
    finally:
        srv.stop()
    code, _, err = run_cli(["serve", "--root", str(root), "--cold-wait-ms", "-1"])
    assert code != 0 and "--cold-wait-ms" in err and len(err.strip().splitlines()) == 1


def test_bad_requests_get_one_line_and_the_server_keeps_serving(server):
    from schemas.errors import RTCacheError
    from serve.client import ServeClient

    srv, root = server
    image, _ = _frame(root)
    client = ServeClient(srv.url)
    probes = [
        ({"op": "nope"}, "unknown op"),
        ({"op": "search"}, "needs an image"),
        ({"op": "search", "image": np.zeros((4, 4), np.uint8)}, "shape (height, width, 3)"),
        ({"op": "search", "image_bytes": b"not an image"}, "not a readable image"),
        ({"op": "search", "image": image, "params": {"k": 0}}, "at least 1"),
        ({"op": "search", "image": image, "params": {"k": 10**6}}, "k is at most 1000"),
        ({"op": "search", "image": image, "params": {"path": "/etc/passwd"}}, "unknown SearchParams field 'path'"),
        ({"op": "search", "image": image, "version": "v999"}, "no version 'v999'"),
        ({"op": "search", "image": image, "params": {"camera": "nope"}}, "unknown camera role"),
        (
            {"op": "decide", "image": image, "controller": {"kind": "rtcache", "view": "front", "horizon": 3, "evil": 1}},
            "unknown ControllerSpec field",
        ),
    ]
    for fields, expected in probes:
        op = fields.pop("op")
        with pytest.raises(RTCacheError) as refused:
            client.request(op, **fields)
        assert expected in str(refused.value) and len(str(refused.value).splitlines()) == 1, refused.value
    from websockets.sync.client import connect

    with connect(srv.url) as raw:  # not msgpack at all, and then a frame over the size bound
        raw.send(b"\xc1garbage")
        assert b"not a msgpack message" in raw.recv(timeout=10)
    with pytest.raises(RTCacheError):
        client.request("search", image=np.zeros((2200, 3900, 3), np.uint8))  # over 4K: the server closes on it
    assert client.request("health")["ok"]  # reconnected; still serving
    assert client.search(image=image, params={"camera": "front"})["neighbours"]
    client.close()


def test_a_remote_controller_runs_the_sim_as_the_in_process_one_does(fixtures_dir, tmp_path, prefect_harness):
    """The same seed's episode through the server and in-process: the same outcome and path."""
    root = tmp_path / "sim-root"
    args = [
        "--encoder",
        "pixels",
        "--views",
        "wrist",
        "--objects",
        "mug",
        "--trials",
        "1",
        "--horizons",
        "3",
        "--controllers",
        "rtcache,vinn",
    ]
    code, _, err = run_cli(["eval", "--root", str(root), *args, "--json"])
    assert code == 0, err
    srv = ServerProcess(root)
    try:
        for controller in ("rtcache", "vinn"):
            common = [
                "sim",
                "--root",
                str(root),
                "--encoder",
                "pixels",
                "--view",
                "wrist",
                "--object",
                "mug",
                "--controller",
                controller,
                "--json",
            ]
            code, local, err = run_cli(common)
            assert code == 0, err
            code, remote, err = run_cli([*common, "--server", srv.url])
            assert code == 0, err
            a, b = json.loads(local), json.loads(remote)
            assert (a["outcome"], a["steps"], a["decisions"]) == (b["outcome"], b["steps"], b["decisions"])
            np.testing.assert_allclose(a["final_ee"], b["final_ee"], atol=1e-9)
        code, out, err = run_cli(["eval", "--root", str(root), *args, "--server", srv.url, "--json"])
        assert code == 0, err
        code, out_local, _ = run_cli(["eval", "--root", str(root), *args, "--json"])

        def rows(doc):
            return [(r["controller"], r["view"], r["object"], r["success_rate"], r["outcomes"]) for r in json.loads(doc)["rows"]]

        assert rows(out) == rows(out_local)
    finally:
        srv.stop()


def test_a_live_append_is_served_within_2_s_with_no_failed_request(server, fixtures_dir):
    from serve.client import ServeClient

    srv, root = server
    image, _ = _frame(root)
    errors, answered, stop = [], [], threading.Event()

    def loop():
        client = ServeClient(srv.url)
        while not stop.is_set():
            try:
                answered.append((time.monotonic(), client.search(image=image, params={"camera": "front", "k": 5})["version"]))
            except Exception as exc:  # every failure is counted: the target is none
                errors.append(repr(exc))
        client.close()

    thread = threading.Thread(target=loop)
    thread.start()
    try:
        before = srv.info()["version"]
        code, out, err = run_cli(
            ["append", "--source", str(builder(fixtures_dir, "taco_play")), "--root", str(root), "--no-publish", "--json"]
        )
        committed = time.monotonic()
        assert code == 0, err
        new_version = json.loads(out)["version"]
        new_image, meta = _frame(root, "taco_play", "front")
        client = ServeClient(srv.url)
        deadline = committed + 2.0
        while True:
            top = client.search(image=new_image, params={"camera": "front", "k": 5, "mode": "filtered"})
            if top["version"] == new_version:
                break
            assert time.monotonic() < deadline, "the appended version was not served within 2 s of its commit"
            time.sleep(0.05)
        served_after = time.monotonic() - committed
        nb = top["neighbours"][0]
        # its own image (a frame repeated at several unified steps matches each: issue 26)
        assert (nb["dataset"], nb["episode_id"]) == ("taco_play", meta["episode_id"]) and nb["score"] > 0.999, nb
        pinned = client.search(image=image, params={"camera": "front"}, version=before)
        assert pinned["version"] == before  # a client can pin the version it started with
        client.close()
    finally:
        stop.set()
        thread.join(timeout=30)
    assert errors == [] and len(answered) > 5 and {v for _, v in answered} >= {before}, (errors[:3], len(answered))
    assert served_after < 2.0


def test_a_version_that_cannot_be_opened_leaves_the_last_good_one_served(server):
    from serve.client import ServeClient

    srv, root = server
    image, _ = _frame(root)
    client = ServeClient(srv.url)
    good = client.search(image=image, params={"camera": "front"})["version"]
    versions = sorted((root / "lake" / "versions").glob("*.json"))
    bad = versions[-1].with_name(f"{int(versions[-1].stem) + 1:06d}.json")
    bad.write_text("{ not json")
    time.sleep(1.0)
    reply = client.search(image=image, params={"camera": "front"})
    assert reply["version"] == good and "not served" in reply["reload_error"]
    assert "not served" in srv.info()["reload_error"]
    client.close()


def test_a_killed_server_is_a_clear_error_and_the_client_reconnects_when_it_is_back(server):
    from schemas.errors import RTCacheError
    from serve.client import ServeClient

    srv, root = server
    image, _ = _frame(root)
    client = ServeClient(srv.url, connect_s=1.0)
    assert client.search(image=image, params={"camera": "front"})["neighbours"]
    srv.proc.kill()
    srv.proc.wait(timeout=10)
    with pytest.raises(RTCacheError, match="went away|no rtcache server answers"):
        client.search(image=image, params={"camera": "front"})
    with pytest.raises(RTCacheError, match="no rtcache server answers"):
        client.search(image=image, params={"camera": "front"})
    srv.start()
    assert client.search(image=image, params={"camera": "front"})["neighbours"]
    client.close()


def test_a_client_killed_mid_request_does_not_disturb_the_others(server):
    from serve.client import ServeClient

    srv, root = server
    image, _ = _frame(root)
    code = (
        "import sys, numpy as np; from serve.client import ServeClient;"
        f"c = ServeClient({srv.url!r}); c._ws = c._connect();"
        "from serve.wire import pack; c._ws.send(pack({'op': 'search', 'id': 1, 'image': np.zeros((480, 640, 3), np.uint8)})); import os; os._exit(0)"
    )
    for _ in range(3):
        subprocess.run([sys.executable, "-c", code], cwd=REPO, timeout=60, check=True)
    client = ServeClient(srv.url)
    for _ in range(5):
        assert client.search(image=image, params={"camera": "front"})["neighbours"]
    assert srv.proc.poll() is None
    client.close()


def test_beyond_loopback_a_token_is_required_and_checked(served_root, tmp_path):
    from schemas.errors import RTCacheError
    from serve.client import ServeClient

    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "flows.cli",
            "serve",
            "--root",
            str(served_root),
            "--host",
            "0.0.0.0",
            "--port",
            str(_free_port()),
        ],
        cwd=REPO,
        env={k: v for k, v in os.environ.items() if k != "RTCACHE_SERVE_TOKEN"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and "RTCACHE_SERVE_TOKEN" in done.stderr
    srv = ServerProcess(served_root, env={"RTCACHE_SERVE_TOKEN": "s3cret-token"})  # on loopback, with a token: checked too
    try:
        with pytest.raises(RTCacheError):
            ServeClient(srv.url, connect_s=0.5).request("health")
        with pytest.raises(RTCacheError):
            ServeClient(srv.url, token="wrong", connect_s=0.5).request("health")
        assert ServeClient(srv.url, token="s3cret-token").request("health")["ok"]
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as resp:
            assert resp.status == 200  # liveness needs no secret; /info does
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/info", timeout=5)
    finally:
        srv.stop()
