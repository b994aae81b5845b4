"""The simulated Panda: scene, expert, demos through append, controllers, the evaluation protocol."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from schemas.errors import RTCacheError
from sim.scene import HAND_VIEWS, OBJECT_SPECS, OBJECTS, START_EE, VIEWS, Conditions, PandaScene, classify, expert_action


@pytest.fixture(scope="module")
def scene():
    s = PandaScene(64)
    yield s
    s.close()


def test_expert_reaches_every_object_at_every_demo_placement(scene):
    for obj in OBJECTS:
        for cond in Conditions.demo_grid(obj):
            ee = scene.reset(cond)
            goal = scene.goal()
            for _ in range(30):
                ee, stopped = scene.step(expert_action(ee, goal))
                assert not stopped
            assert classify(ee, goal, OBJECT_SPECS[obj].radius, False) == "success", (obj, cond.xy)


def test_nearest_demo_replay_ceiling_on_crafted_placements():
    """On a demo placement (or within the radius of one) a replay of that demo succeeds; at the
    centre of four demo placements, farther than the radius from each, no single demo's does."""
    from sim.conditions import nearest_demo_replay

    grid = Conditions.demo_grid("mug")
    (x0, y0), (x1, y1) = grid[0].xy, grid[4].xy
    r = OBJECT_SPECS["mug"].radius
    assert nearest_demo_replay(Conditions("mug", (x0, y0), yaw=1.0))
    assert nearest_demo_replay(Conditions("mug", (x0 + 0.9 * r, y0)))
    assert not nearest_demo_replay(Conditions("mug", (x0 - 1.1 * r, y0)))  # past the grid's corner
    mid = ((x0 + x1) / 2, (y0 + y1) / 2)
    assert np.hypot(mid[0] - x0, mid[1] - y0) > r and not nearest_demo_replay(Conditions("mug", mid))


def test_an_episode_ends_at_a_demo_goal_only_where_a_demo_ended(scene):
    """The expert run on a demo's placement ends at that demo's grasp point; run on the centre of
    four placements it ends there, 1.5 cm or more from every demo's: what the report's
    `ended_at_a_demo_goal` tells apart (replaying one demo to its end vs composing demos)."""
    from sim.conditions import DEMO_END_M, demo_goals, ends_at_a_demo_goal
    from sim.rollout import expert_path

    grid = Conditions.demo_grid("bowl")
    assert demo_goals("bowl").shape == (9, 3)
    assert ends_at_a_demo_goal("bowl", expert_path(scene, grid[3])[-1])
    mid = ((grid[0].xy[0] + grid[4].xy[0]) / 2, (grid[0].xy[1] + grid[4].xy[1]) / 2)
    final = expert_path(scene, Conditions("bowl", mid))[-1]
    assert np.linalg.norm(final[:2] - np.asarray(mid)) < DEMO_END_M and not ends_at_a_demo_goal("bowl", final)


def test_a_trial_is_reproducible_by_seed(scene):
    from sim.conditions import trial_conditions

    a, b = trial_conditions(3, "side", "mug", 1), trial_conditions(3, "side", "mug", 1)
    assert a == b and trial_conditions(4, "side", "mug", 1) != a
    imgs = []
    for cond in (a, b):
        scene.reset(cond)
        imgs.append([scene.render(v) for v in VIEWS])
    assert all(np.array_equal(x, y) for x, y in zip(*imgs))
    # test conditions differ from the demo grid
    grid = {c.xy for c in Conditions.demo_grid("mug")}
    assert a.xy not in grid and a.yaw != 0.0


def test_a_hand_view_is_compared_on_its_fixed_cameras_placements():
    from sim.conditions import trial_conditions

    for placement in ("uniform", "demo_spots"):
        for hand, view in HAND_VIEWS.items():
            assert trial_conditions(5, hand, "bowl", 2, placement) == trial_conditions(5, view.camera, "bowl", 2, placement)
    assert trial_conditions(5, "side", "bowl", 2) != trial_conditions(5, "front", "bowl", 2)


