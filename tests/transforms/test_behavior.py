"""The Behavior Retrieval baseline's training (transforms/behavior.py) and its numpy policy
(runtime/behavior.py): bit-reproducible per seed, retrieval by latent distance, a policy that learns."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from runtime.behavior import BCPolicy
from transforms.behavior import BRParams, BRTrainingSet, retrieve, train_behavior_retrieval

SMALL = BRParams(latent=4, vae_epochs=5, bc_epochs=40, hidden=32, batch=16, horizon=2, chunk=2)


def _data(seed: int = 0) -> BRTrainingSet:
    """Demos whose next translation is a fixed linear function of (embedding, position); a prior of noise."""
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(19, 6)) * 0.3

    def part(n, noise):
        inputs = rng.normal(size=(n, 19)).astype(np.float32)
        inputs[:, :16] /= np.linalg.norm(inputs[:, :16], axis=1, keepdims=True)  # embeddings are unit vectors
        targets = (inputs @ mix + noise * rng.normal(size=(n, 6))).astype(np.float32)
        pairs = np.concatenate([inputs[:, 16:], targets[:, :6]], axis=1).astype(np.float32)
        return pairs, inputs, targets

    return BRTrainingSet(*part(64, 0.0), *part(128, 3.0))


def test_training_is_bit_reproducible_per_seed_and_differs_across_seeds():
    data = _data()
    first, budget = train_behavior_retrieval(data, SMALL)
    again, _ = train_behavior_retrieval(data, SMALL)
    assert all(np.array_equal(w, w2) and np.array_equal(b, b2) for (w, b), (w2, b2) in zip(first, again))
    other, _ = train_behavior_retrieval(data, replace(SMALL, seed=1))
    assert not np.array_equal(first[0][0], other[0][0])
    assert budget["gradient_updates"] == budget["vae_updates"] + budget["bc_updates"] > 0
    assert budget["retrieved_samples"] == round(SMALL.retrieved_fraction * 128) and budget["demo_samples"] == 64
    assert budget["policy_parameters"] == sum(w.size + b.size for w, b in first)


def test_the_policy_learns_the_demos_mapping_and_survives_its_file(tmp_path):
    data = _data()
    layers, _ = train_behavior_retrieval(data, replace(SMALL, bc_epochs=200, retrieved_fraction=0.0))
    policy = BCPolicy(layers, np.zeros(3), 1.0, 1.0, SMALL.horizon)
    x = data.demo_inputs

    def predict(p):
        return np.stack([p.act(x[i, :16], x[i, 16:]).reshape(-1) for i in range(len(x))])

    direct = x
    for i, (w, b) in enumerate(layers):
        direct = direct @ w.T + b
        direct = np.maximum(direct, 0) if i < len(layers) - 1 else direct
    np.testing.assert_allclose(predict(policy), direct, rtol=1e-4, atol=1e-5)  # numpy runs the trained network
    # it learned the demos' mapping: its error is a small part of the targets' spread
    assert np.mean((direct - data.demo_targets) ** 2) < 0.2 * np.var(data.demo_targets)
    policy.save(tmp_path / "policy.npz")
    loaded = BCPolicy.load(tmp_path / "policy.npz")
    np.testing.assert_array_equal(predict(loaded), predict(policy))
    assert loaded.horizon == SMALL.horizon and loaded.parameters == policy.parameters


def test_retrieval_keeps_the_prior_rows_nearest_any_demo():
    demo = np.asarray([[0.0, 0.0], [10.0, 10.0]])
    prior = np.asarray([[9.0, 9.0], [5.0, 5.0], [0.5, 0.0], [-4.0, 0.0]])
    assert retrieve(prior, demo, 0.5).tolist() == [0, 2]  # in row order
    assert retrieve(prior, demo, 0.0).tolist() == [] and retrieve(prior, demo, 1.0).tolist() == [0, 1, 2, 3]
