"""Slow reference implementations that production code is tested against (never imported by the library).

`separate_logprobs`: the teacher-forced scorer written the plain way — one causal [prompt | response] row
per response, the prompt (and its images) repeated G times, an unchunked log-softmax over the full logits.
The production scorer (models/scoring.py, packed group layout, chunked, optional stop-gradient prompt)
must equal it in value and gradient; this oracle itself runs the model's ordinary causal forward, which
tests/test_model_parity.py checks against transformers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.models.scoring import ScoreInputs


def full_logprobs(hidden: jax.Array, weight: jax.Array, targets: jax.Array) -> jax.Array:
    """Unchunked: log_softmax(hidden @ weight)[targets], (N, T) float32."""
    logits = jnp.einsum("ntd,dv->ntv", hidden, weight, preferred_element_type=jnp.float32)
    return jnp.take_along_axis(jax.nn.log_softmax(logits, -1), targets[..., None], -1)[..., 0]


class SeparateInputs(NamedTuple):
    """N = P·G rows of [prompt ; response]; row p·G + g is rollout g of prompt p."""

    input_ids: np.ndarray  # (N, L + T)
    positions: np.ndarray  # (3, N, L + T)
    attention_mask: np.ndarray  # (N, L + T): prompt padding 0, response 1
    targets: np.ndarray  # (N, T)
    pixel_values: np.ndarray | None  # the P prompts' images, once each
    vision: Any
    image_index: np.ndarray  # rows of the per-prompt image embeddings each of the N rows uses, in order


def separate_inputs(batch: ScoreInputs, image_rows: Sequence[int]) -> SeparateInputs:
    """The packed batch as separate rows; `image_rows[p]` = merged image tokens of prompt p."""
    ids, pmask, pos = (np.asarray(a) for a in (batch.prompt_ids, batch.prompt_mask, batch.positions))
    tokens = np.asarray(batch.tokens)
    p, g, t = tokens.shape
    resp = tokens.reshape(p * g, t)
    start = np.repeat(np.asarray(batch.start), g)
    resp_pos = np.broadcast_to((start[:, None] + np.arange(t))[None], (3, p * g, t))
    offsets = np.concatenate([[0], np.cumsum(image_rows)]).astype(np.int64)
    index = [np.arange(offsets[i], offsets[i + 1]) for i in range(p) for _ in range(g)]
    return SeparateInputs(
        np.concatenate([np.repeat(ids, g, 0), resp], 1).astype(np.int32),
        np.concatenate([np.repeat(pos, g, 1), resp_pos], 2).astype(np.int32),
        np.concatenate([np.repeat(pmask, g, 0), np.ones_like(resp)], 1).astype(np.int32),
        resp.astype(np.int32),
        batch.pixel_values,
        batch.vision,
        np.concatenate(index).astype(np.int32) if index else np.zeros((0,), np.int32),
    )


def separate_logprobs(model: Any, inputs: SeparateInputs, image_embeds: jax.Array | None = None) -> jax.Array:
    """(N, T) log-probs of each row's response after its own copy of the prompt (plain causal forward).

    Image rows go only into the PROMPT's image-pad slots, so a response holding the image-pad id is an
    ordinary token. `image_embeds` (per-prompt rows) may be given to skip the vision tower.
    """
    t = inputs.targets.shape[1]
    prompt_len = inputs.input_ids.shape[1] - t
    ids = jnp.asarray(inputs.input_ids)
    if image_embeds is None and inputs.pixel_values is not None:
        image_embeds = model.visual(jnp.asarray(inputs.pixel_values), inputs.vision)
    x = jnp.take(model.language_model.embed_tokens[...], ids, axis=0)  # (N, S, D)
    if image_embeds is not None and len(inputs.image_index):
        rows = jnp.take(image_embeds, jnp.asarray(inputs.image_index), axis=0).astype(x.dtype)
        n, s, d = x.shape
        is_img = ((ids == model.config.image_token_id) & (jnp.arange(s) < prompt_len)[None]).reshape(-1)
        k = jnp.clip(jnp.cumsum(is_img) - 1, 0, rows.shape[0] - 1)  # the k-th image slot takes row k
        x = jnp.where(is_img[:, None], jnp.take(rows, k, axis=0), x.reshape(-1, d)).reshape(n, s, d)
    h, _ = model.language_model(x, jnp.asarray(inputs.positions), jnp.asarray(inputs.attention_mask))
    hidden = h[:, prompt_len - 1 : prompt_len + t - 1]  # position i predicts token i + 1
    return full_logprobs(hidden, model.lm_head_weight(), jnp.asarray(inputs.targets))
