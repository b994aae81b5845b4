"""End to end on every fixture dataset: the lake holds what the source motion was, at 10 Hz."""

from __future__ import annotations

import io

import numpy as np
import pytest
from conftest import builder
from scipy.spatial.transform import Rotation

from catalog.duck import query
from transforms.fixtures import DEFAULT_DATASETS, LAYOUTS, motion_for
from transforms.registry import registry

INGESTED = [d for d in DEFAULT_DATASETS if registry()[d].filter_reason is None]


@pytest.fixture(scope="module")
def lake(fixtures_dir, prefect_harness, tmp_path_factory):
    from flows.ingest import ingest_flow

    root = tmp_path_factory.mktemp("lake")
    report = ingest_flow(sources=[str(builder(fixtures_dir, d)) for d in DEFAULT_DATASETS], root=str(root))
    return root, report


def test_counts_add_up_and_unifiable_datasets_are_filtered(lake):
    root, report = lake
    assert report["created"] and report["version"] == "v1"
    for d in report["datasets"].values():
        assert d["episodes_in"] == 2
        assert d["episodes_in"] == d["episodes_ingested"] + d["episodes_quarantined"] + d["episodes_filtered"]
    for name in ("language_table", "toto"):
        assert report["datasets"][name]["status"] == "filtered"
        assert report["datasets"][name]["episodes_filtered"] == 2
    rows = query(root, "SELECT dataset, status, reason FROM datasets WHERE status = 'filtered' ORDER BY dataset").to_pylist()
    assert [r["dataset"] for r in rows] == ["language_table", "toto"]
    assert "planar" in rows[0]["reason"] and "joint" in rows[1]["reason"]
    assert {r["dataset"] for r in query(root, "SELECT DISTINCT dataset FROM steps").to_pylist()} == set(INGESTED)
    assert query(root, "SELECT count(*) AS n FROM quarantine").to_pylist()[0]["n"] == 0


@pytest.mark.parametrize("name", INGESTED)
def test_unified_path_recovers_the_source_motion(lake, name):
    root, _ = lake
    layout = LAYOUTS[name]
    spec = registry()[name]
    eps = query(
        root, f"SELECT episode_id, record_index, source_n_steps, n_steps FROM episodes WHERE dataset = '{name}'"
    ).to_pylist()
    assert len(eps) == 2
    for ep in eps:
        truth = motion_for(layout, 0, ep["record_index"])
        steps = query(
            root, f"SELECT t, action FROM steps WHERE dataset = '{name}' AND episode_id = '{ep['episode_id']}' ORDER BY step_id"
        )
        t = np.array(steps["t"].to_pylist())
        a = np.array(steps["action"].to_pylist(), dtype=np.float64)
        np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)  # one rate for everyone
        if spec.action.kind == "eef_abs":
            src_pos, src_rot = truth.positions[:-1], truth.rotations[:-1]
        else:
            src_pos, src_rot = truth.positions, truth.rotations
        src_t = np.arange(len(src_pos)) / layout.hz
        end_t = np.append(t[1:], src_t[-1])
        expected = np.column_stack([np.interp(end_t, src_t, src_pos[:, i]) for i in range(3)]) - src_pos[0]
        np.testing.assert_allclose(np.cumsum(a[:, :3], axis=0), expected, atol=2e-5)
        net = Rotation.identity()
        for d in Rotation.from_euler("xyz", a[:, 3:6]):
            net = d * net
        assert (net * (src_rot[-1] * src_rot[0].inv()).inv()).magnitude() < 1e-3
        grip_src = np.clip(np.floor(t * layout.hz + 1e-9).astype(int), 0, truth.n_steps - 1)
        np.testing.assert_allclose(a[:, 6], truth.gripper[grip_src], atol=1e-6)
        assert ep["n_steps"] == len(t)


def test_every_step_shows_one_stored_frame_per_camera(lake):
    root, _ = lake
    rows = query(
        root,
        """
        SELECT s.dataset, count(*) AS n, count(f.jpeg) AS with_frame
        FROM steps s JOIN (SELECT DISTINCT dataset, camera FROM frames) c USING (dataset)
        LEFT JOIN frames f ON f.dataset = s.dataset AND f.episode_id = s.episode_id AND f.step_id = s.frame_step AND f.camera = c.camera
        GROUP BY s.dataset""",
    ).to_pylist()
    assert rows and all(r["n"] == r["with_frame"] for r in rows)
    cams = query(root, "SELECT dataset, list(DISTINCT camera ORDER BY camera) AS cams FROM frames GROUP BY dataset").to_pylist()
    for r in cams:
        assert r["cams"] == sorted(registry()[r["dataset"]].cameras)


