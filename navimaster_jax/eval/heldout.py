"""The held-out seed rule for simulator evaluation and the embodied simulator built from a config block.

Rule: every evaluation world or scene seed is ≥ EVAL_SEED_BASE = 2³¹.
  * GUI: training worlds come from `generate_expert_trajectories` (sim seeds drawn below 2³¹ − 1) through
    the pipeline's 31-bit-masked episode seeds, so they are always < 2³¹.
  * Embodied: data/collect.py uses scene_seed = seed·100003 + i // episodes_per_scene + 7919·attempt,
    which stays below 2³¹ for every config seed < MAX_TRAIN_SEED (21 474) and fewer than ~10⁸ episodes;
    `check_training_seed` refuses a training seed that could reach the evaluation range.
Evaluation seed k of evaluation seed s is EVAL_SEED_BASE + s·10⁶ + k (k < 10⁶).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data.collect_config import EmbodiedConfig, load_block
from navimaster_jax.data.visual_target import TrajectoryCollectionError
from navimaster_jax.envs.embodied.navgrid import UnreachableError
from navimaster_jax.envs.embodied.scene import generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig

__all__ = [
    "EVAL_SEED_BASE",
    "MAX_TRAIN_SEED",
    "RECOVERABLE",
    "check_training_seed",
    "draw_heldout",
    "embodied_setup",
    "eval_seed",
    "heldout_affordance_trajectories",
]

EVAL_SEED_BASE = 2**31
MAX_TRAIN_SEED = (EVAL_SEED_BASE - 10**8) // 100003
RECOVERABLE = (emb.EpisodeSamplingError, TrajectoryCollectionError, UnreachableError)


def eval_seed(k: int, seed: int = 0) -> int:
    """The k-th evaluation world/scene seed of evaluation seed `seed`."""
    if not 0 <= k < 10**6 or seed < 0:
        raise ValueError(f"evaluation seed index must be in [0, 10^6) with seed >= 0, got k={k}, seed={seed}")
    return EVAL_SEED_BASE + seed * 10**6 + k


def check_training_seed(train_seed: int) -> None:
    """Raises if a training config seed could produce scene seeds in the evaluation range."""
    if not 0 <= train_seed <= MAX_TRAIN_SEED:
        raise ValueError(
            f"training seed {train_seed} may reach evaluation scene seeds (>= 2^31); "
            f"use a seed in [0, {MAX_TRAIN_SEED}]"
        )


def embodied_setup(embodied: EmbodiedConfig | Any) -> tuple[SimConfig, emb.EpisodeConfig, int]:
    """(SimConfig, EpisodeConfig, max_attempts) of an `embodied` block: an EmbodiedConfig, or a ConfigDict /
    mapping validated into one (data/collect_config.py)."""
    e = load_block(EmbodiedConfig, embodied, "config.embodied")
    return e.sim_config(), e.episode_config(), e.max_attempts


def draw_heldout(n: int, embodied: Any, seed: int, what: str, draw: Any) -> tuple[Any, list]:
    """`n` items on held-out scenes, one scene each: item k tries the scene seeds eval_seed(k·100 + attempt)
    until `draw(sim, scene, rng, episode_config, k, scene_seed)` succeeds (a RECOVERABLE error moves on).

    Returns:
      (the SimConfig, the items).

    Raises:
      RuntimeError: naming `what` and k when an item finds no valid scene in max_attempts tries.
    """
    sim_cfg, ep_cfg, attempts = embodied_setup(embodied)
    sim = ProceduralSimulator(sim_cfg)
    out = []
    for k in range(n):
        for attempt in range(attempts):
            s = eval_seed(k * 100 + attempt, seed)
            try:
                out.append(draw(sim, generate_scene(s, sim_cfg.scene), ep_cfg, k, s))
                break
            except RECOVERABLE:
                continue
        else:
            raise RuntimeError(f"held-out {what} {k}: no valid scene in {attempts} attempts")
    return sim_cfg, out


def heldout_affordance_trajectories(n: int, embodied: Any, seed: int = 0) -> list:
    """`n` one-step affordance samples (`affordance_trajectory`) on held-out scenes (one per scene).

    Raises:
      RuntimeError: when a sample cannot be drawn after max_attempts scenes.
    """

    def draw(sim, scene, ep_cfg, k, s):
        rng = np.random.default_rng([s, 0xAF])
        return emb.affordance_trajectory(sim, scene, rng, ep_cfg, f"eval-{k}", source="affordance_sim")

    return draw_heldout(n, embodied, seed, "affordance sample", draw)[1]
