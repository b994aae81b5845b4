"""Embeddings (RunInference over tiny random DINOv2 + SigLIP), centroids and sampled local indexes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import builder

from catalog.duck import query
from schemas.errors import RTCacheError

NAMES = ["jaco_play", "bridge", "austin_buds_dataset_converted_externally_to_rlds"]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from transforms.encoders import write_tiny_models

    out = tmp_path_factory.mktemp("models")
    write_tiny_models(out)
    return out


@pytest.fixture(scope="module")
def embedded(fixtures_dir, prefect_harness, models, tmp_path_factory):
    from flows.embed import embed_flow
    from flows.ingest import ingest_flow

    root = tmp_path_factory.mktemp("emb")
    ingest_flow(sources=[str(builder(fixtures_dir, n)) for n in NAMES], root=str(root))
    report = embed_flow(encoder="dinov2-siglip", model_dir=str(models), root=str(root), batch_size=32)
    return root, report


def _images(n=6, seed=0, shape=(24, 32, 3)):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, shape, dtype=np.uint8) for _ in range(n)]


def test_dimension_normalisation_and_concat_order(models):
    import torch
    import transformers

    from transforms.encoders import Encoder, resolve_encoder
    from transforms.preprocess import Preprocessor

    info = resolve_encoder("dinov2-siglip", str(models))
    assert info.dim == 2176 and info.tiny
    enc = Encoder(info, "cpu")
    imgs = _images()
    e = enc.embed(imgs)
    assert e.shape == (6, 2176) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    d_model = transformers.Dinov2Model.from_pretrained(models / "dinov2-large").eval()
    s_model = transformers.SiglipVisionModel.from_pretrained(models / "siglip-so400m-patch14-384").eval()
    with torch.no_grad():
        d = d_model(pixel_values=Preprocessor.from_dir(models / "dinov2-large")(imgs)).pooler_output.numpy()
        s = s_model(pixel_values=Preprocessor.from_dir(models / "siglip-so400m-patch14-384")(imgs)).pooler_output.numpy()
    cat = np.concatenate([d, s], axis=1)
    np.testing.assert_allclose(e, cat / np.linalg.norm(cat, axis=1, keepdims=True), atol=1e-5)
    np.testing.assert_allclose(enc.embed(imgs), e)  # deterministic


@pytest.mark.parametrize("model", ["dinov2-large", "siglip-so400m-patch14-384", "clip-vit-base-patch32"])
def test_batched_preprocessing_matches_the_models_own_image_processor(models, model):
    import transformers

    from transforms.preprocess import Preprocessor

    cfg = json.loads((models / model / "preprocessor_config.json").read_text())
    hf = getattr(transformers, cfg["image_processor_type"])(**{k: v for k, v in cfg.items() if k != "image_processor_type"})
    imgs = _images(4, shape=(48, 64, 3))
    ours = Preprocessor.from_config(cfg)(imgs).numpy()
    theirs = np.asarray(hf(images=imgs, return_tensors="np")["pixel_values"])
    assert ours.shape == theirs.shape
    assert np.abs(ours - theirs).mean() < 0.05  # PIL vs torch bicubic: same transform, small rounding differences


def test_read_ahead_and_stacked_batches_change_nothing(embedded, models):
    """Decoding one record batch ahead must give the same frames in the same order, and the
    stacked-batch embed path the same vectors."""
    from catalog.versions import current_version
    from lake.files import lake_dir
    from transforms.embed import FramesTask, ReadFramesFn
    from transforms.encoders import Encoder, resolve_encoder

    root, _ = embedded
    entry = current_version(root).files("frames")[0]
    task = FramesTask(entry.dataset, str(lake_dir(root) / entry.path), entry.path)
    streams = []
    for read_ahead in (False, True):
        fn = ReadFramesFn(batch_rows=7, read_ahead=read_ahead)
        fn.setup()
        streams.append(list(fn.process(task)))
        fn.teardown()
    plain, ahead = streams
    assert [k for k, _ in plain] == [k for k, _ in ahead] and len(plain) > 7
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(plain, ahead))
    # a stacked batch gives what the per-part path gives on the list
    enc = Encoder(resolve_encoder("dinov2-siglip", str(models)), "cpu")
    imgs = [v for _, v in plain[:12]]
    cat = np.concatenate([part(imgs) for part in enc._parts], axis=1)
    np.testing.assert_allclose(enc.embed(imgs), cat / np.linalg.norm(cat, axis=1, keepdims=True), rtol=0, atol=1e-6)


def test_pixels_key_at_another_side_is_its_own_encoder():
    """`pixels.<side>`: the model-free key at side x side; `pixels` stays 16 (its hash unchanged, so
    existing lakes keep their encoder); a side outside 4-128 is an unknown encoder, in one line."""
    from transforms.encoders import Encoder, resolve_encoder

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (64, 64, 3), np.uint8) for _ in range(3)]
    default, wide = resolve_encoder("pixels"), resolve_encoder("pixels.32")
    assert (default.dim, default.weights_hash) == (16 * 16 * 3, "pixels-v1")
    assert wide.dim == 32 * 32 * 3 and wide.weights_hash != default.weights_hash
    vectors = Encoder(wide, "cpu").embed(images)
    assert vectors.shape == (3, 32 * 32 * 3) and np.allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert not np.allclose(Encoder(default, "cpu").embed(images)[0], vectors[0, : 16 * 16 * 3])
    for bad in ("pixels.2", "pixels.999", "pixels.x"):
        with pytest.raises(RTCacheError, match="unknown encoder"):
            resolve_encoder(bad)


def test_missing_weights_fail_before_any_work(tmp_path):
    from transforms.encoders import resolve_encoder

    with pytest.raises(RTCacheError, match=r"model weights for facebook/dinov2-large not found \(looked in .*nowhere"):
        resolve_encoder("dinov2-siglip", str(tmp_path / "nowhere"))


def test_embeddings_cover_every_frame_and_are_stored_float16(embedded):
    root, report = embedded
    frames = query(root, "SELECT count(*) AS n FROM frames").to_pylist()[0]["n"]
    assert report["frames_embedded"] == frames and report["frames_quarantined"] == 0 and report["dim"] == 2176
    missing = query(
        root,
        """SELECT count(*) AS n FROM frames f ANTI JOIN embeddings e
                              USING (dataset, episode_id, step_id, camera)""",
    ).to_pylist()[0]["n"]
    assert missing == 0
    norms = query(root, "SELECT sqrt(list_sum(list_transform(vector, lambda x: x * x))) AS n FROM embeddings")["n"].to_pylist()
    assert min(norms) > 0.995 and max(norms) < 1.005
    import pyarrow.parquet as pq

    from catalog.versions import current_version
    from lake.files import lake_dir

    f = current_version(root).files("embeddings")[0]
    assert pq.read_schema(lake_dir(root) / f.path).field("vector").type.value_type == "halffloat"


def test_incremental_rerun_embeds_only_new_frames(embedded, fixtures_dir, models, tmp_path):
    import shutil

    from flows.embed import embed_flow
    from flows.ingest import ingest_flow

    root = tmp_path / "root"
    shutil.copytree(embedded[0], root)
    again = embed_flow(encoder="dinov2-siglip", model_dir=str(models), root=str(root))
    assert again["frames_embedded"] == 0 and not again["created"]
    ingest_flow(sources=[str(builder(fixtures_dir, "taco_play"))], root=str(root))
    new = embed_flow(encoder="dinov2-siglip", model_dir=str(models), root=str(root))
    taco = query(root, "SELECT count(*) AS n FROM frames WHERE dataset = 'taco_play'").to_pylist()[0]["n"]
    assert new["frames_embedded"] == taco and new["frames_files_embedded"] == 1
    old = query(
        embedded[0], "SELECT episode_id, step_id, camera, vector FROM embeddings WHERE dataset = 'jaco_play' ORDER BY ALL"
    ).to_pylist()
    now = query(
        root, "SELECT episode_id, step_id, camera, vector FROM embeddings WHERE dataset = 'jaco_play' ORDER BY ALL"
    ).to_pylist()
    assert old == now  # same frames, same vectors


def test_other_dimension_under_the_same_name_is_refused(embedded):
    from catalog.versions import current_version
    from flows.embed import check_dimension
    from transforms.encoders import EncoderInfo

    with pytest.raises(RTCacheError, match="gives 512-d vectors but the embeddings stored under that name .* are 2176-d"):
        check_dimension(current_version(embedded[0]), EncoderInfo("dinov2-siglip", 512, "x", (), True))


@pytest.mark.parametrize("kind", ["420", "444", "progressive", "grey", "cmyk", "png"])
def test_frame_decoder_gives_pils_pixels(kind):
    """The fast JPEG path (simplejpeg) must be bit-identical to PIL, and hand PIL what it skips."""
    import io

    from PIL import Image

    from transforms.images import decode_rgb

    rgb = _images(1, seed=3, shape=(40, 56, 3))[0]
    img = Image.fromarray(rgb[:, :, 0]) if kind == "grey" else Image.fromarray(rgb)
    buf = io.BytesIO()
    if kind == "png":
        img.save(buf, format="PNG")
    else:
        img = img.convert("CMYK") if kind == "cmyk" else img
        img.save(buf, format="JPEG", quality=90, progressive=kind == "progressive", subsampling=0 if kind == "444" else -1)
    data = buf.getvalue()
    ours = decode_rgb(data)
    theirs = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    assert ours.dtype == np.uint8 and ours.shape == (40, 56, 3)
    np.testing.assert_array_equal(ours, theirs)


def test_frame_decoder_refuses_truncated_and_garbage_jpeg():
    import io

    from PIL import Image

    from transforms.images import decode_rgb

    buf = io.BytesIO()
    Image.fromarray(_images(1)[0]).save(buf, format="JPEG")
    for bad in (buf.getvalue()[: len(buf.getvalue()) // 2], b"\xff\xd8\xff\xe0 not a jpeg body \xff\xd9"):
        with pytest.raises(Exception):  # noqa: B017 (PIL raises OSError or SyntaxError, by corruption)
            decode_rgb(bad)


def test_undecodable_frame_is_quarantined_and_the_rest_embedded(fixtures_dir, prefect_harness, models, tmp_path):
    import pyarrow.parquet as pq

    from catalog.versions import current_version
    from flows.embed import embed_flow
    from flows.ingest import ingest_flow
    from lake.files import lake_dir

    root = tmp_path / "root"
    ingest_flow(sources=[str(builder(fixtures_dir, "jaco_play"))], root=str(root))
    entry = current_version(root).files("frames")[0]
    path = lake_dir(root) / entry.path
    t = pq.read_table(path).to_pydict()
    t["jpeg"][3] = b"\xff\xd8\xff\xe0 this is not a jpeg body \xff\xd9"
    import pyarrow as pa

    from schemas.lake import FRAMES

    pq.write_table(pa.Table.from_pydict(t, schema=FRAMES), path)
    # a lake that stored such a frame: the manifest records the file as it now is
    import json

    from lake.checksums import file_sha256

    v = current_version(root)
    doc = v.to_dict()
    for e in doc["tables"]["frames"]:
        if e["path"] == entry.path:
            e["bytes"], e["sha256"] = path.stat().st_size, file_sha256(path)
    (lake_dir(root) / "versions" / f"{v.seq:06d}.json").write_text(json.dumps(doc))
    r = embed_flow(encoder="dinov2-siglip", model_dir=str(models), root=str(root))
    assert r["frames_quarantined"] == 1 and r["frames_embedded"] == entry.rows - 1
    [q] = query(root, "SELECT source, reference, reason FROM quarantine").to_pylist()
    assert q["source"].startswith("embed:dinov2-siglip") and "does not decode" in q["reason"]


@pytest.fixture(scope="module")
def indexed(embedded):
    from flows.index import index_flow

    root, _ = embedded
    return root, index_flow(root=str(root), encoder="dinov2-siglip", sample_size=25, sampling="random", seed=0)


def test_centroid_equals_the_duckdb_mean_of_stored_vectors(indexed):
    root, _ = indexed
    ours = query(root, "SELECT dataset, camera, count, vector FROM centroids ORDER BY dataset, camera NULLS FIRST").to_pylist()
    direct = query(
        root,
        """
        WITH u AS (SELECT dataset, camera, unnest(vector) AS x, generate_subscripts(vector, 1) AS i FROM embeddings),
        per_cam AS (SELECT dataset, camera, i, avg(x::DOUBLE) AS m, count(*) AS n FROM u GROUP BY ALL),
        per_ds AS (SELECT dataset, NULL::VARCHAR AS camera, i, avg(x::DOUBLE) AS m, count(*) AS n FROM u GROUP BY dataset, i),
        allm AS (SELECT * FROM per_cam UNION ALL SELECT * FROM per_ds)
        SELECT dataset, camera, max(n) AS count, list(m ORDER BY i) AS vector FROM allm GROUP BY dataset, camera
        ORDER BY dataset, camera NULLS FIRST""",
    ).to_pylist()
    assert [(r["dataset"], r["camera"], r["count"]) for r in ours] == [(r["dataset"], r["camera"], r["count"]) for r in direct]
    for a, b in zip(ours, direct):
        np.testing.assert_allclose(a["vector"], b["vector"], atol=1e-9)


def test_local_index_is_a_seeded_sample_within_its_dataset(indexed, embedded):
    from flows.index import index_flow

    root, report = indexed
    rows = query(
        root,
        """SELECT l.dataset, l.camera, count(*) AS n, count(e.vector) AS found
                          FROM local_index l LEFT JOIN embeddings e USING (dataset, episode_id, step_id, camera)
                          GROUP BY ALL""",
    ).to_pylist()
    assert rows and all(r["n"] == min(25, r["n"]) and r["n"] == r["found"] for r in rows)
    stats = query(root, "SELECT * FROM local_index_stats WHERE camera IS NOT NULL").to_pylist()
    assert all(abs(s["fraction"] - s["sampled"] / s["frames"]) < 1e-6 for s in stats)
    first = query(root, "SELECT dataset, camera, episode_id, step_id FROM local_index ORDER BY ALL").to_pylist()
    again = index_flow(root=str(root), encoder="dinov2-siglip", sample_size=25, sampling="random", seed=0)
    assert not again["created"]  # same config, same content hash: nothing new
    index_flow(root=str(root), encoder="dinov2-siglip", sample_size=25, sampling="random", seed=1)
    other = query(root, "SELECT dataset, camera, episode_id, step_id FROM local_index ORDER BY ALL").to_pylist()
    assert other != first and len(other) == len(first)
    index_flow(root=str(root), encoder="dinov2-siglip", sample_size=25, sampling="random", seed=0)
    assert query(root, "SELECT dataset, camera, episode_id, step_id FROM local_index ORDER BY ALL").to_pylist() == first


def test_sample_larger_than_dataset_takes_it_whole_and_says_so(embedded, tmp_path):
    import shutil

    from flows.index import index_flow

    root = tmp_path / "root"
    shutil.copytree(embedded[0], root)
    r = index_flow(root=str(root), encoder="dinov2-siglip", sample_size=100000, sampling="random", seed=0)
    assert r["notes"] and all("whole dataset taken" in n for n in r["notes"])
    rows = query(
        root, "SELECT dataset, camera, frames, sampled, fraction FROM local_index_stats WHERE camera IS NOT NULL"
    ).to_pylist()
    assert all(x["sampled"] == x["frames"] and x["fraction"] == 1.0 for x in rows)


def test_cluster_sampling_touches_every_cluster():
    from transforms.index import cluster_sample

    rng = np.random.default_rng(0)
    centers = rng.normal(0, 10, (5, 8))
    sizes = [200, 100, 50, 20, 6]
    items = []
    for c, n in enumerate(sizes):
        for j in range(n):
            items.append((rng.random(), f"ep{c}", j, "front", (centers[c] + rng.normal(0, 0.1, 8)).astype(np.float16)))
    chosen = cluster_sample(items, 30, 5, seed=0)
    assert len(chosen) == 30
    per = {c: sum(1 for x in chosen if x[1] == f"ep{c}") for c in range(5)}
    assert all(v >= 6 for v in per.values())  # an even draw: 6 each, the smallest cluster included
    assert chosen == cluster_sample(list(reversed(items)), 30, 5, seed=0)  # reproducible, order-free


def test_index_refuses_unknown_encoder_or_version(indexed):
    from flows.index import index_flow

    root, _ = indexed
    with pytest.raises(RTCacheError, match="no embeddings for encoder 'clip'"):
        index_flow(root=str(root), encoder="clip", sample_size=5)
    with pytest.raises(RTCacheError, match="no version 'v99'"):
        index_flow(root=str(root), encoder="dinov2-siglip", sample_size=5, version="v99")


def test_embed_and_index_on_dask_runner_match_direct(embedded, models, tmp_path):
    from distributed import Client, LocalCluster

    from catalog.versions import current_version
    from lake.files import lake_dir
    from transforms.embed import FramesTask, run_embed_pipeline
    from transforms.encoders import resolve_encoder
    from transforms.index import EmbeddingsTask, IndexParams, run_index_pipeline

    root, _ = embedded
    v = current_version(root)
    tasks = [FramesTask(e.dataset, str(lake_dir(root) / e.path), e.path) for e in v.files("frames")][:2]
    info = resolve_encoder("dinov2-siglip", str(models))
    params = IndexParams("dinov2-siglip", 7, "random", 0)
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, Client(cluster):
        args = ["--runner=DaskRunner", f"--dask_client_address={cluster.scheduler_address}"]
        out = {}
        for name, a in (("direct", []), ("dask", args)):
            emb = run_embed_pipeline(tasks, info, str(tmp_path / name), "s/e", pipeline_args=a)
            etasks = [EmbeddingsTask(f.dataset, str(tmp_path / name / f.path)) for f in emb if f.table == "embeddings"]
            idx = run_index_pipeline(etasks, params, str(tmp_path / name), "s/i", pipeline_args=a)
            out[name] = sorted((f.table, f.dataset, f.rows) for f in emb + idx)
    assert out["dask"] == out["direct"] and any(t == "local_index" for t, _, _ in out["direct"])
