"""How much grounding a policy could gain from its own samples (`experiments/headroom.py`).

GRPO can only reinforce answers it samples. On a prepared stand-in workdir's held-out samples (the workflow
or a sweep preparation: `<workdir>/standin`, `<workdir>/data/heldout`), a model answers each sample once
greedily and k times at the rollout temperature; `eval.heldout_reward.headroom` then gives per task family
the greedy and sampled grounding success, pass@k, the share of greedy failures with a sampled hit (what
GRPO could convert) and the share of samples whose k rewards are all equal (zero-advantage groups).
"""

from __future__ import annotations

import random
from typing import Any

from navimaster_jax.workflows.standin import Paths, load_config, load_samples


def measure_headroom(
    config: Any,
    workdir: str,
    *,
    model_path: str | None = None,
    num_samples: int | None = None,
    k: int = 5,
    seed: int = 0,
) -> dict[str, Any]:
    """Greedy vs k sampled answers of `model_path` (default: the workdir's start model) on the workdir's
    held-out samples (a seeded random subset of `num_samples`, default all), scored by the config's reward.

    Returns:
      {"model", "k", "temperature", "num_samples", "families": eval.heldout_reward.headroom(...)}.
    """
    import jax.numpy as jnp

    from navimaster_jax.eval.agents import PolicyAgent
    from navimaster_jax.eval.heldout_reward import evaluate_heldout, headroom
    from navimaster_jax.models.policy import Policy

    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    cfg, paths = load_config(config), Paths(workdir)
    samples = load_samples(cfg, paths.standin, paths.heldout)
    random.Random(seed).shuffle(samples)
    samples = samples[:num_samples] if num_samples else samples
    if not samples:
        raise ValueError(f"no held-out samples under {paths.heldout}")
    model = model_path or paths.standin
    policy = Policy.from_pretrained(model, jnp.float32, buckets=cfg.data.prompt_buckets)
    ec, temperature = cfg.pipeline.eval, cfg.rollout.temperature
    greedy = PolicyAgent(policy, batch_size=ec.batch_size, max_new_tokens=ec.max_new_tokens, greedy=True)
    sampled = PolicyAgent(
        policy,
        batch_size=ec.batch_size,
        max_new_tokens=ec.max_new_tokens,
        greedy=False,
        temperature=temperature,
        seed=seed * 100_003 + 7,
    )
    _, g = evaluate_heldout(samples, greedy, cfg.reward, progress=True)
    _, s = evaluate_heldout(samples, sampled, cfg.reward, repeats=k, progress=True)
    return {
        "model": model,
        "k": k,
        "temperature": temperature,
        "num_samples": len(samples),
        "families": headroom(g, s, k),
    }
