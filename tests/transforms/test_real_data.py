"""Data shaped like real Open-X exports in their ugliest forms: integer episode ids unique only per
file path, a val split repeating train, placeholder frames of a missing camera; and the key
invariants every commit checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import TEST_IMAGE_SIZE, copy_builder, edit_example, rewrite_records, run_cli

from catalog.duck import query
from catalog.versions import current_version, list_versions
from transforms.identity import EpisodeKey, Identity, assign_identities, compose_identifiers, value_text

QUIRKY = "bridge_dataset"
ALL_QUIRKS = "int_ids,val_repeats_train,dummy_frames"


def _key(index, sha, ids, split="train", order=0, shard=0):
    return EpisodeKey("ds", "/src", split, order, f"ds-{split}.tfrecord-0000{shard}", shard, index, sha, ids)


# --- the identity rule, as pure functions ------------------------------------------------------


def test_identifiers_are_composed_as_readable_text():
    assert value_text(np.int32(0)) == "0" and value_text(np.int64(12)) == "12"  # decimal, 0 included
    assert value_text(b"/data/raw/traj.npy") == "/data/raw/traj.npy"  # bytes as UTF-8
    assert compose_identifiers([b"/data/raw/traj.npy", np.int32(3)]) == "/data/raw/traj.npy:3"
    assert compose_identifiers([]) is None and compose_identifiers([b""]) is None


def test_identity_rule_dedupes_content_and_hashes_ids_that_do_not_tell_episodes_apart():
    keys = [
        _key(0, "a" * 40, "f.npy:0"),
        _key(1, "b" * 40, "f.npy:1"),
        _key(2, "c" * 40, "g.npy:0"),
        _key(3, "d" * 40, "g.npy:0"),  # same identifiers, other content
        _key(4, "e" * 40, None),  # no identifiers at all
        _key(0, "a" * 40, "f.npy:0", split="val", order=1),  # val repeats train: a copy
        _key(1, "b" * 40, "f.npy:1", split="val", order=1),
    ]
    got = assign_identities(keys)
    assert got[keys[0].reference] == Identity(episode_id="f.npy:0")
    assert got[keys[1].reference] == Identity(episode_id="f.npy:1")
    assert got[keys[2].reference].episode_id == "g.npy:0#" + "c" * 12
    assert got[keys[3].reference].episode_id == "g.npy:0#" + "d" * 12
    assert got[keys[4].reference].episode_id == "e" * 20
    assert got[keys[5].reference] == Identity(duplicate_of="f.npy:0")
    assert got[keys[6].reference] == Identity(duplicate_of="f.npy:1")
    landed = [i.episode_id for i in got.values() if not i.is_duplicate]
    assert len(landed) == len(set(landed)) == 5


def test_identity_rule_against_episodes_already_in_the_lake():
    existing = {"f.npy:0": "a" * 40}
    keys = [
        _key(0, "a" * 40, "f.npy:0"),  # the very episode again: a duplicate of the landed one
        _key(1, "z" * 40, "f.npy:0"),  # a re-export with the same identifiers, other content
        _key(2, "y" * 40, "f.npy:7"),
    ]
    got = assign_identities(keys, existing)
    assert got[keys[0].reference] == Identity(duplicate_of="f.npy:0")
    assert got[keys[1].reference].episode_id == "f.npy:0#" + "z" * 12  # never the id already taken
    assert got[keys[2].reference].episode_id == "f.npy:7"
    # the first copy in reading order lands, whatever order the keys arrive in
    assert assign_identities(list(reversed(keys)), existing) == got


# --- fixtures with each quirk ------------------------------------------------------------------


def test_fixture_quirks_are_options_of_their_own(tmp_path):
    import tensorflow_datasets as tfds

    from schemas.errors import RTCacheError
    from transforms.fixtures import write_fixture

    name = "austin_buds_dataset_converted_externally_to_rlds"
    b = write_fixture(tmp_path / "a", name, episodes=6, image_size=16, quirks=["int_ids", "val_repeats_train"])
    builder = tfds.builder_from_directory(str(b))
    assert builder.info.splits["train"].num_examples == builder.info.splits["val"].num_examples == 6
    ids = [
        (bytes(e["episode_metadata"]["file_path"].numpy()), int(e["episode_metadata"]["episode_id"]))
        for e in builder.as_dataset(split="train")
    ]
    assert len(set(ids)) == 6 and len({p for p, _ in ids}) == 2 and sorted({i for _, i in ids}) == [0, 1, 2, 3]
    d = write_fixture(tmp_path / "d", QUIRKY, episodes=3, image_size=16, quirks=["dummy_frames"])
    ep = list(tfds.builder_from_directory(str(d)).as_dataset(split="train"))[1]  # every third episode, from the 2nd
    assert not bool(ep["episode_metadata"]["has_image_3"]) and bool(ep["episode_metadata"]["has_image_0"])
    assert all(int(s["observation"]["image_3"].numpy().max()) == 0 for s in ep["steps"])
    with pytest.raises(RTCacheError, match="int_ids needs a dataset with episode_metadata"):
        write_fixture(tmp_path / "j", "jaco_play", episodes=1, image_size=16, quirks=["int_ids"])
    with pytest.raises(RTCacheError, match="unknown fixture quirk"):
        write_fixture(tmp_path / "x", "jaco_play", episodes=1, image_size=16, quirks=["nope"])


@pytest.fixture(scope="module")
def quirky(tmp_path_factory):
    """BridgeData V2-shaped sources with every quirk: 12 episodes to build on, 6 more to append."""
    from transforms.fixtures import spec_path, write_fixture

    out = tmp_path_factory.mktemp("quirky")
    base = write_fixture(out / "base", QUIRKY, episodes=12, seed=0, image_size=TEST_IMAGE_SIZE, quirks=ALL_QUIRKS.split(","))
    more = write_fixture(
        out / "more", QUIRKY, episodes=6, seed=0, image_size=TEST_IMAGE_SIZE, quirks=ALL_QUIRKS.split(","), start_index=12
    )
    return base, more, spec_path(out / "base", QUIRKY)


def rtcache(args):
    """Exit code of `rtcache ARGS`; its output is kept for `_json` and `_err`."""
    code, out, err = run_cli(args)
    _LAST.update(out=out, err=err)
    return code


_LAST: dict = {}


def _json(_=None):
    return json.loads(_LAST["out"])


def _err() -> str:
    return _LAST["err"]


def test_fixtures_command_writes_quirks_and_the_spec(tmp_path):
    assert (
        rtcache(
            [
                "fixtures",
                "--out",
                str(tmp_path),
                "--datasets",
                QUIRKY,
                "--episodes",
                "2",
                "--image-size",
                "16",
                "--quirks",
                ALL_QUIRKS,
                "--json",
            ]
        )
        == 0
    )
    doc = _json()
    assert doc["quirks"] == ALL_QUIRKS.split(",") and json.loads(open(doc["specs"][QUIRKY]).read())["name"] == QUIRKY


def test_ingest_of_a_real_format_dataset_adds_up(quirky, tmp_path, prefect_harness):
    base, _, spec = quirky
    root = str(tmp_path / "root")
    assert rtcache(["ingest", "--source", str(base), "--spec", str(spec), "--root", root, "--json"]) == 0
    d = _json()["datasets"][QUIRKY]
    assert d["splits"] == ["train", "val"] and d["episodes_in"] == 24
    assert (d["episodes_ingested"], d["episodes_duplicate"], d["episodes_quarantined"]) == (12, 12, 0)
    assert (
        d["episodes_in"] == d["episodes_ingested"] + d["episodes_quarantined"] + d["episodes_filtered"] + d["episodes_duplicate"]
    )
    view = query(root, "SELECT * FROM datasets").to_pylist()[0]
    assert view["episodes_duplicate"] == 12 and view["frames_dummy"] == d["frames_dummy"] > 0
    eps = query(root, "SELECT episode_id, split FROM episodes ORDER BY episode_id").to_pylist()
    assert len({e["episode_id"] for e in eps}) == 12 and {e["split"] for e in eps} == {"train"}
    assert all(e["episode_id"].split(":")[-1] in "0123" and e["episode_id"].isprintable() for e in eps)
    dups = query(
        root,
        "SELECT d.split, d.duplicate_of, e.episode_id FROM duplicates d "
        "LEFT JOIN episodes e ON e.dataset = d.dataset AND e.episode_id = d.duplicate_of",
    ).to_pylist()
    assert len(dups) == 12 and all(r["split"] == "val" and r["episode_id"] == r["duplicate_of"] for r in dups)
    keys = query(root, "SELECT count(*) AS n, count(DISTINCT (episode_id, step_id)) AS k FROM steps").to_pylist()[0]
    assert keys["n"] == keys["k"] == d["steps"]
    dummy = query(root, "SELECT count(*) AS n FROM frames WHERE dummy").to_pylist()[0]["n"]
    assert dummy == d["frames_dummy"] and query(root, "SELECT DISTINCT camera FROM frames WHERE dummy").to_pylist() == [
        {"camera": "wrist"}
    ]
    state = query(root, "SELECT state FROM steps LIMIT 1").to_pylist()[0]["state"]
    assert len(state) == 3
    # --split selects; the selection is part of the input, so it is a new version
    assert rtcache(["ingest", "--source", str(base), "--spec", str(spec), "--split", "val", "--root", root, "--json"]) == 0
    v = _json()
    d = v["datasets"][QUIRKY]
    assert v["created"] and (d["episodes_in"], d["episodes_ingested"], d["episodes_duplicate"]) == (12, 12, 0)
    assert {r["split"] for r in query(root, "SELECT split FROM episodes").to_pylist()} == {"val"}
    assert rtcache(["ingest", "--source", str(base), "--spec", str(spec), "--split", "test", "--root", root]) == 2
    assert "no split 'test' (has: train, val)" in _err()


def test_build_then_append_with_every_quirk_verifies_and_finds_the_appended_frame(quirky, tmp_path, prefect_harness):
    base, more, spec = quirky
    root = str(tmp_path / "root")
    assert rtcache(["build", "--source", str(base), "--spec", str(spec), "--encoder", "pixels", "--root", root, "--json"]) == 0
    assert rtcache(["append", "--source", str(more), "--spec", str(spec), "--root", root, "--json"]) == 0
    r = _json()
    assert r["created"] and r["new_episodes"] == 6 and r["already_present"] == 6  # its val split repeats its train
    t = r["dataset_totals"]
    assert t["episodes_in"] == 36 and t["episodes_ingested"] == 18 and t["episodes_duplicate"] == 18
    assert rtcache(["verify", "--root", root, "--json"]) == 0 and _json()["ok"]
    assert rtcache(["verify", "--lake", "--root", root, "--json"]) == 0 and _json()["ok"]
    # placeholders are kept in frames, never embedded, indexed or published
    counts = query(
        root,
        """SELECT (SELECT count(*) FROM frames WHERE NOT dummy) AS real_frames,
                                   (SELECT count(*) FROM embeddings) AS embedded,
                                   (SELECT count(*) FROM embeddings e JOIN frames f USING (dataset, episode_id, step_id, camera)
                                    WHERE f.dummy) AS dummies_embedded,
                                   (SELECT count(*) FROM local_index l JOIN frames f USING (dataset, episode_id, step_id)
                                    WHERE f.dummy AND f.camera = l.camera) AS dummies_indexed""",
    ).to_pylist()[0]
    assert counts["real_frames"] == counts["embedded"] and counts["dummies_embedded"] == counts["dummies_indexed"] == 0
    row = query(
        root,
        """SELECT f.episode_id, f.jpeg FROM frames f JOIN episodes e USING (dataset, episode_id)
                         WHERE e.source LIKE '%/more/%' AND f.camera = 'front' AND f.step_id = 0
                         ORDER BY f.episode_id LIMIT 1""",
    ).to_pylist()[0]
    img = tmp_path / "appended.jpg"
    img.write_bytes(row["jpeg"])
    for mode in ("hierarchical", "filtered", "exact"):
        assert (
            rtcache(
                [
                    "search",
                    "--image",
                    str(img),
                    "--camera",
                    "front",
                    "--k",
                    "3",
                    "--mode",
                    mode,
                    "--encoder",
                    "pixels",
                    "--root",
                    root,
                    "--json",
                ]
            )
            == 0
        )
        top = _json()["neighbours"][0]
        assert (top["episode_id"], top["step_id"]) == (row["episode_id"], 0) and top["score"] > 0.999, mode
    # a black frame (what the placeholders are) never brings a placeholder back
    black = tmp_path / "black.png"
    from PIL import Image

    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(black)
    assert (
        rtcache(
            [
                "search",
                "--image",
                str(black),
                "--camera",
                "wrist",
                "--k",
                "20",
                "--mode",
                "exact",
                "--encoder",
                "pixels",
                "--root",
                root,
                "--json",
            ]
        )
        == 0
    )
    hits = {(n["episode_id"], n["step_id"]) for n in _json()["neighbours"]}
    dummies = {
        (r["episode_id"], r["step_id"])
        for r in query(root, "SELECT episode_id, step_id FROM frames WHERE dummy AND camera = 'wrist'").to_pylist()
    }
    assert hits and not hits & dummies


def test_a_re_export_with_one_episode_changed_lands_that_one_under_a_hashed_id(quirky, tmp_path, prefect_harness):
    from flows.append_episodes import append_episodes_flow
    from flows.ingest import ingest_flow

    base, _, spec = quirky
    root = str(tmp_path / "root")
    ingest_flow(sources=[str(base)], specs=[str(spec)], root=root, splits=["train"])
    fixed = copy_builder(base, tmp_path / "reexport")

    def nudge(feats):
        feats["steps/action"].float_list.value[0] += 0.001

    rewrite_records(fixed, lambda i, raw: edit_example(raw, nudge) if i == 2 else raw)
    r = append_episodes_flow(source=str(fixed), specs=[str(spec)], root=root, splits=["train"])
    assert r["created"] and r["new_episodes"] == 1 and r["already_present"] == 11
    ids = [e["episode_id"] for e in query(root, "SELECT episode_id FROM episodes").to_pylist()]
    assert len(ids) == len(set(ids)) == 13
    changed = [i for i in ids if "#" in i]
    assert len(changed) == 1 and changed[0].split("#")[0] in ids


def _tamper(root, table, dataset, edit):
    """Rewrite one committed file of `table` through `edit(pyarrow table)` and record its new size and
    checksum in the manifest (a lake whose content breaks an invariant while every listed file is intact)."""
    import pyarrow.parquet as pq

    from lake.checksums import file_sha256
    from lake.files import lake_dir

    v = current_version(root)
    entry = next(e for e in v.files(table) if e.dataset == dataset)
    path = lake_dir(root) / entry.path
    pq.write_table(edit(pq.read_table(path)), path)
    doc = v.to_dict()
    for e in doc["tables"][table]:
        if e["path"] == entry.path:
            e["bytes"], e["rows"] = path.stat().st_size, pq.ParquetFile(path).metadata.num_rows
            e["sha256"] = file_sha256(path)
    (lake_dir(root) / "versions" / f"{v.seq:06d}.json").write_text(json.dumps(doc))


def test_a_commit_that_breaks_a_key_invariant_is_refused_and_verify_lake_reports_it(quirky, tmp_path, prefect_harness):
    import pyarrow as pa

    base, _, spec = quirky
    root = str(tmp_path / "root")
    assert rtcache(["ingest", "--source", str(base), "--spec", str(spec), "--split", "train", "--root", root]) == 0
    assert rtcache(["verify", "--lake", "--root", root]) == 0
    _tamper(root, "steps", QUIRKY, lambda t: pa.concat_tables([t, t.slice(0, 5)]))
    assert rtcache(["verify", "--lake", "--root", root, "--json"]) == 1
    r = _json()
    assert r["violations"] == [
        {"table": "steps", "dataset": QUIRKY, "rule": "duplicate keys (dataset, episode_id, step_id)", "count": 5}
    ]
    n = len(list_versions(root))
    assert rtcache(["embed", "--encoder", "pixels", "--root", root]) == 2
    err = _err().strip().splitlines()
    assert len(err) == 1 and f"steps of dataset '{QUIRKY}': 5 duplicate keys" in err[0] and "refusing the commit" in err[0]
    assert len(list_versions(root)) == n  # the current version is as it was
    # an episode row gone: its steps have no episode
    _tamper(root, "episodes", QUIRKY, lambda t: t.slice(1))
    assert rtcache(["verify", "--lake", "--root", root, "--json"]) == 1
    rules = {(v["table"], v["rule"]) for v in _json()["violations"]}
    assert ("steps", "keys without their episodes row") in rules


def test_commit_refuses_duplicate_frame_and_embedding_keys(tmp_path):
    from catalog.artifacts import DatasetRecord

    """The same check at the function level, on each keyed table (a bench's hand-written commit too)."""
    from catalog.versions import VersionDraft, commit_version
    from lake.files import lake_dir, write_partition_file
    from schemas.errors import RTCacheError
    from schemas.lake import LAKE_TABLES

    lake = lake_dir(tmp_path)

    def rows(table, n, dup=False):
        cols = {f.name: [None] * n for f in LAKE_TABLES[table]}
        cols.update(dataset=["d"] * n, episode_id=["e"] * n, step_id=[0 if dup else i for i in range(n)])
        if "camera" in cols:
            cols["camera"] = ["front"] * n
        if "encoder" in cols:
            cols["encoder"] = ["x"] * n
        if table == "steps":
            cols["action"] = [[0.0] * 7] * n
        if table == "embeddings":
            cols["vector"] = [[0.0] * 4] * n
        return write_partition_file(lake, "data", table, "d", cols, f"{table}{dup}")

    ep = write_partition_file(
        lake,
        "data",
        "episodes",
        "d",
        {f.name: [None] for f in LAKE_TABLES["episodes"]} | {"dataset": ["d"], "episode_id": ["e"]},
        "ep",
    )
    base = [ep, rows("steps", 3)]
    for table in ("frames", "embeddings"):
        record = DatasetRecord(
            hz=10.0, kind="eef_delta", status="ingested", reason=None, source="test", input_hash=table, spec_hash=""
        )
        draft = VersionDraft(
            "test", {"d": record}, {"episodes": [ep], "steps": base[1:], table: [rows(table, 3, dup=True)]}, [], ""
        )
        with pytest.raises(RTCacheError, match=f"{table} of dataset 'd': 1 duplicate keys"):
            commit_version(tmp_path, lambda parent, draft=draft: draft)
    assert list_versions(tmp_path) == []


def test_an_old_schema_lake_is_listed_never_mixed(quirky, tmp_path, prefect_harness):
    from catalog.duck import connect

    base, _, spec = quirky
    root = tmp_path / "root"
    assert rtcache(["ingest", "--source", str(base), "--spec", str(spec), "--split", "train", "--root", str(root)]) == 0
    v = current_version(root)
    doc = v.to_dict() | {"schema_version": "1"}
    (root / "lake" / "versions" / f"{v.seq:06d}.json").write_text(json.dumps(doc))
    assert rtcache(["query", "SELECT 1", "--root", str(root)]) == 2
    from schemas.lake import LAKE_SCHEMA_VERSION

    assert f"lake schema 1; this code reads schema {LAKE_SCHEMA_VERSION}: re-ingest" in _err()
    assert rtcache(["versions", "--root", str(root), "--json"]) == 0 and len(_json()) == 1
    from transforms.fixtures import write_fixture

    other = write_fixture(tmp_path / "jaco", "jaco_play", episodes=1, image_size=16)
    assert rtcache(["ingest", "--source", str(other), "--root", str(root), "--json"]) == 0
    r = _json()
    assert r["created"] and r["datasets_not_carried"] == [QUIRKY]
    con, now = connect(str(root))
    con.close()
    assert set(now.datasets) == {"jaco_play"}  # only this schema's files
