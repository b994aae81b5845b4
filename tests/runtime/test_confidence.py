"""The calibrated confidence (runtime/confidence.py, lake/ann.py calibration_scores) and the
fallback path of the RT-Cache controller, on crafted memories whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from lake.ann import calibration_scores
from runtime.confidence import Confidence, margin, p_value, roc_auc
from runtime.memory import Block, Memory


def _unit(x):
    x = np.asarray(x, np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_calibration_is_each_frames_best_score_in_another_episode():
    rng = np.random.default_rng(0)
    vectors = _unit(rng.normal(size=(40, 16)))
    episodes = [f"e{i // 10}" for i in range(40)]  # 4 episodes of 10 frames
    got = calibration_scores(vectors, episodes, queries=1000, seed=0)  # more queries than rows: every row once
    sims = vectors @ vectors.T
    same = np.equal.outer(np.array(episodes), np.array(episodes))
    expected = np.sort(np.where(same, -np.inf, sims).max(axis=1))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # a seeded draw of fewer queries: reproducible, and a subset of the same values
    few = calibration_scores(vectors, episodes, queries=8, seed=3)
    assert len(few) == 8 and np.array_equal(few, calibration_scores(vectors, episodes, queries=8, seed=3))
    assert all(np.isclose(expected, v, rtol=1e-5).any() for v in few)
    # one episode: no held-out episode to calibrate with
    assert len(calibration_scores(vectors, ["only"] * 40, queries=8, seed=0)) == 0


def test_margin_and_p_value_on_known_calibration():
    cal = np.sort(np.asarray([0.80, 0.85, 0.90, 0.92, 0.95], np.float32))
    assert margin(cal, 0.90) == pytest.approx(1.0)  # the median
    assert margin(cal, 0.80) == pytest.approx(0.0, abs=1e-5)  # the worst held-out frame (float32 calibration)
    assert margin(cal, 0.70) == pytest.approx(-1.0)  # one (median - lowest) below it
    assert p_value(cal, 0.70) == pytest.approx(1 / 6) and p_value(cal, 0.91) == pytest.approx(4 / 6)
    assert margin(None, 0.9) is None and p_value(np.zeros(0), 0.9) is None
    # identical held-out scores: the spread floor keeps the margin finite
    assert margin(np.full(4, 0.9, np.float32), 0.899) == pytest.approx(-1.0, rel=1e-3)
    low = Confidence(0.7, -1.5, 1 / 6, 0.0, -1.0, "d", "c")
    assert not low.above and Confidence(0.9, -0.5, 0.5, 0.0, -1.0, "d", "c").above
    assert not Confidence(0.99, None, None, 0.0, -1.0, "d", "c").above  # uncalibrated: never confident
    assert low.to_json()["above"] is False


def test_roc_auc_counts_ties_half():
    assert roc_auc([3, 4], [1, 2]) == 1.0 and roc_auc([1, 2], [3, 4]) == 0.0
    assert roc_auc([1, 2], [1, 2]) == 0.5 and roc_auc([], [1]) is None


class _Records:
    """Step records of the crafted memory: every step moves +1 cm in x."""

    def actions(self, dataset, episode_id, start, n):
        return np.tile(np.asarray([0.01, 0, 0, 0, 0, 0, 1.0]), (n, 1))

    def state(self, dataset, episode_id, step_id):
        return None


class _Encoder:
    def __init__(self, vector):
        self.vector = vector

    def embed(self, images):
        return np.asarray([self.vector], np.float32)


def _memory():
    rng = np.random.default_rng(1)
    centre = _unit(rng.normal(size=32))
    vectors = _unit(centre + 0.05 * rng.normal(size=(60, 32)))  # a tight dataset: held-out frames score high
    block = Block("lab", "wrist", [f"e{i // 12}" for i in range(60)], np.arange(60) % 12, vectors)
    return Memory.from_blocks("synthetic", [block], [block]), centre


@pytest.mark.parametrize("fallback, actions", [("stop", 0), ("hold", 1)])
def test_a_query_unlike_the_memory_abstains_and_one_like_it_acts(fallback, actions):
    from runtime.control import RTCacheController
    from runtime.search import SearchParams

    memory, centre = _memory()
    params = SearchParams(k=4, m=1, n=3, camera="wrist")
    near = RTCacheController(memory, _Records(), _Encoder(centre), params, fallback=fallback).decide(
        np.zeros((8, 8, 3), np.uint8)
    )
    assert not near.abstained and near.confidence["above"] and near.confidence["margin"] > 0
    assert near.actions.shape == (3, 3)
    other = np.zeros(32, np.float32)
    other[np.argmin(np.abs(centre))] = 1.0  # nearly orthogonal to every stored frame
    far = RTCacheController(memory, _Records(), _Encoder(other), params, fallback=fallback).decide(np.zeros((8, 8, 3), np.uint8))
    assert far.abstained and not far.confidence["above"] and far.confidence["margin"] < -1.0
    assert far.actions.shape == (actions, 3) and not far.actions.any()
    # without a fallback (the default) the same query acts on its retrieval, confidence reported
    acted = RTCacheController(memory, _Records(), _Encoder(other), params).decide(np.zeros((8, 8, 3), np.uint8))
    assert not acted.abstained and acted.actions.shape == (3, 3) and acted.confidence["margin"] < -1.0


def test_an_abstention_ends_the_episode_as_abstained():
    from runtime.decisions import Decision
    from sim.rollout import rollout

    class Abstains:
        name, horizon = "rtcache", 3

        def decide(self, image, state=None):
            return Decision(
                np.zeros((0, 3)), {"embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0}, [], {"margin": -5.0}, abstained=True
            )

    class Scene:
        ee = np.zeros(3)

        def render(self, view):
            return np.zeros((8, 8, 3), np.uint8)

        def step(self, action):  # never reached: the first decision abstains
            raise AssertionError("an abstaining controller moved the arm")

    result = rollout(Scene(), Abstains(), "wrist")
    assert result.abstained and result.steps == 0 and result.decisions == 1 and result.confidences == [{"margin": -5.0}]