def test_hand_views_see_the_object_relative_to_the_hand(scene):
    """Hand and object moved by one offset: a hand view barely changes, its fixed camera changes more
    than when the hand alone moves (so a fixed view's nearest frame is the one with the arm where it is)."""
    from transforms.encoders import pixel_embed

    def frames(xy, hand):
        scene.reset(Conditions("mug", xy))
        for _ in range(20):
            scene.step(expert_action(scene.ee, START_EE + np.asarray(hand)))
        return {v: scene.render(v) for v in VIEWS}

    start = frames((0.55, -0.04), (0.10, -0.04, -0.12))
    both_moved = frames((0.61, 0.04), (0.16, 0.04, -0.12))
    hand_moved = frames((0.55, -0.04), (0.16, 0.04, -0.12))

    def distance(view, other):
        a, b = pixel_embed([start[view], other[view]])
        return 1.0 - float(a @ b)

    for hand, view in HAND_VIEWS.items():
        camera = view.camera
        assert distance(hand, both_moved) < 0.6 * distance(hand, hand_moved)
        assert distance(camera, both_moved) > distance(camera, hand_moved)
        assert distance(hand, both_moved) < 0.6 * distance(camera, both_moved)


def test_outcome_classification_on_crafted_end_states():
    goal, r = np.array([0.5, 0.0, 0.8]), 0.035
    assert classify(goal + [0.01, 0, 0], goal, r, False) == "success"
    assert classify(goal + [0.05, 0, 0], goal, r, False) == "near_miss"
    assert classify(goal + [0.2, 0, 0], goal, r, False) == "wrong_turn"
    assert classify(goal, goal, r, True) == "out_of_workspace"


def test_out_of_workspace_command_is_stopped_not_executed(scene):
    ee = scene.reset(Conditions("mug", (0.55, 0.0)))
    for _ in range(20):
        new, stopped = scene.step(np.array([0.0, 0.0, 0.04]))
        if stopped:
            break
        ee = new
    assert stopped and np.allclose(new, ee)


