"""Teacher-forced log-probs of sampled responses, differentiable, for the GRPO ratio, π_old and π_ref.

Packed group layout. For P prompts (left-padded to L) with G responses of T tokens each, row p of the
decoder input is ONE sequence of S = L + G·T tokens: the prompt, then rollout 0's T tokens, rollout 1's, …
Attention runs per block (`packed_mask`, models/text.PackedMask): prompt tokens attend causally within the
prompt; token s of rollout g attends to every valid prompt token and to tokens 0..s of rollout g only, so
no score is computed for a pair that is masked anyway. Because a
causal decoder's prompt states do not depend on what follows, this computes exactly what G separate
[prompt | response] sequences would (models/scoring.py's layout, the test oracle), but the prompt runs
through every layer ONCE per group instead of G times: P·(L + G·T) tokens instead of P·G·(L + T) — for
the stand-in step (L = 256, T = 64, G = 5) 576 instead of 1600, and for the 7B setting (L = 7000, T = 1024)
about 3.3× fewer in projections, MLPs and activation memory. Gradients reach the shared prompt states
from all G rollouts, as the sum over G copies would.

Positions follow the sampler exactly: prompt positions from `get_rope_index`, response token s at
n_valid + rope_delta + s on all three M-RoPE axes (decode-style), so the scores equal the sampler's
untempered log-probs up to float error. The hidden state predicting token 0 of every rollout is the
prompt's last (position L − 1); token s > 0 is predicted by rollout g's slot s − 1.

  * The prompt is embedded once (vision tower over its images, image rows scattered into the image pads);
    response tokens are embedded by table lookup, never through the image-pad scatter, so a sampled
    `<|image_pad|>` token cannot shift the image rows.
  * The (N, T, V) logits are never materialised: models/scoring.chunked_logprobs projects chunks of T
    under `jax.checkpoint`, so the backward pass recomputes a chunk's logits.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.models.scoring import chunked_logprobs
from navimaster_jax.models.text import PackedMask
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


def packed_mask(prompt_mask: jax.Array, resp_mask: jax.Array) -> PackedMask:
    """The masks of the packed layout (module docstring; models/text.PackedMask).

    Args:
      prompt_mask: (P, L) 1 = valid prompt token (left padding 0).
      resp_mask: (P, G, T) 1 = valid response token.

    Returns:
      PackedMask: prompt (P, 1, L, L), response (P·G, 1, T, L + T).
    """
    p, length = prompt_mask.shape
    _, g, t = resp_mask.shape
    pvalid = jnp.asarray(prompt_mask).astype(bool)
    rvalid = jnp.asarray(resp_mask).astype(bool).reshape(p * g, t)
    causal_l = jnp.tril(jnp.ones((length, length), bool))
    causal_t = jnp.tril(jnp.ones((t, t), bool))
    prompt = causal_l[None] & pvalid[:, None, :]  # (P, L, L)
    to_prompt = jnp.broadcast_to(jnp.repeat(pvalid, g, axis=0)[:, None, :], (p * g, t, length))
    response = jnp.concatenate([to_prompt, causal_t[None] & rvalid[:, None, :]], axis=2)  # (P·G, T, L + T)
    return PackedMask(prompt[:, None], response[:, None])


def response_logprobs(model: Any, batch: ScoreInputs, *, chunk: int = 256) -> jax.Array:
    """log π(response token | prompt, earlier tokens) for every response token (packed group layout).

    Args:
      model: a merged QwenVL (inside jit: `nnx.merge(graphdef, params)`).
      batch: ScoreInputs.
      chunk: vocabulary-projection chunk along T.

    Returns:
      (P·G, T) float32, 0 where mask is 0.
    """
    p, g, t = batch.tokens.shape
    ids = jnp.asarray(batch.prompt_ids)
    length = ids.shape[1]
    emb = None if batch.pixel_values is None else model.visual(batch.pixel_values, batch.vision)
    x_prompt = model.embed(ids, emb)  # (P, L, D)
    tokens = jnp.asarray(batch.tokens)  # (P, G, T)
    x_resp = jnp.take(model.language_model.embed_tokens[...], tokens.reshape(p, g * t), axis=0)  # (P, G·T, D)
    x = jnp.concatenate([x_prompt, x_resp.astype(x_prompt.dtype)], axis=1)  # (P, S, D)
    resp_mask = jnp.asarray(batch.mask)
    resp_pos = jnp.asarray(batch.start)[:, None] + jnp.tile(jnp.arange(t, dtype=jnp.int32), g)[None]  # (P, G·T)
    pos = jnp.concatenate([jnp.asarray(batch.positions), jnp.broadcast_to(resp_pos[None], (3, p, g * t))], axis=2)
    mask = packed_mask(jnp.asarray(batch.prompt_mask), resp_mask)
    hidden, _ = model.language_model(x, pos, None, packed=mask)  # (P, S, D)
    d = hidden.shape[-1]
    first = jnp.broadcast_to(hidden[:, length - 1][:, None, None], (p, g, 1, d))  # predicts token 0
    rest = hidden[:, length:].reshape(p, g, t, d)[:, :, : t - 1]  # rollout g's slot s − 1 predicts token s
    h = jnp.concatenate([first, rest], axis=2).reshape(p * g, t, d)
    logp = chunked_logprobs(h, model.lm_head_weight(), tokens.reshape(p * g, t), chunk)
    return jnp.where(resp_mask.reshape(p * g, t) > 0, logp, 0.0)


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
