"""A newcomer's first hour (issue 29): specs checked against the data, settings remembered, input
checked before anything starts, errors that say what to do, whole values in tables."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from conftest import builder, copy_builder, run_cli

from transforms.registry import registry

REPO = Path(__file__).resolve().parents[2]
A = "jaco_play"


def _line(code, err, expect=2) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == expect and len(lines) == 1, (code, err[-800:])
    return lines[0]


def _lab(fixtures_dir: Path, tmp_path: Path, name: str = "my_lab_reach") -> tuple[Path, dict]:
    """A lab dataset of our own: jaco_play's episodes under another name, with a spec of its own."""
    src = copy_builder(builder(fixtures_dir, A), tmp_path / "lab", name)
    spec = {**registry()[A].to_dict(), "name": name}
    return src, spec


# 1. a wrong key in a spec is refused before anything runs, naming the closest real key
def test_a_spec_key_that_is_not_in_the_features_is_refused_with_the_closest(fixtures_dir, tmp_path, prefect_harness):
    src, spec = _lab(fixtures_dir, tmp_path)
    spec["cameras"]["wrist"] = "image_wirst"
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    root = tmp_path / "root"
    code, _, err = run_cli(["ingest", "--source", str(src), "--spec", str(path), "--root", str(root)])
    line = _line(code, err)
    assert "observation/image_wirst" in line and "did you mean observation/image_wrist?" in line and "features.json" in line
    assert not (root / "lake" / "versions").exists()
    spec["cameras"]["wrist"] = "image_wrist"
    spec["action"]["translation"]["start"] = 5  # 3 values from 5 of a 3-value vector
    path.write_text(json.dumps(spec))
    code, _, err = run_cli(["spec", "check", "--source", str(src), "--spec", str(path)])
    assert "holds 3 values" in _line(code, err) and "reads up to value 8" in err


def test_a_dataset_whose_every_episode_is_quarantined_says_so_on_stderr(fixtures_dir, tmp_path, prefect_harness):
    src, spec = _lab(fixtures_dir, tmp_path)
    spec["hz"] = 0.01  # every episode far longer than the 10,000-step bound once resampled
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    code, out, err = run_cli(["ingest", "--source", str(src), "--spec", str(path), "--root", str(tmp_path / "root")])
    assert code == 0 and "warning: every episode of my_lab_reach was quarantined (2)" in err and "10000" in err, err


# 2. append needs a memory; ingest says when it creates one
def test_append_to_a_root_with_no_lake_is_refused_and_ingest_says_it_creates_one(fixtures_dir, tmp_path, prefect_harness):
    typo = tmp_path / "memry"
    code, _, err = run_cli(["append", "--source", str(builder(fixtures_dir, A)), "--root", str(typo)])
    line = _line(code, err)
    assert str(typo) in line and "no such folder" in line and "rtcache build" in line
    assert not typo.exists()
    code, out, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(tmp_path / "root")])
    assert code == 0 and f"created a new lake at {tmp_path / 'root' / 'lake'}" in out


# 3. the model directory is remembered, and where weights were looked for is said
def test_the_model_directory_is_remembered_by_the_root(fixtures_dir, tmp_path, prefect_harness, monkeypatch):
    from catalog.settings import read_settings

    monkeypatch.delenv("RTCACHE_MODEL_DIR", raising=False)
    models, root = tmp_path / "models", tmp_path / "root"
    assert run_cli(["models", "init-tiny", "--out", str(models)])[0] == 0
    code, _, err = run_cli(
        ["build", "--source", str(builder(fixtures_dir, A)), "--model-dir", str(models), "--no-publish", "--root", str(root)]
    )
    assert code == 0, err
    assert read_settings(root)["model_dir"] == str(models.resolve())
    code, _, err = run_cli(["frames", "export", "--root", str(root), "--out", str(tmp_path / "f.png")])
    assert code == 0, err
    code, out, err = run_cli(["search", "--image", str(tmp_path / "f.png"), "--root", str(root), "--json"])
    assert code == 0, err
    found = json.loads(out)
    assert found["neighbours"][0]["score"] > 0.999
    # a stored frame is as close as the memory gets: above every held-out frame's calibrated best score
    assert found["confidence"]["above"] and found["confidence"]["margin"] >= 1.0, found["confidence"]
    lab = builder(fixtures_dir, "bridge")
    assert run_cli(["append", "--source", str(lab), "--root", str(root), "--no-publish"])[0] == 0
    # a root that remembers nothing: the error names every place looked in, the HF cache's path too
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    bare = tmp_path / "bare"
    assert run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(bare)])[0] == 0
    code, _, err = run_cli(["embed", "--root", str(bare)])
    line = _line(code, err)
    assert f"the Hugging Face cache {tmp_path / 'hf'}" in line and "--model-dir" in line
    # weights that are not the memory's are refused where they are used
    other = tmp_path / "other"
    assert run_cli(["models", "init-tiny", "--out", str(other), "--seed", "1"])[0] == 0
    code, _, err = run_cli(["search", "--image", str(tmp_path / "f.png"), "--model-dir", str(other), "--root", str(root)])
    assert "embeddings were made with" in _line(code, err)


