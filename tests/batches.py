"""Synthetic update batches shared by the update and sharding tests: prompts with one image each, G random
responses, fixed advantages (no sampler, no dataset)."""

from __future__ import annotations

import numpy as np

from navimaster_jax.models.positions import get_rope_index
from navimaster_jax.models.scoring import ScoreInputs
from navimaster_jax.models.vision_index import vision_inputs
from navimaster_jax.train.config import OptimConfig
from navimaster_jax.train.update import UpdateBatch

L, T, G = 24, 4, 2
GRID = np.array([[1, 4, 4]])  # 16 patches → 4 merged image tokens per prompt


def optim(**kw) -> OptimConfig:
    base = dict(
        learning_rate=1e-2,
        schedule="constant",
        warmup_steps=0,
        end_learning_rate=0.0,
        weight_decay=0.01,
        b1=0.9,
        b2=0.999,
        eps=1e-8,
        max_grad_norm=1.0,
        trainable="full",
    )
    return OptimConfig(**{**base, **kw})


def make_batch(cfg, prompts: list[int], seed: int = 0) -> UpdateBatch:
    """Prompts with one image each, G random responses, fixed advantages; `prompts` picks rows of a pool."""
    rng = np.random.default_rng(seed)
    pool = max(4, max(prompts) + 1)
    ids = rng.integers(10, 900, (pool, L)).astype(np.int32)
    ids[:, 8:12] = cfg.image_token_id
    mask = np.ones((pool, L), np.int32)
    mask[1, :5] = 0  # a left-padded row
    ids[1, :5] = 0
    grid = np.repeat(GRID, pool, 0)
    pos, deltas = get_rope_index(
        ids,
        image_token_id=cfg.image_token_id,
        video_token_id=cfg.video_token_id,
        image_grid_thw=grid,
        attention_mask=mask,
        spatial_merge_size=2,
    )
    pv = rng.normal(size=(pool, 16, cfg.vision.patch_dim)).astype(np.float32)
    tokens = rng.integers(10, 900, (pool, G, T)).astype(np.int32)
    rmask = np.ones((pool, G, T), np.int32)
    rmask[0, 1, 2:] = 0
    old = rng.normal(-6.5, 0.1, (pool, G, T)).astype(np.float32)
    adv = np.concatenate(
        [
            np.array([[1.0, -1.0], [0.5, -0.5], [0.7, -0.7], [-1.0, 1.0]], np.float32),
            rng.normal(size=(pool - 4, G)).astype(np.float32),
        ]
    )
    idx = np.asarray(prompts)
    n = len(idx) * G
    score = ScoreInputs(
        ids[idx],
        mask[idx],
        pos[:, idx],
        (mask.sum(1) + deltas)[idx].astype(np.int32),
        pv[idx].reshape(-1, cfg.vision.patch_dim),
        vision_inputs(grid[idx], cfg.vision),
        tokens[idx],
        rmask[idx],
    )
    return UpdateBatch(score, old[idx].reshape(n, T), old[idx].reshape(n, T) + 0.05, adv[idx].reshape(n))


def norms_of(batches):
    m = np.concatenate([np.asarray(b.score.mask) for b in batches])
    return np.array([m.sum(), (m.sum(-1) > 0).sum(), T], np.float32)
