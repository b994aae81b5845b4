"""Fixtures look like the real datasets: they load with tfds, and bridge and language_table match the
real feature schemas (tensorflow-datasets' robotics test data) up to the image size."""

from __future__ import annotations

import json

import pytest
from conftest import builder

from transforms.fixtures import DEFAULT_DATASETS, LAYOUTS


def _without_image_shapes(node):
    if isinstance(node, dict):
        out = {}
        for k, v in node.items():
            if k == "image" and isinstance(v, dict) and "shape" in v:
                v = {**v, "shape": "<any>"}
            out[k] = _without_image_shapes(v)
        return out
    if isinstance(node, list):
        return [_without_image_shapes(v) for v in node]
    return node


@pytest.mark.parametrize("name", ["bridge", "language_table"])
def test_fixture_schema_is_the_real_schema(fixtures_dir, shared_dir, name):
    real = json.loads((shared_dir / "oxe_features" / name / "features.json").read_text())
    ours = json.loads((builder(fixtures_dir, name) / "features.json").read_text())

    def strip_descriptions(node):
        if isinstance(node, dict):
            return {k: strip_descriptions(v) for k, v in node.items() if k != "description"}
        return node

    assert _without_image_shapes(strip_descriptions(ours)) == _without_image_shapes(strip_descriptions(real))


def test_every_fixture_loads_with_tfds_and_has_the_real_rate_and_keys(fixtures_dir, shared_dir):
    import tensorflow_datasets as tfds

    facts = {d["name"]: d for d in json.loads((shared_dir / "oxe_datasets.json").read_text())["datasets"]}
    for name in DEFAULT_DATASETS:
        b = tfds.builder_from_directory(str(builder(fixtures_dir, name)))
        assert b.info.name == name and b.info.splits["train"].num_examples == 2
        obs = b.info.features["steps"]["observation"]
        assert set(facts[name]["image_keys"]) <= set(obs.keys())
        assert LAYOUTS[name].hz == facts[name]["hz"]
        for key, (h, w, _) in facts[name]["image_keys"].items():
            shape = obs[key].shape
            assert abs(shape[0] / shape[1] - h / w) < 0.1  # smaller, same aspect
        enc = {k: obs[k].encoding_format for k in facts[name]["image_keys"]}
        assert set(enc.values()) == ({None} if name == "bridge" else {"jpeg"})


def test_fixtures_are_deterministic_by_seed(tmp_path):
    from transforms.fixtures import write_fixture

    a = write_fixture(tmp_path / "a", "jaco_play", episodes=1, seed=3, image_size=16)
    b = write_fixture(tmp_path / "b", "jaco_play", episodes=1, seed=3, image_size=16)
    c = write_fixture(tmp_path / "c", "jaco_play", episodes=1, seed=4, image_size=16)

    def shard(d):
        return next(p for p in d.iterdir() if ".tfrecord-" in p.name).read_bytes()

    assert shard(a) == shard(b) != shard(c)


def test_images_change_with_the_motion(fixtures_dir):
    from transforms.rlds import decode_episode, load_features, read_tfrecords

    d = builder(fixtures_dir, "taco_play")
    features = load_features(str(d))
    shard = next(p for p in d.iterdir() if ".tfrecord-" in p.name)
    _, raw = next(iter(read_tfrecords(str(shard))))
    imgs = decode_episode(features, raw, {}).steps["observation/rgb_static"]
    import numpy as np

    assert np.abs(imgs[0].astype(int) - imgs[-1].astype(int)).mean() > 1.0
