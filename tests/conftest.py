"""Shared test fixtures: tiny Open-X-shaped datasets written once per session, a Prefect test
harness, and helpers that damage RLDS records the way real files get damaged."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Optional

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="rtcache-prefect-"))
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ["RTCACHE_RUNNER"] = "off"  # commands run in-process; tests/test_runner.py turns it on for itself

# Prefect's first `from prefect import flow` runs logging.config.dictConfig, which closes every
# handler already installed, absl's among them, and absl's handler closes its stream: the test's
# sys.stderr when TensorFlow was imported first (a fixture writing tfds data). Configure Prefect's
# logging before anything imports TensorFlow.
import prefect.main  # noqa: E402,F401
import pytest

DATA = Path(__file__).resolve().parent / "data"  # Open-X facts and real schemas (copied: tests/data/README.md)
TEST_IMAGE_SIZE = 32


@pytest.fixture(scope="session", autouse=True)
def no_server_left_behind():
    """A test that starts this PREFECT_HOME's local server (flows/server.py) must not leave it running."""
    yield
    from flows.server import stop

    stop()


@pytest.fixture(scope="session")
def prefect_harness():
    """One Prefect test server for the session; yields its API URL for subprocesses."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield PREFECT_API_URL.value()


@pytest.fixture(scope="session")
def fixtures_dir(tmp_path_factory) -> Path:
    """Every fixture dataset, 2 episodes each, 32 px images."""
    from transforms.fixtures import DEFAULT_DATASETS, write_fixtures

    out = tmp_path_factory.mktemp("fixtures")
    write_fixtures(out, DEFAULT_DATASETS, episodes=2, seed=0, image_size=TEST_IMAGE_SIZE)
    return out


def builder(fixtures_dir: Path, name: str) -> Path:
    return fixtures_dir / name / "0.1.0"


def shard_paths(builder_dir: Path) -> list[Path]:
    return sorted(p for p in builder_dir.iterdir() if ".tfrecord-" in p.name)


def copy_builder(src: Path, dst_root: Path, name: Optional[str] = None) -> Path:
    """Copy a builder dir (optionally renaming the dataset in dataset_info.json and shard names)."""
    name = name or json.loads((src / "dataset_info.json").read_text())["name"]
    old = json.loads((src / "dataset_info.json").read_text())["name"]
    dst = dst_root / name / src.name
    dst.mkdir(parents=True)
    for f in src.iterdir():
        shutil.copy(f, dst / f.name.replace(old, name, 1) if f.name.startswith(old) else dst / f.name)
    info = json.loads((dst / "dataset_info.json").read_text())
    info["name"] = name
    (dst / "dataset_info.json").write_text(json.dumps(info))
    return dst


def rewrite_records(builder_dir: Path, fn: Callable[[int, bytes], bytes]) -> None:
    """Rewrite every record of the first shard through fn, with valid CRCs (tf's writer)."""
    import tensorflow as tf

    shard = shard_paths(builder_dir)[0]
    records = [r.numpy() for r in tf.data.TFRecordDataset(str(shard))]
    with tf.io.TFRecordWriter(str(shard)) as w:
        for i, r in enumerate(records):
            w.write(fn(i, r))


def edit_example(raw: bytes, edit: Callable) -> bytes:
    """Parse a tfds-serialized episode (tf.train.Example), let `edit(features_map)` change it."""
    import tensorflow as tf

    ex = tf.train.Example.FromString(raw)
    edit(ex.features.feature)
    return ex.SerializeToString()


@pytest.fixture
def shared_dir() -> Path:
    """The shared Open-X facts, as copied into the repository: a clone needs nothing beside it."""
    return DATA


@pytest.fixture(scope="session")
def mongo_uri(tmp_path_factory):
    """A MongoDB server for the integration tests: $RTCACHE_TEST_MONGO_URI (a real mongod) when set,
    else SecantusDB (`make test` installs it in .venv-mongo and names its server in
    $RTCACHE_TEST_SECANTUSD) started here as a separate process on a free port, stopped at the end."""
    import socket
    import subprocess
    import time

    if os.environ.get("RTCACHE_TEST_MONGO_URI"):
        yield os.environ["RTCACHE_TEST_MONGO_URI"]
        return
    server = os.environ.get("RTCACHE_TEST_SECANTUSD") or str(Path(__file__).resolve().parents[1] / ".venv-mongo/bin/secantusd-py")
    if not Path(server).is_file():
        pytest.fail(f"no MongoDB server for the integration tests: {server} is missing (run `make test`, which installs it)")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    store = tmp_path_factory.mktemp("mongo")
    log = open(store.parent / "secantusd.log", "wb")
    proc = subprocess.Popen(
        [server, "--host", "127.0.0.1", "--port", str(port), "--storage-path", str(store)], stdout=log, stderr=log
    )
    import pymongo

    uri = f"mongodb://127.0.0.1:{port}/"
    deadline = time.monotonic() + 60
    while True:
        try:
            pymongo.MongoClient(uri, serverSelectionTimeoutMS=500).admin.command("ping")
            break
        except pymongo.errors.PyMongoError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                pytest.fail(f"SecantusDB did not start: {(store.parent / 'secantusd.log').read_text()[-500:]}")
            time.sleep(0.2)
    yield uri
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


def run_cli(args: list[str]) -> tuple[int, str, str]:
    """`rtcache ARGS` in this process: (exit code, stdout, stderr). Output goes to in-memory buffers
    that stay open, so a library handler that grabbed the stream (absl's does) can still write."""
    import contextlib
    import io

    from flows.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(args)
    return code, out.getvalue(), err.getvalue()