# 5. a spec whose name is not the builder's says which names differ
def test_a_spec_named_unlike_its_builder_says_both_names(fixtures_dir, tmp_path, prefect_harness):
    src, spec = _lab(fixtures_dir, tmp_path)
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({**spec, "name": "my_lab"}))
    code, _, err = run_cli(["ingest", "--source", str(src), "--spec", str(path), "--root", str(tmp_path / "root")])
    line = _line(code, err)
    assert "'my_lab_reach'" in line and "'my_lab'" in line and "must be the builder's" in line


# 6. input is checked before any server starts; a folder of builders stands for each
def test_bad_sources_fail_before_any_server_starts(fixtures_dir, tmp_path):
    env = {
        **{k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"},
        "PREFECT_HOME": str(tmp_path / "fresh-prefect"),
        "HOME": str(tmp_path),
        "RTCACHE_RUNNER": "off",
    }
    for source in (str(tmp_path / "does" / "not" / "exist"), str(tmp_path)):
        started = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "flows.cli", "ingest", "--source", source, "--root", str(tmp_path / "root")],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        took = time.perf_counter() - started
        assert done.returncode == 2 and source in done.stderr and "Prefect server" not in done.stderr, done.stderr
        assert took < 15 and not (tmp_path / "fresh-prefect" / "prefect.db").exists(), took
    code, _, err = run_cli(["append", "--source", str(fixtures_dir), "--root", str(tmp_path / "root")])
    assert "a folder of 12 datasets; append takes one" in _line(code, err) and f"--source {fixtures_dir}/" in err


# 7. a wrong --root says what is there and what was probably meant
def test_a_wrong_root_names_the_path_and_the_lake_meant(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "lake2"
    assert run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(root)])[0] == 0
    code, _, err = run_cli(["versions", "--root", str(root / "lake")])
    assert f"did you mean --root {root}?" in _line(code, err)
    code, _, err = run_cli(["versions", "--root", str(tmp_path / "nowhere")])
    assert "no such folder" in _line(code, err)
    (tmp_path / "empty").mkdir()
    code, _, err = run_cli(["query", "SELECT 1", "--root", str(tmp_path / "empty")])
    assert str(tmp_path / "empty") in _line(code, err) and "no lake here" in err
    code, _, err = run_cli(["versions", "--root", str(tmp_path)])
    assert f"did you mean --root {root}?" in _line(code, err)


