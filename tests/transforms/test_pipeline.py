"""The ingest transform on a TestPipeline (assert_that), and the same pipeline on DaskRunner."""

from __future__ import annotations

import apache_beam as beam
import pytest
from apache_beam.options.pipeline_options import StandardOptions
from apache_beam.testing.test_pipeline import TestPipeline
from apache_beam.testing.util import assert_that, equal_to
from conftest import builder

from transforms.ingest import IngestShards, run_ingest_pipeline
from transforms.plan import plan_ingest
from transforms.registry import resolve_specs

NAMES = ["jaco_play", "bridge"]


def _tasks(fixtures_dir):
    plans = plan_ingest([str(builder(fixtures_dir, n)) for n in NAMES], resolve_specs())
    return plans, [t for p in plans for t in p.tasks()]


def _expected_rows(plans):
    """(table, dataset) -> rows, computed without Beam from the same pure functions."""
    from transforms.adapters import record_ref, unify_episode
    from transforms.rlds import decode_episode, load_features, read_tfrecords, skip_image_decoders

    out = {}
    for p in plans:
        features = load_features(p.source.path)
        dec = skip_image_decoders(features)
        for shard in p.source.shards:
            for i, raw in read_tfrecords(shard.path):
                ref = record_ref(p.name, p.source.path, shard.split, shard.name, i, raw)
                rows = unify_episode(decode_episode(features, raw, dec), p.spec, ref, f"episode-{i}")
                for table, cols in rows.tables.items():
                    out[(table, p.name)] = out.get((table, p.name), 0) + len(cols["dataset"])
    return out


def test_ingest_transform_on_a_test_pipeline(fixtures_dir, tmp_path):
    from transforms.ingest import read_episode_keys, with_identities

    plans, tasks = _tasks(fixtures_dir)
    specs = {p.name: p.spec for p in plans}
    expected = _expected_rows(plans)
    tasks = with_identities(tasks, read_episode_keys(tasks, specs, str(tmp_path), "staging/keys"))
    assert all(len(t.identities) == t.shard.expected_records for t in tasks)
    with TestPipeline() as p:
        files = p | "Tasks" >> beam.Create(tasks) | "Ingest" >> IngestShards(specs, str(tmp_path), "staging/t")
        counts = files | "Key" >> beam.Map(lambda e: ((e.table, e.dataset), e.rows)) | "Sum" >> beam.CombinePerKey(sum)
        assert_that(counts, equal_to(sorted(expected.items())))


def test_run_accepts_an_injected_pipeline(fixtures_dir, tmp_path):
    plans, tasks = _tasks(fixtures_dir)
    files = run_ingest_pipeline(tasks, {p.name: p.spec for p in plans}, str(tmp_path), "staging/x", pipeline=TestPipeline())
    assert {(f.table, f.dataset) for f in files} == {(t, n) for t in ("episodes", "steps", "frames") for n in NAMES}
    assert all((tmp_path / f.path).is_file() for f in files)


def test_default_runner_stays_in_process(fixtures_dir, tmp_path, monkeypatch):
    """The default pipeline runs in-process: no attempt to fetch and launch Beam's Prism runner,
    which would leave its temp dir behind (and, online, run on an engine the tests never ran)."""
    import tempfile

    from transforms.lakeio import default_pipeline_options

    assert default_pipeline_options().view_as(StandardOptions).runner == "FnApiRunner"
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    plans, tasks = _tasks(fixtures_dir)
    files = run_ingest_pipeline(tasks, {p.name: p.spec for p in plans}, str(tmp_path / "lake"), "staging/r")
    assert {(f.table, f.dataset) for f in files} == {(t, n) for t in ("episodes", "steps", "frames") for n in NAMES}
    assert not [d.name for d in scratch.iterdir() if d.name.startswith("beam-temp")]


@pytest.fixture(scope="module")
def dask_cluster():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    yield cluster.scheduler_address
    client.close()
    cluster.close()


def _connected_clients(probe) -> list[str]:
    """The clients connected to the scheduler but those workers open for themselves."""
    names = probe.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.clients))
    return sorted(n for n in names if not n.startswith("Client-worker-"))


def test_same_pipeline_on_dask_runner_gives_the_same_rows(fixtures_dir, tmp_path, dask_cluster):
    plans, tasks = _tasks(fixtures_dir)
    specs = {p.name: p.spec for p in plans}
    direct = run_ingest_pipeline(tasks, specs, str(tmp_path / "direct"), "staging/d")
    from distributed import Client

    probe = Client(dask_cluster)
    before = _connected_clients(probe)
    dask = run_ingest_pipeline(
        tasks,
        specs,
        str(tmp_path / "dask"),
        "staging/k",
        pipeline_args=["--runner=DaskRunner", f"--dask_client_address={dask_cluster}"],
    )
    assert _connected_clients(probe) == before  # each of its two runs closed the client Beam's DaskRunner opened
    probe.close()

    def summary(files):
        return sorted((f.table, f.dataset, f.rows) for f in files)

    assert summary(dask) == summary(direct)
    import pyarrow.parquet as pq

    for a, b in zip(sorted(direct, key=lambda f: f.path), sorted(dask, key=lambda f: f.path)):
        assert pq.read_table(tmp_path / "direct" / a.path).equals(pq.read_table(tmp_path / "dask" / b.path))