def test_each_source_frame_is_stored_once_under_the_first_step_that_shows_it(lake, fixtures_dir):
    """A 3 Hz source resampled to 10 Hz shows each frame on ~3.3 unified steps: the lake stores it
    once. Oracle: the source's own images (distinct per step in the fixtures) and rates."""
    root, _ = lake
    per = {
        r["dataset"]: r
        for r in query(
            root,
            """SELECT dataset, count(*) AS frames, count(DISTINCT md5(jpeg)) AS images,
                      count(DISTINCT (episode_id, camera, source_step)) AS sources
               FROM frames WHERE NOT dummy GROUP BY dataset""",
        ).to_pylist()
    }
    steps = {
        r["dataset"]: r
        for r in query(
            root,
            """SELECT s.dataset, count(*) * any_value(c.cams) AS shown, count(DISTINCT (s.episode_id, s.frame_step)) * any_value(c.cams) AS firsts
               FROM steps s JOIN (SELECT dataset, count(DISTINCT camera) AS cams FROM frames GROUP BY dataset) c USING (dataset)
               GROUP BY s.dataset""",
        ).to_pylist()
    }
    fractal = per["fractal20220817_data"]
    assert fractal["frames"] == fractal["sources"] == fractal["images"]  # one row per source image
    assert fractal["frames"] * 3 <= steps["fractal20220817_data"]["shown"]  # 3 Hz: each shown on >= 3 steps
    src = _source_images(builder(fixtures_dir, "fractal20220817_data"), "image")
    first = query(
        root,
        """SELECT count(*) AS n FROM frames f JOIN episodes e USING (dataset, episode_id)
           WHERE dataset = 'fractal20220817_data' AND e.record_index = 0""",
    ).to_pylist()[0]["n"]
    assert first == len(src)  # every source frame of the episode, once
    for ds in per:
        total = query(root, f"SELECT count(*) AS n FROM frames WHERE dataset = '{ds}'").to_pylist()[0]["n"]
        assert total == steps[ds]["firsts"], ds  # a frame per (step that shows it first, camera)
    # a step shows its frame_step's images, and that step is the first that shows them
    rows = query(
        root,
        """SELECT count(*) AS n FROM steps s JOIN steps f ON f.dataset = s.dataset AND f.episode_id = s.episode_id
           AND f.step_id = s.frame_step WHERE f.frame_step <> f.step_id OR s.frame_step > s.step_id""",
    ).to_pylist()
    assert rows[0]["n"] == 0


def _source_images(builder_dir, key):
    from transforms.rlds import decode_episode, load_features, read_tfrecords, skip_image_decoders

    features = load_features(str(builder_dir))
    shard = sorted(p for p in builder_dir.iterdir() if ".tfrecord-" in p.name)[0]
    _, raw = next(iter(read_tfrecords(str(shard))))
    return decode_episode(features, raw, skip_image_decoders(features)).steps[f"observation/{key}"]


def test_jpeg_passes_through_byte_for_byte(lake, fixtures_dir):
    root, _ = lake
    src = _source_images(builder(fixtures_dir, "fractal20220817_data"), "image")
    stored = query(
        root,
        """SELECT f.jpeg FROM frames f JOIN episodes e USING (dataset, episode_id)
                            WHERE dataset = 'fractal20220817_data' AND e.record_index = 0 ORDER BY step_id""",
    )["jpeg"].to_pylist()
    assert set(stored) <= set(src) and len(set(stored)) > 1


def test_png_and_bgr_sources_are_stored_as_rgb_jpeg(lake, fixtures_dir):
    from PIL import Image

    root, _ = lake
    png = query(root, "SELECT jpeg FROM frames WHERE dataset = 'bridge' LIMIT 1")["jpeg"].to_pylist()[0]
    assert png[:3] == b"\xff\xd8\xff"
    # stanford_hydra stores BGR; the lake must hold RGB (close to the source with channels swapped)
    src = _source_images(builder(fixtures_dir, "stanford_hydra_dataset_converted_externally_to_rlds"), "image")[0]
    src_rgb = np.asarray(Image.open(io.BytesIO(src)).convert("RGB"))[..., ::-1].astype(float)
    row = query(
        root,
        """SELECT f.jpeg FROM frames f JOIN episodes e USING (dataset, episode_id)
                         WHERE dataset = 'stanford_hydra_dataset_converted_externally_to_rlds' AND camera = 'front'
                         AND e.record_index = 0 AND step_id = 0""",
    )["jpeg"].to_pylist()[0]
    lake_rgb = np.asarray(Image.open(io.BytesIO(row)).convert("RGB")).astype(float)
    assert np.abs(lake_rgb - src_rgb).mean() < 6
    assert np.abs(lake_rgb - src_rgb[..., ::-1]).mean() > 2 * np.abs(lake_rgb - src_rgb).mean()


def test_language_and_step_flags(lake):
    root, _ = lake
    rows = query(
        root,
        """SELECT dataset, bool_and(language_instruction <> '') AS lang,
                                 sum(is_first::INT) AS firsts, sum(is_last::INT) AS lasts, sum(is_terminal::INT) AS terms
                          FROM steps GROUP BY dataset""",
    ).to_pylist()
    for r in rows:
        assert r["lang"] and r["firsts"] == 2 and r["lasts"] == 2 and r["terms"] == 2, r


def test_rate_changes_step_counts_as_expected(lake):
    root, _ = lake
    rows = {
        r["dataset"]: r
        for r in query(
            root, "SELECT dataset, sum(n_steps)::DOUBLE AS n, sum(source_n_steps)::DOUBLE AS src FROM episodes GROUP BY dataset"
        ).to_pylist()
    }
    fractal = rows["fractal20220817_data"]  # 3 Hz: about 10/3 as many steps
    assert abs(fractal["n"] / fractal["src"] - 10 / 3) < 0.2
    taco = rows["taco_play"]  # 15 Hz: about 2/3
    assert abs(taco["n"] / taco["src"] - 2 / 3) < 0.05
