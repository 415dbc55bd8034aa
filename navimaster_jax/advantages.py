"""GRPO advantages (paper §3.2): group-relative, and the task-specific variant for a GUI + embodied mix.

  group: Adv = (R − mean_G R) / (std_G R + ε) over the valid rollouts of each prompt (eq. 2). std uses
         `std_ddof=1` by default, i.e. Bessel's n − 1 like torch.std in the public code.
  task:  the group advantages, then divided by the spread of those advantages within each task domain
         (GUI vs embodied) of the batch, so the two domains contribute updates of the same scale whatever
         their reward distributions. Within a domain the mean of the group advantages is 0 by
         construction (each valid group sums to 0), so the spread is sqrt(Σ A² / (n − ddof)) over the
         domain's valid entries; constant groups keep exactly 0 and a domain with no spread stays 0.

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


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdvantageConfig:
    """How rewards become advantages.

    Attributes:
      mode: a key of ADVANTAGE_FNS: "group" (GRPO, paper eq. 2) or "task" (task-specific normalisation).
      eps: ε added to the standard deviation (1e-6, as the public code).
      std_ddof: delta degrees of freedom of every std here; 1 = Bessel (torch.std), 0 = population.
    """

    mode: str = "group"
    eps: float = 1e-6
    std_ddof: int = 1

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


def group_advantages(rewards: jax.Array, mask: jax.Array, eps: float | jax.Array, ddof: int) -> jax.Array:
    """(R − mean) / (std + ε) within each prompt's group, over the valid rollouts only.

    Args:
      rewards: (B, G) float rewards.
      mask: (B, G) bool, True for real rollouts.
      eps: ε added to the std.
      ddof: 0 or 1, delta degrees of freedom of the std (static).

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
    return jnp.where(m & spread, dev / (jnp.sqrt(var) + eps), 0.0)


def task_advantages(
    rewards: jax.Array, mask: jax.Array, domain: jax.Array, eps: float | jax.Array, ddof: int
) -> jax.Array:
    """Group advantages, then divided by their std within each task domain of the batch (module docstring).

    Args:
      rewards: (B, G) float rewards.
      mask: (B, G) bool.
      domain: (B,) int Domain of each prompt.
      eps: ε added to each std.
      ddof: 0 or 1 (static).

    Returns:
      (B, G) float32 advantages.
    """
    adv = group_advantages(rewards, mask, eps, ddof)  # (B, G)
    m = jnp.asarray(mask, jnp.float32)
    onehot = jax.nn.one_hot(jnp.asarray(domain), _NUM_DOMAINS, dtype=jnp.float32)  # (B, D)
    n = onehot.T @ m.sum(-1)  # (D,) valid entries per domain
    # Each valid group sums to 0, so the domain mean is 0 and Σ A² is the spread around it.
    sq = onehot.T @ jnp.square(adv).sum(-1)  # (D,)
    std = jnp.sqrt(sq / jnp.maximum(n - ddof, 1.0))
    scale = jnp.where(std > 0, 1.0 / (std + eps), 0.0)  # (D,)
    return adv * (onehot @ scale)[:, None]


def _group_mode(rewards, mask, domain, eps, ddof):
    del domain
    return group_advantages(rewards, mask, eps, ddof)


ADVANTAGE_FNS: dict[str, Callable[..., jax.Array]] = {"group": _group_mode, "task": task_advantages}


@functools.partial(jax.jit, static_argnames=("mode", "ddof"))
def _advantages_jit(rewards, mask, domain, eps, mode, ddof):
    TRACE_COUNTS["compute_advantages"] += 1
    return ADVANTAGE_FNS[mode](rewards, mask, domain, eps, ddof)


def compute_advantages(
    rewards: np.ndarray | jax.Array,
    mask: np.ndarray | jax.Array,
    domain: np.ndarray | jax.Array,
    config: AdvantageConfig,
) -> jax.Array:
    """Advantages of B prompts × G rollouts, after a host-side check that every valid reward is finite.

    Args:
      rewards: (B, G) rewards.
      mask: (B, G) bool, True for real rollouts of real prompts.
      domain: (B,) int Domain of each prompt (used by mode "task").
      config: AdvantageConfig.

    Returns:
      (B, G) float32 advantages.

    Raises:
      ValueError: shapes disagree, a domain id is unknown, or a valid reward is not finite (the message
        names the first (prompt, rollout) index).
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
    return _advantages_jit(r, m, d, np.float32(config.eps), mode=config.mode, ddof=config.std_ddof)
