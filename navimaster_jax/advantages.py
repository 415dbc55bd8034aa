"""GRPO advantages (paper §3.2): group-relative, and the task-specific variant for a GUI + embodied mix.

  group: Adv = (R − mean_G R) / (std_G R + ε) over the valid rollouts of each prompt (eq. 2). std uses
         `std_ddof=1` by default, i.e. Bessel's n − 1 like torch.std in the public code.
  task:  the group advantages, then divided by the spread of those advantages within each task domain
         (GUI vs embodied) of the batch, so the two domains contribute updates of the same scale whatever
         their reward distributions. Within a domain the mean of the group advantages is 0 by
         construction (each valid group sums to 0), so the spread is sqrt(Σ A² / (n − ddof)) over the
         domain's valid entries; constant groups keep exactly 0 and a domain with no spread stays 0.
  scale = "none" (Dr. GRPO, arXiv 2503.20783): the group step is only centred, Adv = R − mean_G R, with no
         std division (the per-question std is what Dr. GRPO calls the difficulty bias); "task" mode still
         divides by each domain's spread afterwards (one batch-level scale per domain, not per question).
  overlong: DAPO's soft overlong punishment (arXiv 2503.14476), L_max = overlong_max, L_cache =
         overlong_cache: R ← R + R_len(|y|), R_len = 0 for |y| ≤ L_max − L_cache, (L_max − L_cache − |y|) /
         L_cache up to L_max, −1 beyond; added before the advantages (`overlong_penalty`, and
         `compute_advantages(lengths=)` when it is configured).

Dynamic sampling (DAPO, arXiv 2503.14476 §3.2) keeps only the groups whose reward std lies in a band
(`group_reward_std`, `informative_groups`): with the lower edge 0 these are exactly the groups whose
advantages are not all 0. The trainer's loop does the resampling (train/config.DynamicSamplingConfig).

Departures from the public code, on purpose: a group with fewer than 2 valid rollouts, or whose valid
rewards are all equal, gets advantage exactly 0 (the public code gives a 1-sample group mean 0, std 1, and
a constant group (r − mean)/ε, which is 0 only when the float mean is exact).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.actions import Domain
from navimaster_jax.schema import is_finite_number

#: Incremented each time a kernel body is traced.
TRACE_COUNTS: collections.Counter[str] = collections.Counter()
_NUM_DOMAINS = len(Domain)
#: How the group step scales the centred rewards: "std" (GRPO eq. 2) or "none" (Dr. GRPO).
ADVANTAGE_SCALES = ("std", "none")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdvantageConfig:
    """How rewards become advantages.

    Attributes:
      mode: a key of ADVANTAGE_FNS: "group" (GRPO, paper eq. 2) or "task" (task-specific normalisation).
      eps: ε added to the standard deviation (1e-6, as the public code).
      std_ddof: delta degrees of freedom of every std here; 1 = Bessel (torch.std), 0 = population.
      scale: one of ADVANTAGE_SCALES: "std" divides each group's centred rewards by their std + ε (GRPO),
        "none" keeps R − mean (Dr. GRPO; objective.advantage_config_for sets it for loss_type dr_grpo).
      overlong_max: DAPO's L_max in response tokens for the overlong reward shaping; None = off (then
        overlong_cache must be None too).
      overlong_cache: DAPO's L_cache, the soft-penalty band below L_max, 0 < L_cache ≤ L_max (the paper:
        L_max = 20480, L_cache = 4096); None = off.
    """

    mode: str = "group"
    eps: float = 1e-6
    std_ddof: int = 1
    scale: str = "std"
    overlong_max: int | None = None
    overlong_cache: int | None = None

    def __post_init__(self):
        if self.mode not in ADVANTAGE_FNS:
            raise ValueError(
                f"AdvantageConfig.mode={self.mode!r} is unknown; known modes: {sorted(ADVANTAGE_FNS)}"
            )
        eps = self.eps
        if not (is_finite_number(eps) and eps >= 0):
            raise ValueError(f"AdvantageConfig.eps must be finite and ≥ 0, got {eps!r}")
        if isinstance(self.std_ddof, bool) or self.std_ddof not in (0, 1):
            raise ValueError(f"AdvantageConfig.std_ddof must be 0 or 1, got {self.std_ddof!r}")
        if self.scale not in ADVANTAGE_SCALES:
            raise ValueError(f"AdvantageConfig.scale must be one of {ADVANTAGE_SCALES}, got {self.scale!r}")
        for name in ("overlong_max", "overlong_cache"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"AdvantageConfig.{name} must be None or an integer ≥ 1, got {v!r}")
        if (self.overlong_max is None) != (self.overlong_cache is None):
            raise ValueError(
                "AdvantageConfig.overlong_max and overlong_cache must be both set or both None, got "
                f"{self.overlong_max!r} and {self.overlong_cache!r}"
            )
        if self.overlong_max is not None and self.overlong_cache > self.overlong_max:
            raise ValueError(
                f"AdvantageConfig.overlong_cache={self.overlong_cache} must be ≤ overlong_max={self.overlong_max}"
            )

    @property
    def overlong(self) -> bool:
        """Whether the overlong reward shaping is on."""
        return self.overlong_max is not None


def overlong_penalty(lengths: jax.Array, max_len: int | jax.Array, cache: int | jax.Array) -> jax.Array:
    """DAPO's soft overlong punishment R_len(|y|) (arXiv 2503.14476, overlong reward shaping), to add to the rewards.

    Args:
      lengths: (...) response lengths |y| in tokens (any int or float array).
      max_len: L_max.
      cache: L_cache, 0 < L_cache ≤ L_max.

    Returns:
      (...) float32: 0 for |y| ≤ L_max − L_cache, (L_max − L_cache − |y|)/L_cache for |y| ≤ L_max (so −1
      at L_max), −1 beyond.
    """
    n = jnp.asarray(lengths, jnp.float32)
    hi = jnp.asarray(max_len, jnp.float32)
    band = jnp.asarray(cache, jnp.float32)
    soft = hi - band
    return jnp.where(n <= soft, 0.0, jnp.where(n <= hi, (soft - n) / band, -1.0))


def group_advantages(
    rewards: jax.Array, mask: jax.Array, eps: float | jax.Array, ddof: int, scale: str = "std"
) -> jax.Array:
    """(R − mean) / (std + ε) within each prompt's group, over the valid rollouts only.

    Args:
      rewards: (B, G) float rewards.
      mask: (B, G) bool, True for real rollouts.
      eps: ε added to the std.
      ddof: 0 or 1, delta degrees of freedom of the std (static).
      scale: "std", or "none" for R − mean without the division (Dr. GRPO; static).

    Returns:
      (B, G) float32 advantages; 0 at masked entries, in groups with < 2 valid entries and in groups
      whose valid rewards are all equal.
    """
    r = jnp.asarray(rewards, jnp.float32)
    m = jnp.asarray(mask, bool)
    mf = m.astype(jnp.float32)
    n = mf.sum(-1, keepdims=True)  # (B, 1)
    r0 = jnp.where(m, r, 0.0)
    mean = r0.sum(-1, keepdims=True) / jnp.maximum(n, 1.0)
    dev = jnp.where(m, r - mean, 0.0)  # (B, G)
    var = jnp.square(dev).sum(-1, keepdims=True) / jnp.maximum(n - ddof, 1.0)
    # Equality tested on the rewards themselves, since a float mean of equal values can be off by an ulp.
    hi = jnp.where(m, r, -jnp.inf).max(-1, keepdims=True)
    lo = jnp.where(m, r, jnp.inf).min(-1, keepdims=True)
    spread = (n >= 2) & (hi > lo)
    if scale == "none":
        return jnp.where(m & spread, dev, 0.0)
    return jnp.where(m & spread, dev / (jnp.sqrt(var) + eps), 0.0)


def task_advantages(
    rewards: jax.Array,
    mask: jax.Array,
    domain: jax.Array,
    eps: float | jax.Array,
    ddof: int,
    scale: str = "std",
) -> jax.Array:
    """Group advantages, then divided by their std within each task domain of the batch (module docstring).

    Args:
      rewards: (B, G) float rewards.
      mask: (B, G) bool.
      domain: (B,) int Domain of each prompt.
      eps: ε added to each std.
      ddof: 0 or 1 (static).
      scale: the group step's scale, "std" or "none" (static).

    Returns:
      (B, G) float32 advantages.
    """
    adv = group_advantages(rewards, mask, eps, ddof, scale)  # (B, G)
    m = jnp.asarray(mask, jnp.float32)
    onehot = jax.nn.one_hot(jnp.asarray(domain), _NUM_DOMAINS, dtype=jnp.float32)  # (B, D)
    n = onehot.T @ m.sum(-1)  # (D,) valid entries per domain
    # Each valid group sums to 0, so the domain mean is 0 and Σ A² is the spread around it.
    sq = onehot.T @ jnp.square(adv).sum(-1)  # (D,)
    std = jnp.sqrt(sq / jnp.maximum(n - ddof, 1.0))
    inv_std = jnp.where(std > 0, 1.0 / (std + eps), 0.0)  # (D,)
    return adv * (onehot @ inv_std)[:, None]


def _group_mode(rewards, mask, domain, eps, ddof, scale):
    del domain
    return group_advantages(rewards, mask, eps, ddof, scale)


ADVANTAGE_FNS: dict[str, Callable[..., jax.Array]] = {"group": _group_mode, "task": task_advantages}


@functools.partial(jax.jit, static_argnames=("mode", "ddof", "scale"))
def _advantages_jit(rewards, mask, domain, eps, mode, ddof, scale):
    TRACE_COUNTS["compute_advantages"] += 1
    return ADVANTAGE_FNS[mode](rewards, mask, domain, eps, ddof, scale)


@jax.jit
def _overlong_jit(rewards, lengths, max_len, cache):
    TRACE_COUNTS["overlong_penalty"] += 1
    return rewards + overlong_penalty(lengths, max_len, cache)


def compute_advantages(
    rewards: np.ndarray | jax.Array,
    mask: np.ndarray | jax.Array,
    domain: np.ndarray | jax.Array,
    config: AdvantageConfig,
    *,
    lengths: np.ndarray | jax.Array | None = None,
) -> jax.Array:
    """Advantages of B prompts × G rollouts, after a host-side check that every valid reward is finite.

    Args:
      rewards: (B, G) rewards.
      mask: (B, G) bool, True for real rollouts of real prompts.
      domain: (B,) int Domain of each prompt (used by mode "task").
      config: AdvantageConfig.
      lengths: (B, G) response lengths in tokens; needed (and only read) when config.overlong is on,
        whose penalty `overlong_penalty` is then added to the rewards first.

    Returns:
      (B, G) float32 advantages.

    Raises:
      ValueError: shapes disagree, a domain id is unknown, a valid reward is not finite (the message
        names the first (prompt, rollout) index), or the overlong shaping is on without `lengths`.
    """
    r = np.asarray(rewards, dtype=np.float32)
    m = np.asarray(mask, dtype=bool)
    d = np.asarray(domain, dtype=np.int32)
    if r.ndim != 2 or m.shape != r.shape or d.shape != r.shape[:1]:
        raise ValueError(
            f"compute_advantages needs rewards (B, G), mask (B, G), domain (B,); got {r.shape}, {m.shape}, {d.shape}"
        )
    if np.any((d < 0) | (d >= _NUM_DOMAINS)):
        i = int(np.flatnonzero((d < 0) | (d >= _NUM_DOMAINS))[0])
        raise ValueError(f"domain[{i}]={int(d[i])} is not a Domain id (0..{_NUM_DOMAINS - 1})")
    bad = m & ~np.isfinite(r)
    if bad.any():
        b, g = (int(x) for x in np.argwhere(bad)[0])
        raise ValueError(
            f"non-finite reward {float(r[b, g])} at (prompt {b}, rollout {g}); {int(bad.sum())} in all"
        )
    if config.overlong:
        if lengths is None:
            raise ValueError(
                "AdvantageConfig.overlong_max is set: compute_advantages needs the (B, G) response lengths"
            )
        n = np.asarray(lengths, dtype=np.float32)
        if n.shape != r.shape:
            raise ValueError(f"lengths must have shape {r.shape}, got {n.shape}")
        shaped = _overlong_jit(r, n, np.float32(config.overlong_max), np.float32(config.overlong_cache))
        r = np.asarray(shaped)
    return _advantages_jit(
        r, m, d, np.float32(config.eps), mode=config.mode, ddof=config.std_ddof, scale=config.scale
    )


def group_reward_std(rewards: np.ndarray, mask: np.ndarray, ddof: int = 1) -> np.ndarray:
    """Host-side std of each group's valid rewards, the statistic dynamic sampling filters on.

    Args:
      rewards: (B, G) rewards.
      mask: (B, G) bool, True for real rollouts of real prompts.
      ddof: 0 or 1, as AdvantageConfig.std_ddof.

    Returns:
      (B,) float64 std; exactly 0 for a group with fewer than 2 valid rewards or all of them equal (tested
      on the values, as group_advantages does, so an ulp in the mean never makes a flat group informative).
    """
    r = np.asarray(rewards, np.float64)
    m = np.asarray(mask, bool)
    if r.ndim != 2 or m.shape != r.shape:
        raise ValueError(
            f"group_reward_std needs rewards and mask of one (B, G) shape, got {r.shape}, {m.shape}"
        )
    n = m.sum(-1)  # (B,)
    with np.errstate(invalid="ignore"):  # a non-finite reward gives a NaN std, which no band keeps
        mean = np.where(m, r, 0.0).sum(-1) / np.maximum(n, 1)
        var = np.where(m, np.square(r - mean[:, None]), 0.0).sum(-1) / np.maximum(n - ddof, 1)
        spread = (n >= 2) & (np.where(m, r, -np.inf).max(-1) > np.where(m, r, np.inf).min(-1))
        return np.where(spread, np.sqrt(var), 0.0)


def informative_groups(
    rewards: np.ndarray,
    mask: np.ndarray,
    *,
    min_std: float = 0.0,
    max_std: float | None = None,
    ddof: int = 1,
) -> np.ndarray:
    """Which groups dynamic sampling keeps: min_std < group_reward_std ≤ max_std.

    Args:
      rewards: (B, G) rewards.
      mask: (B, G) bool, True for real rollouts of real prompts.
      min_std: the band's lower edge, exclusive (0: drop exactly the zero-variance groups).
      max_std: the band's upper edge, inclusive; None = none.
      ddof: 0 or 1, as AdvantageConfig.std_ddof.

    Returns:
      (B,) bool; False for a group whose valid rewards are not all finite.
    """
    std = group_reward_std(rewards, mask, ddof)
    keep = std > min_std
    if max_std is not None:
        keep &= std <= max_std
    return keep