# 8. sim says what it needs
def test_sim_on_a_memory_without_demos_names_the_command_that_records_them(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "root"
    assert (
        run_cli(["build", "--source", str(builder(fixtures_dir, A)), "--encoder", "pixels", "--no-publish", "--root", str(root)])[
            0
        ]
        == 0
    )
    code, _, err = run_cli(["sim", "--root", str(root), "--encoder", "pixels", "--view", "wrist", "--object", "mug"])
    line = _line(code, err)
    assert "no simulated demos" in line and f"rtcache eval --root {root} --encoder pixels --views wrist --objects mug" in line


# 9. whole values, and formats
def test_tables_print_whole_values_and_query_speaks_csv_tsv_and_markdown(fixtures_dir, tmp_path, prefect_harness):
    src, spec = _lab(fixtures_dir, tmp_path, "a_dataset_name_long_enough_to_have_been_cut_by_the_old_table_printer")
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    root = tmp_path / "root"
    assert run_cli(["ingest", "--source", str(src), "--spec", str(path), "--root", str(root)])[0] == 0
    sql = "SELECT dataset, episode_id FROM episodes ORDER BY episode_id"
    code, out, _ = run_cli(["query", sql, "--root", str(root), "--json"])
    rows = json.loads(out)
    code, table, _ = run_cli(["query", sql, "--root", str(root)])
    assert code == 0 and all(r["dataset"] in table and r["episode_id"] in table for r in rows) and "…" not in table
    code, csv_text, _ = run_cli(["query", sql, "--root", str(root), "--format", "csv"])
    assert csv_text.splitlines() == ["dataset,episode_id"] + [f"{r['dataset']},{r['episode_id']}" for r in rows]
    code, tsv_text, _ = run_cli(["query", sql, "--root", str(root), "--format", "tsv"])
    assert tsv_text.splitlines()[1] == f"{rows[0]['dataset']}\t{rows[0]['episode_id']}"
    code, md, _ = run_cli(["query", sql, "--root", str(root), "--format", "markdown"])
    assert md.splitlines()[:2] == ["| dataset | episode_id |", "|---|---|"]
    code, _, err = run_cli(["query", sql, "--root", str(root), "--format", "xml"])
    assert "unknown --format 'xml'" in _line(code, err)


# 10. a lab's own dataset: draft a spec, check it, ingest with it; a query image out of the lake
def test_spec_init_drafts_a_spec_that_checks_and_ingests(fixtures_dir, tmp_path, prefect_harness):
    src, _ = _lab(fixtures_dir, tmp_path)
    out = tmp_path / "draft.yaml"
    code, _, err = run_cli(["spec", "init", "--source", str(src), "--hz", "10", "--out", str(out)])
    assert code == 0, err
    text = out.read_text()
    assert text.startswith("# A spec drafted") and "Confirm before use" in text and "name: my_lab_reach" in text
    assert run_cli(["spec", "check", "--source", str(src), "--spec", str(out)])[0] == 0
    code, out_json, err = run_cli(
        ["ingest", "--source", str(src), "--spec", str(out), "--root", str(tmp_path / "root"), "--json"]
    )
    assert code == 0 and json.loads(out_json)["datasets"]["my_lab_reach"]["episodes_ingested"] == 2, err
    code, _, err = run_cli(["spec", "init", "--source", str(src), "--out", str(out)])
    assert "exists" in _line(code, err)


def test_frames_export_writes_the_stored_bytes_and_never_into_the_lake(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "root"
    assert run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(root)])[0] == 0
    code, out, _ = run_cli(
        ["frames", "export", "--root", str(root), "--camera", "wrist", "--out", str(tmp_path / "f.jpg"), "--json"]
    )
    meta = json.loads(out)
    code, rows, _ = run_cli(
        [
            "query",
            f"SELECT jpeg FROM frames WHERE episode_id = '{meta['episode_id']}' AND step_id = {meta['step_id']} AND camera = 'wrist'",
            "--root",
            str(root),
            "--json",
        ]
    )
    import base64

    assert (tmp_path / "f.jpg").read_bytes() == base64.b64decode(json.loads(rows)[0]["jpeg"])
    code, _, err = run_cli(["frames", "export", "--root", str(root), "--out", str(root / "lake" / "data" / "x.png")])
    assert "inside the lake" in _line(code, err)


# minor ones
def test_the_package_version_and_the_quiet_sim(tmp_path):
    from importlib.metadata import version

    done = subprocess.run([sys.executable, "-m", "flows.cli", "--version"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == f"rtcache {version('rtcache')}"
    code = "from sim.scene import PandaScene; PandaScene(32).close()"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "pybullet build time" not in done.stderr + done.stdout, done.stderr


def test_long_errors_are_cut_at_a_word_boundary():
    from catalog.duck import _one_line as duck_line
    from flows.cli import MAX_ERROR_CHARS, one_line

    url = "https://duckdb.org/docs/stable/sql/functions/overview.html"
    long = "Binder Error: " + "word " * 60 + url + " and more " * 20
    for text, limit in ((duck_line(Exception(long)), 300), (one_line(Exception(long * 2)), MAX_ERROR_CHARS)):
        assert len(text) <= limit and text.endswith(" …")
        assert url in text or "https://" not in text  # a URL whole or not at all
    assert duck_line(Exception("Parser Error: syntax error at end of input\n\nLINE 1: SELECT\n        ^")) == (
        "Parser Error: syntax error at end of input"
    )
