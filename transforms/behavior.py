"""Behavior Retrieval (Du et al. 2023), the training half: a beta-VAE over (state, action-chunk)
pairs gives a behaviour similarity space; the prior samples nearest the task demos in it are
retrieved (a fraction of the prior set); a behaviour-cloning policy is trained on the demos plus the
retrieved samples (the retrieved part weighted). At deployment the policy acts alone, with no
retrieval in the loop (runtime/behavior.py runs it, in numpy).

Inputs are arrays (flows/evaluation/behavior.py reads them from the lake):
- `pairs`: [n, 3 + 3 * chunk] the end-effector position relative to the episode's start, over
  POSITION_SCALE, then the next `chunk` translations over ACTION_SCALE (zeros past the episode end);
- `inputs`: [n, dim + 3] the frame's embedding (unit norm, the same frozen encoder as the other
  controllers) and the same relative position; `targets`: [n, 3 * horizon] the next translations.

Seeded and single-threaded (torch's own generator for initialisation and shuffling, one intra-op
thread while training): the same inputs and params give bit-identical weights."""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from schemas.defaults import BR_HORIZON

POSITION_SCALE = 0.1  # metres: positions enter the networks in tenths of a metre
ACTION_SCALE = 0.04  # metres: a translation step (the sim clips at 4 cm)


@dataclass(frozen=True)
class BRParams:
    """The few hyper-parameters (tuned on the tuning seed only: README) and the fixed ones."""

    beta: float = 0.5  # weight of the KL term of the beta-VAE
    latent: int = 4  # tuned on seed 100 (README): 2, 4, 8, 16 tried
    retrieved_fraction: float = 0.25  # of the prior set (the paper: 25%)
    prior_weight: float = 0.5  # the retrieved samples' weight in the BC loss (the demos': 1)
    bc_epochs: int = 150
    vae_epochs: int = 60
    chunk: int = 4  # translations in a VAE pair
    horizon: int = BR_HORIZON  # translations the policy predicts per decision
    hidden: int = 256
    batch: int = 64
    lr: float = 1e-3
    seed: int = 0

    def key(self) -> str:
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


@contextlib.contextmanager
def _deterministic(seed: int):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    try:
        yield torch.Generator().manual_seed(seed)
    finally:
        torch.set_num_threads(threads)


def _mlp(sizes: list[int]):
    import torch.nn as nn

    layers: list = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _batches(n: int, batch: int, generator):
    import torch

    order = torch.randperm(n, generator=generator)
    return [order[i : i + batch] for i in range(0, n, batch)]


def train_vae(pairs: np.ndarray, params: BRParams) -> tuple[Any, int, int]:
    """The beta-VAE's encoder (mean head) over `pairs`, the gradient updates it took and the
    parameters it trained (encoder and decoder)."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(pairs, np.float32))
    updates = 0
    with _deterministic(params.seed) as gen:  # the initialisation too is drawn from the seeded generator
        encoder = _mlp([x.shape[1], 128, 128, 2 * params.latent])
        decoder = _mlp([params.latent, 128, 128, x.shape[1]])
        opt = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=params.lr)
        for _ in range(params.vae_epochs):
            for idx in _batches(len(x), params.batch, gen):
                mu, logvar = encoder(x[idx]).chunk(2, dim=1)
                z = mu + torch.randn(mu.shape, generator=gen) * torch.exp(0.5 * logvar)
                recon = ((decoder(z) - x[idx]) ** 2).sum(1).mean()
                kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(1)).mean()
                loss = recon + params.beta * kl
                opt.zero_grad()
                loss.backward()
                opt.step()
                updates += 1
    return encoder, updates, sum(p.numel() for p in [*encoder.parameters(), *decoder.parameters()])


def latents(encoder, pairs: np.ndarray) -> np.ndarray:
    import torch

    with torch.no_grad():
        mu, _ = encoder(torch.from_numpy(np.ascontiguousarray(pairs, np.float32))).chunk(2, dim=1)
    return mu.numpy()


def retrieve(prior_z: np.ndarray, demo_z: np.ndarray, fraction: float) -> np.ndarray:
    """Rows of the prior nearest the demos in the latent space (each scored by its distance to the
    closest demo sample), the best `fraction` of the prior, in row order."""
    keep = int(round(fraction * len(prior_z)))
    if keep == 0 or len(demo_z) == 0:
        return np.zeros(0, np.int64)
    d2 = (prior_z**2).sum(1)[:, None] - 2 * prior_z @ demo_z.T + (demo_z**2).sum(1)[None, :]
    nearest = d2.min(axis=1)
    return np.sort(np.argsort(nearest, kind="stable")[:keep])


def train_bc(inputs: np.ndarray, targets: np.ndarray, weights: np.ndarray, params: BRParams) -> tuple[Any, int]:
    """An MLP from (embedding, position) to the next translations, by weighted mean squared error."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(inputs, np.float32))
    y = torch.from_numpy(np.ascontiguousarray(targets, np.float32))
    w = torch.from_numpy(np.ascontiguousarray(weights, np.float32))
    updates = 0
    with _deterministic(params.seed + 1) as gen:
        policy = _mlp([x.shape[1], params.hidden, params.hidden, y.shape[1]])
        opt = torch.optim.Adam(policy.parameters(), lr=params.lr)
        for _ in range(params.bc_epochs):
            for idx in _batches(len(x), params.batch, gen):
                err = ((policy(x[idx]) - y[idx]) ** 2).sum(1)
                loss = (w[idx] * err).sum() / w[idx].sum()
                opt.zero_grad()
                loss.backward()
                opt.step()
                updates += 1
    return policy, updates


def layers_of(module) -> list[tuple[np.ndarray, np.ndarray]]:
    """A Sequential's Linear layers as (weight, bias) float32 arrays (what runtime/behavior.py runs)."""
    import torch.nn as nn

    return [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy()) for m in module if isinstance(m, nn.Linear)]


@dataclass
class BRTrainingSet:
    demo_pairs: np.ndarray
    demo_inputs: np.ndarray
    demo_targets: np.ndarray
    prior_pairs: np.ndarray
    prior_inputs: np.ndarray
    prior_targets: np.ndarray


def train_behavior_retrieval(data: BRTrainingSet, params: BRParams) -> tuple[list, dict[str, Any]]:
    """The whole recipe: VAE -> retrieve -> BC. Returns the policy's layers and what it cost."""
    started = time.perf_counter()
    vae, vae_updates, vae_params = train_vae(np.concatenate([data.prior_pairs, data.demo_pairs]), params)
    picked = retrieve(latents(vae, data.prior_pairs), latents(vae, data.demo_pairs), params.retrieved_fraction)
    inputs = np.concatenate([data.demo_inputs, data.prior_inputs[picked]])
    targets = np.concatenate([data.demo_targets, data.prior_targets[picked]])
    weights = np.concatenate([np.ones(len(data.demo_inputs)), np.full(len(picked), params.prior_weight)])
    policy, bc_updates = train_bc(inputs, targets, weights, params)
    layers = layers_of(policy)
    return layers, {
        "gradient_updates": vae_updates + bc_updates,
        "vae_updates": vae_updates,
        "bc_updates": bc_updates,
        "train_wall_s": round(time.perf_counter() - started, 3),
        "policy_parameters": int(sum(w.size + b.size for w, b in layers)),
        "vae_parameters": int(vae_params),
        "demo_samples": int(len(data.demo_inputs)),
        "prior_samples": int(len(data.prior_inputs)),
        "retrieved_samples": int(len(picked)),
    }
