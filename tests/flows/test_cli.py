"""The CLI's JSON documents for fixtures, models, embed and index (in-process, same code as users run)."""

from __future__ import annotations

import json

from conftest import builder

from flows.cli import main as rtcache


def test_fixtures_and_models_print_one_json_document(tmp_path, capsys):
    assert (
        rtcache(
            [
                "fixtures",
                "--out",
                str(tmp_path / "fx"),
                "--datasets",
                "jaco_play",
                "--episodes",
                "1",
                "--image-size",
                "16",
                "--json",
            ]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert list(doc["datasets"]) == ["jaco_play"]
    assert rtcache(["fixtures", "--out", str(tmp_path / "fx2"), "--datasets", "nope", "--json"]) == 2
    assert "unknown fixture dataset 'nope'" in capsys.readouterr().err
    assert rtcache(["models", "init-tiny", "--out", str(tmp_path / "m"), "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out)["models"]) == {
        "facebook/dinov2-large",
        "google/siglip-so400m-patch14-384",
        "openai/clip-vit-base-patch32",
    }


def test_embed_and_index_commands(fixtures_dir, prefect_harness, tmp_path, capsys):
    from transforms.encoders import write_tiny_models

    models = tmp_path / "models"
    write_tiny_models(models)
    root = str(tmp_path / "root")
    assert rtcache(["ingest", "--source", str(builder(fixtures_dir, "jaco_play")), "--root", root, "--json"]) == 0
    capsys.readouterr()
    assert rtcache(["embed", "--encoder", "clip", "--model-dir", str(models), "--root", root, "--json"]) == 0
    e = json.loads(capsys.readouterr().out)
    assert e["dim"] == 512 and e["frames_embedded"] > 0 and e["tiny_random_weights"]
    assert (
        rtcache(
            [
                "index",
                "--encoder",
                "clip",
                "--sample-size",
                "5",
                "--sampling",
                "cluster",
                "--clusters",
                "3",
                "--root",
                root,
                "--json",
            ]
        )
        == 0
    )
    i = json.loads(capsys.readouterr().out)
    assert i["datasets"]["jaco_play"]["front"]["rows"] == 5 and i["built_from"] == e["version"]
    assert rtcache(["embed", "--encoder", "dinov2-siglip", "--model-dir", str(tmp_path / "none"), "--root", root]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model weights for facebook/dinov2-large not found" in err[0]
