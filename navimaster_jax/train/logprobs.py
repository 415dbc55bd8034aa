"""Teacher-forced log-probs of sampled responses, differentiable, for the GRPO ratio, π_old and π_ref.

For P prompts (left-padded to L) with G responses of T tokens each, the N = P·G sequences
[prompt | response] run through the decoder once; the hidden state at position L − 1 + s predicts response
token s. Positions follow the sampler exactly: prompt positions from `get_rope_index`, response token s at
n_valid + rope_delta + s on all three M-RoPE axes (decode-style), so the scores equal the sampler's
untempered log-probs up to float error.

Two details that keep it exact and cheap:
  * The prompt is embedded once per prompt (vision tower over its images, image rows scattered into the
    image pads) and repeated G times; response tokens are embedded by table lookup, never through the
    image-pad scatter, so a sampled `<|image_pad|>` token cannot shift the image rows.
  * The (N, T, V) logits are never materialised: the vocabulary projection, log-sum-exp and the gather
    run over chunks of T under `jax.checkpoint`, so the backward pass recomputes a chunk's logits.

This is the training-side scorer; models/scoring.py (if present) serves evaluation.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.models.scoring import chunked_logprobs
from navimaster_jax.models.vision_index import VisionInputs


class ScoreInputs(NamedTuple):
    """One micro-batch of P prompts × G responses (host numpy or device arrays).

    prompt_ids, prompt_mask: (P, L) int32, left padded.
    positions: (3, P, L) int32 prompt M-RoPE positions.
    start: (P,) int32 rotary position of response token 0 (n_valid + rope_delta).
    pixel_values: (X, C) float32 patches of these prompts' images, or None.
    vision: VisionInputs for those images, or None.
    tokens, mask: (P, G, T) int32 responses and their validity (1 up to and including EOS).
    """

    prompt_ids: Any
    prompt_mask: Any
    positions: Any
    start: Any
    pixel_values: Any
    vision: VisionInputs | None
    tokens: Any
    mask: Any


def chunked_token_logprobs(hidden: jax.Array, head: jax.Array, tokens: jax.Array, chunk: int) -> jax.Array:
    """log softmax(hidden @ head)[tokens] without materialising all logits.

    Args:
      hidden: (N, T, D) hidden states predicting each token.
      head: (D, V) output projection.
      tokens: (N, T) int target ids.
      chunk: positions of T per chunk (T is padded up to a multiple).

    Returns:
      (N, T) float32 log-probs.
    """
    return chunked_logprobs(hidden, head, tokens, chunk)  # the one chunked log-softmax (models/scoring.py)


def response_logprobs(model: Any, batch: ScoreInputs, *, chunk: int = 256) -> jax.Array:
    """log π(response token | prompt, earlier tokens) for every response token.

    Args:
      model: a merged QwenVL (inside jit: `nnx.merge(graphdef, params)`).
      batch: ScoreInputs.
      chunk: vocabulary-projection chunk along T.

    Returns:
      (P·G, T) float32, 0 where mask is 0.
    """
    p, g, t = batch.tokens.shape
    ids = jnp.asarray(batch.prompt_ids)
    emb = None if batch.pixel_values is None else model.visual(batch.pixel_values, batch.vision)
    x_prompt = model.embed(ids, emb)  # (P, L, D)
    table = model.language_model.embed_tokens[...]
    tokens = jnp.asarray(batch.tokens).reshape(p * g, t)
    x_resp = jnp.take(table, tokens, axis=0)  # (N, T, D)
    x = jnp.concatenate([jnp.repeat(x_prompt, g, axis=0), x_resp.astype(x_prompt.dtype)], axis=1)
    resp_mask = jnp.asarray(batch.mask).reshape(p * g, t)
    att = jnp.concatenate([jnp.repeat(jnp.asarray(batch.prompt_mask), g, axis=0), resp_mask], axis=1)
    resp_pos = jnp.asarray(batch.start)[:, None] + jnp.arange(t, dtype=jnp.int32)[None]  # (P, T)
    resp_pos = jnp.broadcast_to(resp_pos[None], (3, p, t))
    pos = jnp.concatenate([jnp.asarray(batch.positions), resp_pos], axis=2)  # (3, P, L + T)
    pos = jnp.repeat(pos, g, axis=1)  # (3, N, L + T)
    hidden, _ = model.language_model(x, pos, att)  # (N, L + T, D)
    length = ids.shape[1]
    h = hidden[:, length - 1 : length - 1 + t]  # (N, T, D): position L−1+s predicts token s
    logp = chunked_token_logprobs(h, model.lm_head_weight(), tokens, chunk)
    return jnp.where(resp_mask > 0, logp, 0.0)


def split_prompts(inputs: Any, index: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """pixel_values rows and grid_thw rows of a subset of prompts of a sampler PrefillInputs.

    Args:
      inputs: `models.sampling.PrefillInputs` of the whole rollout batch.
      index: prompt indices (sorted) of the micro-batch.

    Returns:
      (pixel_values or None, grid_thw (n, 3)).
    """
    if inputs.pixel_values is None:
        return None, np.zeros((0, 3), np.int64)
    patches_per_image = inputs.grid_thw.prod(axis=1)
    img_bounds = np.concatenate([[0], np.cumsum(inputs.images_per_prompt)]).astype(int)
    patch_bounds = np.concatenate([[0], np.cumsum(patches_per_image)]).astype(int)
    rows, grids = [], []
    for i in index:
        a, b = img_bounds[i], img_bounds[i + 1]
        rows.append(inputs.pixel_values[patch_bounds[a] : patch_bounds[b]])
        grids.append(inputs.grid_thw[a:b])
    grid = np.concatenate(grids, 0)
    if len(grid) == 0:
        return None, grid
    return np.concatenate(rows, 0), grid
