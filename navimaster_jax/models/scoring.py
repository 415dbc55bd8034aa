"""Teacher-forced per-token log-probs of responses: what GRPO needs for the policy, old policy and reference.

One forward over ``[prompt ; response]`` for all N = B·G rows, then the response log-probs from the final
hidden states with a CHUNKED log-softmax: positions are processed ``chunk_size`` at a time (``lax.scan``),
each chunk computing ``hidden (N, c, D) @ W (D, V)`` → logsumexp and a gather, under ``jax.checkpoint`` so
neither the forward nor the backward pass ever holds more than one chunk of (N, c, V) logits. The full
(N, T, V) logits array is never materialised.

Images: the vision tower runs once per PROMPT (B rows of images); its output rows are gathered so each of
the G responses of a prompt sees the same embeddings (or pass precomputed ``image_embeds``). Only
``<|image_pad|>`` slots inside the prompt take image rows — a response that happens to contain the
image-pad id is embedded as an ordinary token.

Log-probs are under the untempered model distribution, the same quantity :mod:`sampling` returns; the
value at positions where the response mask is 0 is meaningless and must be masked by the caller.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.sampling import PrefillInputs
from navimaster_jax.models.vision_index import VisionInputs

DEFAULT_CHUNK = 64


class ScoreInputs(NamedTuple):
    """Host-side inputs for scoring responses of length T after prompts of bucketed length L."""

    input_ids: np.ndarray  # (N, L + T) int32, [prompt ; response]
    positions: np.ndarray  # (3, N, L + T) int32
    attention_mask: np.ndarray  # (N, L + T) int32, prompt padding 0, response 1
    targets: np.ndarray  # (N, T) int32 response tokens
    pixel_values: np.ndarray | None  # (P, C·T·P·P) images of the B prompts (once each)
    vision: VisionInputs | None
    image_index: np.ndarray  # (R,) rows of the per-prompt image embeddings used by the N rows, in order


def score_inputs(prompts: PrefillInputs, responses: np.ndarray) -> ScoreInputs:
    """Concatenate prompts with their G responses each.

    Args:
      prompts: from ``sampling.prepare_prompts`` (B prompts).
      responses: (B, G, T) token ids (anything after EOS is ignored by masking downstream).

    Returns:
      ScoreInputs with N = B·G rows, rollout g of prompt b at row b·G + g.
    """
    resp = np.asarray(responses)
    b = prompts.input_ids.shape[0]
    if resp.ndim != 3 or resp.shape[0] != b:
        raise ValueError(f"responses must be (B={b}, G, T), got shape {resp.shape}")
    g, t = resp.shape[1:]
    ids = np.concatenate([np.repeat(prompts.input_ids, g, 0), resp.reshape(b * g, t)], 1).astype(np.int32)
    mask = np.concatenate([np.repeat(prompts.attention_mask, g, 0), np.ones((b * g, t), np.int32)], 1)
    start = np.repeat(prompts.n_valid + prompts.rope_deltas, g)  # (N,) position of response token 0
    resp_pos = np.broadcast_to((start[:, None] + np.arange(t))[None], (3, b * g, t))
    pos = np.concatenate([np.repeat(prompts.positions, g, 1), resp_pos], 2).astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum(prompts.image_rows)]).astype(np.int64)
    index = [np.arange(offsets[i], offsets[i + 1]) for i in range(b) for _ in range(g)]
    index = np.concatenate(index).astype(np.int32) if index else np.zeros((0,), np.int32)
    return ScoreInputs(ids, pos, mask, resp.reshape(b * g, t).astype(np.int32), prompts.pixel_values,
                       prompts.vision, index)


def full_logprobs(hidden: jax.Array, weight: jax.Array, targets: jax.Array) -> jax.Array:
    """Unchunked reference: log_softmax(hidden @ weight)[targets], (N, T) float32."""
    logits = jnp.einsum("ntd,dv->ntv", hidden, weight, preferred_element_type=jnp.float32)
    return jnp.take_along_axis(jax.nn.log_softmax(logits, -1), targets[..., None], -1)[..., 0]


def chunked_logprobs(hidden: jax.Array, weight: jax.Array, targets: jax.Array,
                     chunk_size: int = DEFAULT_CHUNK) -> jax.Array:
    """log_softmax(hidden @ weight)[targets] without materialising the (N, T, V) logits; differentiable.

    Args:
      hidden: (N, T, D) final-norm hidden states predicting each target.
      weight: (D, V) output projection.
      targets: (N, T) int token ids.
      chunk_size: positions per chunk c; T is padded up to a multiple of c.

    Returns:
      (N, T) float32 log-probs.
    """
    n, t, d = hidden.shape
    if targets.shape != (n, t):
        raise ValueError(f"targets shape {targets.shape} != hidden's (N, T) = {(n, t)}")
    c = max(1, min(int(chunk_size), t))
    n_chunks = -(-t // c)
    pad = n_chunks * c - t
    h = jnp.pad(hidden, ((0, 0), (0, pad), (0, 0))).reshape(n, n_chunks, c, d).transpose(1, 0, 2, 3)
    y = jnp.pad(targets, ((0, 0), (0, pad))).reshape(n, n_chunks, c).transpose(1, 0, 2)

    @jax.checkpoint
    def one(h_c, y_c):  # (N, c, D), (N, c): the backward pass recomputes this chunk's logits
        logits = jnp.einsum("ncd,dv->ncv", h_c, weight, preferred_element_type=jnp.float32)  # (N, c, V)
        picked = jnp.take_along_axis(logits, y_c[..., None], -1)[..., 0]
        return picked - jax.nn.logsumexp(logits, -1)

    _, out = jax.lax.scan(lambda carry, xs: (carry, one(*xs)), None, (h, y))  # (n_chunks, N, c)
    return out.transpose(1, 0, 2).reshape(n, n_chunks * c)[:, :t]


def embed_prompt_images(model: Any, ids: jax.Array, prompt_len: int, image_rows: jax.Array | None) -> jax.Array:
    """Token embeddings (N, S, D) with image rows scattered into the PROMPT's image-pad slots only."""
    x = jnp.take(model.language_model.embed_tokens[...], ids, axis=0)  # (N, S, D)
    if image_rows is None or image_rows.shape[0] == 0:
        return x
    n, s, d = x.shape
    is_img = (ids == model.config.image_token_id) & (jnp.arange(s) < prompt_len)[None]  # (N, S)
    flat = is_img.reshape(-1)
    idx = jnp.clip(jnp.cumsum(flat) - 1, 0, image_rows.shape[0] - 1)  # k-th slot takes row k
    rows = jnp.take(image_rows.astype(x.dtype), idx, axis=0)
    return jnp.where(flat[:, None], rows, x.reshape(-1, d)).reshape(n, s, d)


