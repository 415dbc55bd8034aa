"""The clipped GRPO objective with a KL penalty to the reference policy, as a loss term.

Per token t of rollout i, with ρ = exp(logp − old_logp) and A_i the rollout's advantage:
  surrogate = min(ρ·A, clip(ρ, 1 − ε_low, 1 + ε_high)·A)
  loss_t    = −surrogate + β·KL_t,   KL_t = k3 = exp(ref − logp) − (ref − logp) − 1 by default
then aggregated over valid tokens by a named rule. The public code uses ε = 0.2, β = 0.01, k3 and a
token mean (official_code.md §3).

Micro-batching: pass the full batch's `num_tokens` / `num_seqs` / `max_len` to every micro-batch and SUM
the micro-batch losses: the sum equals the full-batch loss and its gradient exactly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from navimaster_jax.schema import is_finite_number


def kl_k1(logp: jax.Array, ref: jax.Array) -> jax.Array:
    """k1 = logp − ref: unbiased for KL(π‖π_ref), high variance, can be negative."""
    return logp - ref


def kl_k2(logp: jax.Array, ref: jax.Array) -> jax.Array:
    """k2 = ½·(logp − ref)²."""
    return 0.5 * jnp.square(logp - ref)


def kl_k3(logp: jax.Array, ref: jax.Array) -> jax.Array:
    """k3 = exp(ref − logp) − (ref − logp) − 1 ≥ 0 (verl's low_var_kl), 0 iff ref == logp."""
    delta = ref - logp
    return jnp.exp(delta) - delta - 1.0


KL_ESTIMATORS: dict[str, Callable[[jax.Array, jax.Array], jax.Array]] = {
    "k1": kl_k1,
    "k2": kl_k2,
    "k3": kl_k3,
}


def _token_mean(tok, mask, num_tokens, num_seqs, max_len):
    del num_seqs, max_len
    return jnp.sum(tok * mask) / num_tokens


def _seq_mean_token_mean(tok, mask, num_tokens, num_seqs, max_len):
    del num_tokens, max_len
    per_seq = jnp.sum(tok * mask, -1) / jnp.maximum(jnp.sum(mask, -1), 1.0)  # (N,)
    return jnp.sum(per_seq) / num_seqs


def _seq_mean_token_sum_norm(tok, mask, num_tokens, num_seqs, max_len):
    # Dr. GRPO: a constant normaliser, so long and short rollouts weigh their tokens equally.
    del num_tokens
    return jnp.sum(tok * mask) / (num_seqs * max_len)


AGGREGATIONS: dict[str, Callable[..., jax.Array]] = {
    "token-mean": _token_mean,
    "seq-mean-token-mean": _seq_mean_token_mean,
    "seq-mean-token-sum-norm": _seq_mean_token_sum_norm,
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class ObjectiveConfig:
    """The policy-loss block of the config.

    Attributes:
      clip_eps_low: ε_low, the ratio's lower clip is 1 − ε_low; in (0, 1).
      clip_eps_high: ε_high, the upper clip is 1 + ε_high; > 0 (ε_high > ε_low is DAPO's clip-higher).
      beta: β, weight of the KL term to the reference policy; ≥ 0, 0 = no reference needed.
      kl_estimator: a key of KL_ESTIMATORS ("k3" = verl's low_var_kl).
      kl_clamp: None, or c > 0: the log-ratio ref − logp is clamped to [−c, c] before the estimator, so a
        far-off token cannot overflow exp (verl clamps k3 itself to ±10).
      aggregation: a key of AGGREGATIONS: "token-mean" (the public code), "seq-mean-token-mean" (GRPO
        paper), "seq-mean-token-sum-norm" (Dr. GRPO).
    """

    clip_eps_low: float = 0.2
    clip_eps_high: float = 0.2
    beta: float = 0.01
    kl_estimator: str = "k3"
    kl_clamp: float | None = None
    aggregation: str = "token-mean"

    def __post_init__(self):
        if not (is_finite_number(self.clip_eps_low) and 0 < self.clip_eps_low < 1):
            raise ValueError(f"ObjectiveConfig.clip_eps_low must be in (0, 1), got {self.clip_eps_low!r}")
        if not (is_finite_number(self.clip_eps_high) and self.clip_eps_high > 0):
            raise ValueError(
                f"ObjectiveConfig.clip_eps_high must be finite and > 0, got {self.clip_eps_high!r}"
            )
        if not (is_finite_number(self.beta) and self.beta >= 0):
            raise ValueError(f"ObjectiveConfig.beta must be finite and ≥ 0, got {self.beta!r}")
        if self.kl_estimator not in KL_ESTIMATORS:
            raise ValueError(
                f"ObjectiveConfig.kl_estimator={self.kl_estimator!r} is unknown; known: {sorted(KL_ESTIMATORS)}"
            )
        if self.kl_clamp is not None and not (is_finite_number(self.kl_clamp) and self.kl_clamp > 0):
            raise ValueError(
                f"ObjectiveConfig.kl_clamp must be None or finite and > 0, got {self.kl_clamp!r}"
            )
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(
                f"ObjectiveConfig.aggregation={self.aggregation!r} is unknown; known: {sorted(AGGREGATIONS)}"
            )


def grpo_loss(
    logp: jax.Array,
    old_logp: jax.Array,
    ref_logp: jax.Array | None,
    advantages: jax.Array,
    mask: jax.Array,
    config: ObjectiveConfig,
    *,
    num_tokens: jax.Array | float | None = None,
    num_seqs: jax.Array | float | None = None,
    max_len: jax.Array | float | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The clipped GRPO loss of N rollouts (module docstring); differentiable w.r.t. `logp` only.

    Args:
      logp: (N, L) log-probabilities of the sampled tokens under the current policy.
      old_logp: (N, L) the same under the sampling policy (stop-gradient).
      ref_logp: (N, L) the same under the reference policy (stop-gradient), or None when β = 0.
      advantages: (N,) one advantage per rollout, broadcast over its tokens.
      mask: (N, L) True (or 1) for response tokens that count.
      config: ObjectiveConfig (static: pass it by closure or as a static argument under jit).
      num_tokens: the global count of valid tokens (token-mean); default Σ mask.
      num_seqs: the global count of rollouts with ≥ 1 valid token (seq-mean-*); default this batch's.
      max_len: Dr. GRPO's length normaliser; default L.

    Returns:
      (loss, metrics). metrics: pg_loss and kl_loss (the two parts of loss, same normalisers),
      clip_fraction (valid tokens where the clipped branch is the strictly smaller surrogate), ratio_mean,
      approx_kl (mean of ½·(logp − old)², old vs new policy), kl_ref (mean per-token KL to the reference,
      0 without it), num_tokens and num_seqs of THIS batch (to weight the means when accumulating).

    Raises:
      ValueError: β > 0 without ref_logp, or shapes disagree.
    """
    use_kl = config.beta > 0
    if use_kl and ref_logp is None:
        raise ValueError(f"ObjectiveConfig.beta={config.beta} > 0 needs ref_logp, got None")
    if logp.ndim != 2 or old_logp.shape != logp.shape or mask.shape != logp.shape:
        raise ValueError(
            f"logp, old_logp, mask must share shape (N, L); got {logp.shape}, {old_logp.shape}, {mask.shape}"
        )
    if use_kl and ref_logp.shape != logp.shape:
        raise ValueError(f"ref_logp must have shape {logp.shape}, got {ref_logp.shape}")
    if advantages.shape != logp.shape[:1]:
        raise ValueError(f"advantages must have shape {logp.shape[:1]}, got {advantages.shape}")

    logp = logp.astype(jnp.float32)
    old = jax.lax.stop_gradient(old_logp.astype(jnp.float32))
    adv = jax.lax.stop_gradient(advantages.astype(jnp.float32))[:, None]  # (N, 1)
    m = jax.lax.stop_gradient(mask.astype(jnp.float32))  # (N, L)

    local_tokens = jnp.sum(m)
    local_seqs = jnp.sum(jnp.any(m > 0, -1).astype(jnp.float32))
    num_tokens = (
        jnp.maximum(local_tokens, 1.0) if num_tokens is None else jnp.asarray(num_tokens, jnp.float32)
    )
    num_seqs = jnp.maximum(local_seqs, 1.0) if num_seqs is None else jnp.asarray(num_seqs, jnp.float32)
    max_len = jnp.float32(logp.shape[1]) if max_len is None else jnp.asarray(max_len, jnp.float32)

    log_ratio = logp - old  # (N, L)
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * adv
    clipped = jnp.clip(ratio, 1.0 - config.clip_eps_low, 1.0 + config.clip_eps_high) * adv
    # `where` rather than `minimum`: at a tie (ρ inside the trust region) the unclipped branch owns the
    # whole gradient, so at ρ = 1 the gradient is exactly the policy gradient.
    is_clipped = clipped < unclipped
    pg_tok = -jnp.where(is_clipped, clipped, unclipped)  # (N, L)

    if use_kl:
        ref = jax.lax.stop_gradient(ref_logp.astype(jnp.float32))
        if config.kl_clamp is not None:
            # Clamp the log-ratio, not the estimate: exp would overflow first and 0·inf gives NaN grads.
            ref = logp + jnp.clip(ref - logp, -config.kl_clamp, config.kl_clamp)
        kl_tok = KL_ESTIMATORS[config.kl_estimator](logp, ref)
    else:
        kl_tok = jnp.zeros_like(logp)

    aggregate = AGGREGATIONS[config.aggregation]
    pg_loss = aggregate(pg_tok, m, num_tokens, num_seqs, max_len)
    kl_loss = aggregate(kl_tok, m, num_tokens, num_seqs, max_len)
    loss = pg_loss + config.beta * kl_loss

    def token_mean(x):
        return jax.lax.stop_gradient(jnp.sum(x * m) / jnp.maximum(local_tokens, 1.0))

    metrics = {
        "pg_loss": jax.lax.stop_gradient(pg_loss),
        "kl_loss": jax.lax.stop_gradient(kl_loss),
        "clip_fraction": token_mean(is_clipped.astype(jnp.float32)),
        "ratio_mean": token_mean(ratio),
        "approx_kl": token_mean(0.5 * jnp.square(log_ratio)),
        "kl_ref": token_mean(kl_tok),
        "num_tokens": local_tokens,
        "num_seqs": local_seqs,
    }
    return loss, metrics
