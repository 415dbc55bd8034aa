"""Token draws of the sampler: the nucleus filter and one token per row with its untempered log-prob.

models/sampling.py's decode loop calls `sample_tokens` once per step; it lives here so the sampler module
stays about the loop and its caches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def top_p_filter(logits: jax.Array, top_p: jax.Array) -> jax.Array:
    """Nucleus filter: keep the most probable tokens while the probability mass BEFORE each is < top_p.

    The top token is always kept; the rest get -inf. logits (N, V) float32, top_p scalar in (0, 1].
    """
    order = jnp.sort(logits, axis=-1)[:, ::-1]  # (N, V) descending
    probs = jax.nn.softmax(order, axis=-1)
    before = jnp.cumsum(probs, axis=-1) - probs  # mass strictly above each sorted token
    kept = jnp.sum(before < top_p, axis=-1, keepdims=True)  # (N, 1) >= 1
    threshold = jnp.take_along_axis(order, kept - 1, axis=-1)
    return jnp.where(logits >= threshold, logits, -jnp.inf)


def sample_tokens(
    logits: jax.Array,
    key: jax.Array,
    temperature: jax.Array,
    top_p: jax.Array,
    *,
    greedy: bool,
    use_top_p: bool,
    unit_temperature: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Draw one token per row and return it with its UNTEMPERED log-prob.

    Args:
      logits: (N, V) float32 raw model logits.
      key: PRNG key for this step.
      temperature: scalar > 0 (ignored when greedy).
      top_p: scalar in (0, 1] (used only when ``use_top_p``).
      greedy: argmax instead of sampling.
      use_top_p: apply the nucleus filter (static, so top_p = 1 costs no sort).
      unit_temperature: static promise that temperature == 1, so the sampling distribution's
        exponentials are the log-prob's (one pass over V instead of two).

    Returns:
      tokens (N,) int32 and log π(token) (N,) float32 under softmax(logits).
    """
    m = jnp.max(logits, axis=-1, keepdims=True)  # (N, 1)
    e = jnp.exp(logits - m)  # (N, V)
    if greedy:
        tok = jnp.argmax(logits, axis=-1)
    else:
        if unit_temperature and not use_top_p:
            weights = e
        else:
            z = logits / temperature
            if use_top_p:
                z = top_p_filter(z, top_p)
            weights = jnp.exp(z - jnp.max(z, axis=-1, keepdims=True))
        u = jax.random.uniform(key, (logits.shape[0], 1), minval=jnp.finfo(jnp.float32).tiny, maxval=1.0)
        tok = inverse_cdf_draw(weights, u[:, 0])
    tok = tok.astype(jnp.int32)
    lse = m[:, 0] + jnp.log(jnp.sum(e, axis=-1))  # (N,)
    return tok, jnp.take_along_axis(logits, tok[:, None], axis=-1)[:, 0] - lse


def draw_block_size(vocab: int) -> int:
    """Block width of `inverse_cdf_draw`: the power of two nearest √V (at least 16), so the block sums
    and the one block's prefix sum have about the same length."""
    return max(16, 2 ** round(np.log2(max(vocab, 1)) / 2))


def inverse_cdf_draw(weights: jax.Array, u: jax.Array) -> jax.Array:
    """Token index of each row: the first i with w_0 + … + w_i ≥ u·Σw (inverse-CDF sampling).

    One uniform per row instead of V Gumbels (threefry for (N, V) bits costs ~4× the rest of the sampling
    on CPU). Two levels instead of one (N, V) prefix sum, which XLA:CPU runs as a slow reduce-window
    (≈ 0.1 ms per decode step of 5 × 4096, 8–10 % of a stand-in decode step): the V weights are cut into
    blocks of B = `draw_block_size(V)`; the prefix sum of the V/B block sums picks the block where u·Σw
    falls, and one B-long prefix sum inside that block picks the token. In exact arithmetic this is the
    flat draw; in float32 it is the more accurate one (float32 rounding grows with the length of a prefix
    sum: ≈ V·ε of Σw for the flat one, ≈ (V/B + B)·ε here), tested against a float64 reference.
    Zero-weight tokens (top-p) are never drawn: a block of zero mass is never the first to reach u·Σw, and
    inside the block the index is clamped to its last positive weight (rounding can put the target a
    hair above the block's own prefix sum).

    Args:
      weights: (N, V) non-negative float32 unnormalised probabilities, Σ > 0 per row.
      u: (N,) uniforms in (0, 1).

    Returns:
      (N,) int32 token indices.
    """
    n, v = weights.shape
    bs = draw_block_size(v)
    nb = -(-v // bs)
    w = jnp.pad(weights, ((0, 0), (0, nb * bs - v))).reshape(n, nb, bs)  # zero padding is never drawn
    upto = jnp.cumsum(jnp.sum(w, axis=-1), axis=-1)  # (N, nb) mass through each block
    target = u * upto[:, -1]
    k = jnp.minimum(jnp.sum(upto < target[:, None], axis=-1), nb - 1)  # the block where target falls
    before = jnp.where(k > 0, jnp.take_along_axis(upto, jnp.maximum(k - 1, 0)[:, None], axis=-1)[:, 0], 0.0)
    block = jnp.take_along_axis(w, k[:, None, None], axis=1)[:, 0]  # (N, bs)
    inside = jnp.sum(jnp.cumsum(block, axis=-1) < (target - before)[:, None], axis=-1)
    last = jnp.max(jnp.where(block > 0, jnp.arange(bs), 0), axis=-1)
    return (k * bs + jnp.minimum(inside, last)).astype(jnp.int32)