def response_logprobs(model: Any, inputs: ScoreInputs, image_embeds: jax.Array | None = None,
                      chunk_size: int = DEFAULT_CHUNK) -> jax.Array:
    """Teacher-forced log π(response token | prompt, earlier tokens), (N, T) float32; differentiable.

    Call inside a loss (``nnx.value_and_grad``) or through :class:`Scorer` for a jitted no-grad pass.

    Args:
      model: a QwenVL (merged module).
      inputs: from :func:`score_inputs` (arrays may be numpy or jax).
      image_embeds: (Σ per-prompt image rows, D) for the B prompts; computed from inputs.pixel_values
        when None (once per prompt, not per response).
      chunk_size: positions per log-softmax chunk.

    Returns:
      (N, T) log-probs; rows are (prompt, rollout) in b·G + g order.
    """
    t = inputs.targets.shape[1]
    prompt_len = inputs.input_ids.shape[1] - t
    if image_embeds is None and inputs.pixel_values is not None:
        image_embeds = model.visual(jnp.asarray(inputs.pixel_values), inputs.vision)
    rows = None if image_embeds is None else jnp.take(image_embeds, jnp.asarray(inputs.image_index), axis=0)
    x = embed_prompt_images(model, jnp.asarray(inputs.input_ids), prompt_len, rows)
    h, _ = model.language_model(x, jnp.asarray(inputs.positions), jnp.asarray(inputs.attention_mask))
    hidden = h[:, prompt_len - 1:prompt_len + t - 1]  # position i predicts token i + 1
    return chunked_logprobs(hidden, model.lm_head_weight(), jnp.asarray(inputs.targets), chunk_size)


class Scorer:
    """Jitted :func:`response_logprobs` over (graphdef, state): one compile per input shape.

    Args:
      graphdef: ``nnx.split(model)[0]``.
      config: the ModelConfig (kept for symmetry with Sampler and for error messages).
      chunk_size: positions per log-softmax chunk.
    """

    def __init__(self, graphdef: Any, config: ModelConfig, chunk_size: int = DEFAULT_CHUNK):
        self.graphdef = graphdef
        self.config = config
        self.chunk_size = int(chunk_size)
        self.trace_counts: Counter = Counter()
        self._fn = jax.jit(self._impl)

    def _impl(self, state, inputs: ScoreInputs):
        self.trace_counts["score"] += 1
        return response_logprobs(nnx.merge(self.graphdef, state), inputs, chunk_size=self.chunk_size)

    def score(self, state: Any, inputs: ScoreInputs, group_size: int) -> np.ndarray:
        """(B, G, T) float32 log-probs for ``inputs`` built from B prompts × ``group_size`` responses."""
        out = np.asarray(self._fn(state, inputs))
        n, t = out.shape
        if n % group_size:
            raise ValueError(f"{n} rows are not a multiple of group_size {group_size}")
        return out.reshape(n // group_size, group_size, t)
