"""NaviMaster's distance-aware reward: the jitted kernel and the host-side encoding that feeds it.

* `kernel`: RewardConfig, RewardInputs (the kernel's fixed-shape input), `compute_rewards`,
  `compute_rewards_multi_threshold`, the VARIANTS registry and `TRACE_COUNTS`.
* `variants`: the registered grounding variants: NaviMaster's dense / sparse / stepped / relative and the
  box-aware gaussian / quadratic / chebyshev / hit (importing the package imports it, which fills VARIANTS).
* `release`: variant "release", the public NaviMaster code's reward computed on the response text, and
  `score_rollouts`, the one entry that picks the kernel or the text scorer by the config.
* `metrics`: `reward_metrics`, the host-side means that the trainer logs.
* `inputs`: RewardTarget and `encode_batch` / `encode_responses`, parsed rollouts → RewardInputs.
"""

from navimaster_jax.rewards.inputs import COORD_LIMIT, RewardTarget, encode_batch, encode_responses
from navimaster_jax.rewards.kernel import (
    TEXT_VARIANTS,
    TRACE_COUNTS,
    VARIANTS,
    GroundingVariant,
    RewardConfig,
    RewardInputs,
    RewardParams,
    compute_rewards,
    compute_rewards_multi_threshold,
    reward_one,
    split_inputs,
)
from navimaster_jax.rewards.metrics import reward_metrics
from navimaster_jax.rewards.release import release_rewards, score_rollouts
from navimaster_jax.rewards.variants import shape_dense, shape_relative, shape_sparse, shape_stepped

__all__ = [
    "COORD_LIMIT",
    "TEXT_VARIANTS",
    "TRACE_COUNTS",
    "VARIANTS",
    "GroundingVariant",
    "RewardConfig",
    "RewardInputs",
    "RewardParams",
    "RewardTarget",
    "compute_rewards",
    "compute_rewards_multi_threshold",
    "encode_batch",
    "encode_responses",
    "release_rewards",
    "reward_metrics",
    "reward_one",
    "score_rollouts",
    "shape_dense",
    "shape_relative",
    "shape_sparse",
    "shape_stepped",
    "split_inputs",
]