def test_decisions_run_numpy_blas_on_one_thread(scene):
    """Spinning OpenBLAS workers beside torch's OpenMP pool slowed every embedding after a retrieval
    ~8x; the rollout keeps every BLAS with threads of its own (numpy's) to one thread while it
    decides, and restores it after. One threaded by OpenMP (faiss's) keeps its count: limiting it
    sets the thread's OpenMP count, which faiss's search splits a query's lists over."""
    from threadpoolctl import ThreadpoolController

    from runtime.control import Decision
    from sim.rollout import rollout

    def blas_threads():
        infos = [i for i in ThreadpoolController().info() if i["user_api"] == "blas"]
        return [i["num_threads"] if i.get("threading_layer") == "openmp" else 1 for i in infos], [i["num_threads"] for i in infos]

    seen = []

    class Recorder:
        def decide(self, image, state=None):
            seen.append(blas_threads())
            actions = np.array([[0.01, 0.0, 0.0]]) if len(seen) < 3 else np.zeros((1, 3))
            return Decision(actions, {"embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0})

    limited, before = blas_threads()
    scene.reset(Conditions("mug", (0.55, 0.0)))
    r = rollout(scene, Recorder(), "front")
    assert r.decisions == 3 and seen and all(actual == limited for _, actual in seen)
    assert blas_threads()[1] == before


def test_completion_time_is_sim_seconds_plus_the_compute_of_decisions_up_to_success(scene):
    """A scripted controller replaying two expert steps a decision, each decision costing 5 ms: the
    completion time counts the steps to the first one inside the region at 10 Hz plus 5 ms for each
    decision made up to then, not the decisions after it."""
    from runtime.control import Decision
    from sim.rollout import run_episode
    from sim.scene import HZ

    cond = Conditions("mug", (0.55, 0.05))

    class TwoExpertSteps:
        name, horizon = "scripted", 2

        def decide(self, image, state=None):
            ee, goal, acts = scene.ee.copy(), scene.goal(), []
            for _ in range(2):
                acts.append(expert_action(ee, goal))
                ee = ee + acts[-1]
            return Decision(np.asarray(acts), {"embed": 4.0, "retrieve": 1.0, "fetch_snippet": 0.0})

    ep = run_episode(scene, TwoExpertSteps(), cond, "front", reference=np.zeros((1, 3)))
    goal, radius = np.asarray(ep.goal), OBJECT_SPECS["mug"].radius
    first = next(i for i, q in enumerate(ep.path) if np.linalg.norm(np.asarray(q) - goal) <= radius)
    assert ep.outcome == "success" and ep.decisions_to_success == -(-first // 2) < ep.decisions
    assert ep.sim_time_s == pytest.approx(first / HZ)
    assert ep.completion_time_s == pytest.approx(first / HZ + 0.005 * ep.decisions_to_success)


def test_bad_choices_are_clear_errors(tmp_path):
    from flows.evaluation.config import EvalConfig

    for kw, word in (({"views": ["top"]}, "view"), ({"objects": ["cup"]}, "object"), ({"controllers": ["bc"]}, "controller")):
        with pytest.raises(RTCacheError, match=f"unknown {word}"):
            EvalConfig(**kw).check()
    with pytest.raises(RTCacheError, match="zero-shot: no memory frames of the hand views"):
        EvalConfig(protocol="zero-shot", views=["wrist", "front_hand"]).check()
    EvalConfig(protocol="few-shot", views=list(VIEWS)).check()


def test_a_panda_written_for_a_removed_environment_is_not_reused(tmp_path, monkeypatch):
    """The low-poly URDF holds absolute mesh paths: one written for a venv since removed (another
    clone, a rebuilt environment) must not be what a later scene loads."""
    import shutil

    import pybullet_data

    from sim.scene import low_poly_panda_urdf

    monkeypatch.setenv("RTCACHE_SIM_ASSETS", str(tmp_path / "assets"))
    real = pybullet_data.getDataPath()
    old_env = tmp_path / "old_env"
    shutil.copytree(Path(real) / "franka_panda", old_env / "franka_panda")
    with monkeypatch.context() as m:
        m.setattr(pybullet_data, "getDataPath", lambda: str(old_env))
        stale = low_poly_panda_urdf()
    shutil.rmtree(old_env)
    fresh = low_poly_panda_urdf()
    assert fresh != stale and str(old_env) not in Path(fresh).read_text()
    s = PandaScene(32)
    s.close()


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory, prefect_harness):
    """A memory prepared by the evaluation itself: background fixtures (build), demos (append)."""
    from flows.evaluation.memory import prepare_memory

    root = str(tmp_path_factory.mktemp("sim") / "root")
    prep = prepare_memory(root, "pixels", None, image_size=64, background_episodes=1)
    return root, prep


def test_demos_round_trip_through_append_into_search(sim_root):
    from catalog.duck import query
    from runtime.memory import Memory
    from sim.demos import DEMO_DATASET

    root, prep = sim_root
    assert prep["steps"][-1].startswith("recorded the expert demos")
    d = query(root, f"SELECT count(*) AS episodes FROM episodes WHERE dataset = '{DEMO_DATASET}'").to_pylist()[0]
    assert d["episodes"] == 27
    cams = query(root, f"SELECT DISTINCT camera FROM frames WHERE dataset = '{DEMO_DATASET}' ORDER BY 1").to_pylist()
    assert [c["camera"] for c in cams] == sorted(VIEWS)
    row = query(
        root,
        f"""SELECT episode_id, step_id, vector FROM embeddings WHERE dataset = '{DEMO_DATASET}'
                          AND camera = 'side' ORDER BY episode_id, step_id LIMIT 1""",
    ).to_pylist()[0]
    hits, _ = Memory.open(root, "pixels").search(np.asarray(row["vector"], np.float32), k=3, m=2, camera="side")
    assert hits[0].dataset == DEMO_DATASET and hits[0].score > 0.999


def test_tiny_protocol_runs_and_its_json_has_every_key(sim_root, tmp_path, capsys):
    from flows.cli import main as rtcache

    root, _ = sim_root
    out = tmp_path / "report"
    argv = [
        "eval",
        "--root",
        root,
        "--encoder",
        "pixels",
        "--views",
        "front",
        "--objects",
        "mug",
        "--trials",
        "2",
        "--horizons",
        "3",
        "--image-size",
        "64",
        "--out",
        str(out),
        "--json",
    ]
    assert rtcache(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"protocol", "seed", "encoder", "rows"} <= set(doc) and doc["protocol"] == "few-shot"
    keys = {"controller", "horizon", "view", "object", "trials", "success_rate", "median_time_s", "outcomes"}
    for r in doc["rows"]:
        assert keys <= set(r) and set(r["outcomes"]) == {"success", "near_miss", "wrong_turn", "out_of_workspace", "abstained"}
        assert sum(r["outcomes"].values()) == r["trials"]
        ended = r["ended_at_a_demo_goal"] * r["trials"]  # a share of whole episodes
        assert 0.0 <= r["ended_at_a_demo_goal"] <= 1.0 and abs(ended - round(ended)) < 1e-3 * r["trials"]
    assert {(r["controller"], r["horizon"]) for r in doc["rows"]} == {("rtcache", 3), ("vinn", 1)}
    assert {(r["view"], r["object"]) for r in doc["rows"]} >= {("front", "mug"), ("all", "all")}
    for f in ("outcome_matrix.png", "completion_times.png", "paths_3d.png", "retrieved_front.png", "report.md"):
        assert (out / f).stat().st_size > 0, f
    ceiling = {(r["view"], r["object"]): r for r in doc["nearest_demo_replay"]}
    assert set(ceiling) == {("front", "mug"), ("front", "all"), ("all", "mug"), ("all", "all")}
    assert ceiling["all", "all"]["trials"] == 2 and 0 <= ceiling["all", "all"]["success_rate"] <= 1
    assert (
        "nearest-demo replay" in (out / "report.md").read_text() and "ended at a demo's goal" in (out / "report.md").read_text()
    )
    assert rtcache(argv[:-3]) == 0  # the human-readable table ends with the ceiling
    assert f"nearest-demo replay ceiling: front {ceiling['front', 'all']['success_rate']:.2f}" in capsys.readouterr().out
    # zero-shot hides the demos: RT-Cache must act from background data alone
    assert doc["config"]["router"] == "subcentroid" and doc["config"]["horizons"] == [3]
    # (with the paper's centroid router: every option reaches the flow)
    assert rtcache([*argv[:-3], "--protocol", "zero-shot", "--controllers", "rtcache", "--router", "centroid", "--json"]) == 0
    zero = json.loads(capsys.readouterr().out)
    assert all(r["controller"] == "rtcache" for r in zero["rows"])
    assert zero["config"]["router"] == "centroid" and "nearest_demo_replay" not in zero
    # every rate carries its 95% Wilson interval, and the report compares RT-Cache with VINN by them
    for r in doc["rows"] + doc["nearest_demo_replay"]:
        low, high = r["ci95"]
        assert 0.0 <= low <= r["success_rate"] <= high <= 1.0
    assert [c["view"] for c in doc["comparisons"]] == ["front", "all"]
    assert all(isinstance(c["intervals_overlap"], bool) for c in doc["comparisons"])
    assert (out / "success_rates.png").stat().st_size > 0 and "[95% CI]" in (out / "report.md").read_text()


def test_behavior_retrieval_trains_once_per_memory_version_and_joins_the_comparison(sim_root, tmp_path, capsys):
    from flows.cli import main as rtcache
    from flows.evaluation.config import EvalConfig

    root, _ = sim_root
    out = tmp_path / "report"
    argv = ["eval", "--root", root, "--encoder", "pixels", "--views", "front", "--objects", "mug", "--trials", "2"]
    argv += ["--horizons", "1,3", "--image-size", "64", "--controllers", "rtcache,vinn,br", "--out", str(out), "--json"]
    assert rtcache(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {(r["controller"], r["horizon"]) for r in doc["rows"]} == {
        ("rtcache", 1),
        ("rtcache", 3),
        ("vinn", 1),
        ("br", 1),
        ("br", 3),
    }
    budget = {b["controller"]: b for b in doc["budget"]}
    assert budget["rtcache"]["gradient_updates"] == budget["vinn"]["gradient_updates"] == 0
    br = budget["br"]
    assert br["gradient_updates"] > 0 and br["parameters"] > 0 and br["train_wall_s"] > 0 and not br["cached"]
    policy = next(Path(root, "sim", "br", doc["memory_version"], "pixels").glob("front-*/policy.npz"))
    assert (
        br["bytes_on_disk"] == policy.stat().st_size and budget["rtcache"]["bytes_on_disk"] > budget["vinn"]["bytes_on_disk"] > 0
    )
    assert all(b["decision_ms"] > 0 for b in doc["budget"])
    assert {"br", "br_ci95", "br_horizon", "br_intervals_overlap"} <= set(doc["comparisons"][0])
    report = (out / "report.md").read_text()
    assert "| BR |" in report and "gradient updates" in report
    # a rerun on the same memory loads the cached policy: same figures, no training
    assert rtcache(argv) == 0
    again = json.loads(capsys.readouterr().out)
    assert {b["controller"]: b for b in again["budget"]}["br"]["cached"]

    def paths(rows):  # what the controllers did (timings differ from run to run)
        return [(r["controller"], r["horizon"], r["outcomes"], r["mean_path_length_m"], r["mean_deviation_m"]) for r in rows]

    assert paths(again["rows"]) == paths(doc["rows"])
    with pytest.raises(RTCacheError, match="horizons 1 to 5"):
        EvalConfig(controllers=["br"], horizons=[8]).check()


def test_the_fallback_abstains_where_the_memory_holds_nothing_close(sim_root, capsys):
    """Zero-shot (the sim's datasets hidden) with --fallback stop: every episode hands over at its
    first decision, the arm unmoved; few-shot (the demos retrievable) acts as without it."""
    from flows.cli import main as rtcache
    from flows.evaluation.config import EvalConfig

    root, _ = sim_root
    argv = ["eval", "--root", root, "--encoder", "pixels", "--views", "front", "--objects", "mug,bowl", "--trials", "2"]
    argv += ["--horizons", "3", "--image-size", "64", "--controllers", "rtcache", "--json"]
    assert rtcache([*argv, "--protocol", "zero-shot", "--fallback", "stop"]) == 0
    zero = json.loads(capsys.readouterr().out)
    total = next(r for r in zero["rows"] if r["view"] == "all" and r["object"] == "all")
    assert total["outcomes"]["abstained"] == total["trials"] == 4 and total["mean_decisions"] == 1.0
    assert total["mean_path_length_m"] == 0.0
    assert rtcache([*argv, "--protocol", "few-shot"]) == 0
    plain = json.loads(capsys.readouterr().out)["rows"]
    assert rtcache([*argv, "--protocol", "few-shot", "--fallback", "stop"]) == 0
    fell = json.loads(capsys.readouterr().out)["rows"]
    assert [(r["outcomes"], r["mean_path_length_m"]) for r in fell] == [(r["outcomes"], r["mean_path_length_m"]) for r in plain]
    with pytest.raises(RTCacheError, match="zero-shot hides the demos"):
        EvalConfig(protocol="zero-shot", views=["wrist"], fallback="vinn").check()


def test_paper_protocol_and_the_image_state_key_run_end_to_end(sim_root, tmp_path, capsys):
    """--protocol paper puts each test object near a demo's spot (so the one-demo ceiling is 1);
    --key image+state ranks by the end-effector position too, and the strip shows that distance."""
    from flows.cli import main as rtcache

    root, _ = sim_root
    out = tmp_path / "report"
    argv = [
        "eval",
        "--root",
        root,
        "--encoder",
        "pixels",
        "--views",
        "side,side_hand",
        "--objects",
        "bowl",
        "--trials",
        "3",
        "--horizons",
        "3",
        "--image-size",
        "64",
        "--protocol",
        "paper",
        "--key",
        "image+state",
        "--out",
        str(out),
        "--json",
    ]
    assert rtcache(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["protocol"] == "paper" and doc["config"]["key"] == "image+state"
    ceiling = {(r["view"], r["object"]): r["success_rate"] for r in doc["nearest_demo_replay"]}
    assert ceiling["all", "all"] == ceiling["side_hand", "all"] == 1.0  # a hand view: its camera's placements
    assert {r["view"] for r in doc["rows"]} == {"side", "side_hand", "all"}
    assert (out / "retrieved_side.png").stat().st_size > 0 and (out / "retrieved_side_hand.png").stat().st_size > 0


def test_paper_placements_are_the_demo_spots_a_few_cm_off_each_spot_before_any_twice():
    from sim.conditions import SPOT_OFFSET_M, trial_conditions

    spots = [c.xy for c in Conditions.demo_grid("mug")]
    drawn = [trial_conditions(3, "side", "mug", t, "demo_spots") for t in range(len(spots))]
    nearest = [min(range(len(spots)), key=lambda i, c=c: np.linalg.norm(np.subtract(c.xy, spots[i]))) for c in drawn]
    assert sorted(nearest) == list(range(len(spots)))  # every spot once
    for c, i in zip(drawn, nearest):
        assert np.all(np.abs(np.subtract(c.xy, spots[i])) <= SPOT_OFFSET_M + 1e-9) and c.jitter
    assert trial_conditions(3, "side", "mug", 4, "demo_spots") == trial_conditions(3, "side", "mug", 4, "demo_spots")
    with pytest.raises(ValueError, match="unknown placement"):
        trial_conditions(3, "side", "mug", 0, "grid")


def test_the_demos_keep_their_end_effector_positions_for_the_state_key(sim_root):
    from catalog.duck import query
    from runtime.records import LakeRecordStore
    from sim.demos import DEMO_DATASET

    root, _ = sim_root
    row = query(
        root, f"SELECT episode_id, step_id, state FROM steps WHERE dataset = '{DEMO_DATASET}' AND step_id = 0 LIMIT 1"
    ).to_pylist()[0]
    assert row["state"] is not None and len(row["state"]) == 3
    np.testing.assert_allclose(row["state"], START_EE, atol=2e-3)  # every demo starts at the start pose (IK: < 1 mm off)
    np.testing.assert_allclose(LakeRecordStore(root).state(DEMO_DATASET, row["episode_id"], 0), row["state"], atol=1e-6)
    other = query(root, f"SELECT dataset, episode_id FROM steps WHERE dataset <> '{DEMO_DATASET}' LIMIT 1").to_pylist()[0]
    assert LakeRecordStore(root).state(other["dataset"], other["episode_id"], 0) is None  # fixtures record none


def test_sim_command_records_and_reports(sim_root, tmp_path, capsys):
    from flows.cli import main as rtcache

    root, _ = sim_root
    gif = tmp_path / "ep.gif"
    assert (
        rtcache(
            [
                "sim",
                "--root",
                root,
                "--encoder",
                "pixels",
                "--view",
                "wrist",
                "--object",
                "bowl",
                "--image-size",
                "64",
                "--record",
                str(gif),
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    assert r["outcome"] in {"success", "near_miss", "wrong_turn", "out_of_workspace"} and gif.stat().st_size > 0
    # the same seeded episode as H.264 MP4: one video frame per executed action, at the control rate
    import imageio_ffmpeg

    mp4 = tmp_path / "ep.mp4"
    assert (
        rtcache(
            [
                "sim",
                "--root",
                root,
                "--encoder",
                "pixels",
                "--view",
                "wrist",
                "--object",
                "bowl",
                "--image-size",
                "64",
                "--horizon",
                "3",
                "--record",
                str(mp4),
                "--json",
            ]
        )
        == 0
    )
    r3 = json.loads(capsys.readouterr().out)
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8) for f in reader]
    assert meta["size"] == (64, 64) and meta["fps"] == 10 and meta["codec"] == "h264"
    assert len(frames) == 3 * r3["decisions"] and frames[0].size == 64 * 64 * 3
    assert rtcache(["sim", "--root", root, "--encoder", "pixels", "--record", str(tmp_path / "ep.avi")]) == 2
    assert "--record writes .gif or .mp4, not .avi" in capsys.readouterr().err
    assert rtcache(["sim", "--root", root, "--encoder", "pixels", "--view", "top"]) == 2
    assert "unknown view 'top'" in capsys.readouterr().err
    assert rtcache(["sim", "--root", str(tmp_path / "empty"), "--encoder", "pixels"]) == 2
    assert "no such folder (no lake here)" in capsys.readouterr().err


def test_recording_refuses_what_it_cannot_write(tmp_path):
    from sim.recording import write_recording

    frame = np.zeros((32, 32, 3), np.uint8)
    (tmp_path / "taken.mp4").mkdir()
    for path, why in (
        (tmp_path / "taken.mp4", "is a folder"),
        (tmp_path / "no" / "ep.mp4", "does not exist"),
        (tmp_path / "ep.webm", "writes .gif or .mp4"),
    ):
        with pytest.raises(RTCacheError, match=why):
            write_recording(str(path), [frame])
    with pytest.raises(RTCacheError, match="no frames"):
        write_recording(str(tmp_path / "ep.gif"), [])
    write_recording(str(tmp_path / "ep.mp4"), [frame, frame + 200], 2)
    assert (tmp_path / "ep.mp4").stat().st_size > 0


def test_expert_push_is_reproducible_and_reaches_the_target():
    from sim.push import PushConditions, expert_push_actions, in_fresh_push_scene

    runs = [in_fresh_push_scene(64, lambda s: (expert_push_actions(s, PushConditions())[2][-1], s.block_xy())) for _ in range(2)]
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert np.linalg.norm(runs[0][1] - np.asarray(PushConditions().target_xy)) < 0.01


def test_single_episode_anchoring_moves_the_block_after_the_append(sim_root, capsys):
    from flows.cli import main as rtcache

    root, _ = sim_root
    assert (
        rtcache(
            ["anchor", "--root", root, "--encoder", "pixels", "--views", "front", "--trials", "1", "--image-size", "64", "--json"]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    by = {s["phase"]: s for s in r["summary"] if s["view"] == "all"}
    assert set(by) == {"before", "after"} and all(s["trials"] == 1 for s in by.values())
    assert by["after"]["median_block_to_target_m"] < by["before"]["median_block_to_target_m"]
    from catalog.duck import query

    assert query(root, "SELECT count(*) AS n FROM episodes WHERE dataset = 'sim_panda_push'").to_pylist() == [{"n": 1}]
    # zero-shot hides every dataset of the sim scene, the appended push included: a push frame as
    # the query finds itself few-shot and nothing of the scene zero-shot
    import numpy as np

    from flows.evaluation.config import EvalConfig
    from flows.evaluation.memory import load_runtime

    row = query(
        root,
        "SELECT vector FROM embeddings WHERE dataset = 'sim_panda_push' AND encoder = 'pixels' "
        "AND camera = 'front' ORDER BY step_id LIMIT 1",
    ).to_pylist()[0]
    q = np.asarray(row["vector"], np.float32)
    for protocol, expect_scene in (("few-shot", True), ("zero-shot", False)):
        memory = load_runtime(root, EvalConfig(protocol=protocol, encoder="pixels"))[0]
        hits, _ = memory.search(q, k=5, mode="filtered", camera="front")
        assert any(h.dataset.startswith("sim_panda_") for h in hits) == expect_scene, protocol
