"""THE teacher-forced scorer: log π(response token | prompt, earlier tokens), differentiable.

One function, :func:`response_logprobs`, serves every teacher-forced pass: the GRPO update (policy
log-probs under grad), π_old recomputation and π_ref (no grad, :class:`Scorer` or the trainer's jit), SFT
(G = 1, optionally with a stop-gradient prompt) and ``Policy.score``.

Packed group layout. For P prompts (left-padded to L) with G responses of T tokens each, row p of the
decoder input is ONE sequence of S = L + G·T tokens: the prompt, then rollout 0's T tokens, rollout 1's, …
Attention runs per block (:func:`packed_mask`, ``models.text.PackedMask``): prompt tokens attend causally
within the prompt; token s of rollout g attends to every valid prompt token and to tokens 0..s of rollout
g only, so no score is computed for a pair that is masked anyway. Because a causal decoder's prompt states
do not depend on what follows, this computes exactly what G separate [prompt | response] sequences would
(the test oracle in tests/oracles.py), but the prompt runs through every layer ONCE per group: P·(L + G·T)
tokens instead of P·G·(L + T) — for the stand-in step (L = 256, T = 64, G = 5) 576 instead of 1600.
Gradients reach the shared prompt states from all G rollouts, as the sum over G copies would.

Positions follow the sampler exactly: prompt positions from ``get_rope_index``, response token s at
n_valid + rope_delta + s on all three M-RoPE axes (decode-style), so the scores equal the sampler's
untempered log-probs up to float error. The hidden state predicting token 0 of every rollout is the
prompt's last (slot L − 1); token s > 0 is predicted by rollout g's slot s − 1.

  * The prompt is embedded once (vision tower over its images, image rows scattered into the image pads);
    response tokens are embedded by table lookup, never through the image-pad scatter, so a sampled
    ``<|image_pad|>`` token cannot shift the image rows.
  * The (N, T, V) logits are never materialised: :func:`chunked_logprobs` projects chunks of T under
    ``jax.checkpoint``, so the backward pass recomputes a chunk's logits.
  * ``prompt_gradient=False``: slots [0, L − 1) (and the vision tower) run as a KV-cache prefill under
    ``stop_gradient``, then [last prompt token | responses] attend to that cache; same values, but no
    gradient reaches the prompt's representations (SFT on CPU: ≈2.5× cheaper on ~900-token prompts).

Values where the response mask is 0 are 0.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from einops import rearrange
from flax import nnx

from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.sampling import PrefillInputs
from navimaster_jax.models.text import PackedMask
from navimaster_jax.models.vision_index import VisionInputs, vision_inputs

#: Response positions per vocabulary-projection chunk (the (N, chunk, V) logits block that exists at once).
DEFAULT_CHUNK = 256


class ScoreInputs(NamedTuple):
    """P prompts × G responses (host numpy or device arrays).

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


def score_inputs(
    prompts: PrefillInputs,
    tokens: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    index: np.ndarray | None = None,
    config: ModelConfig | None = None,
) -> ScoreInputs:
    """The scorer inputs of B prompts and their G responses each, or of a subset of the prompts.

    Args:
      prompts: from ``sampling.prepare_prompts`` (B prompts), e.g. the rollout's own.
      tokens: (B, G, T) response ids.
      mask: (B, G, T) validity; None = every token valid.
      index: sorted prompt indices of a micro-batch (with just their images); None = all B.
      config: the model config, needed with ``index`` to rebuild the subset's vision indices.

    Returns:
      ScoreInputs.
    """
    tokens = np.asarray(tokens)
    b = prompts.input_ids.shape[0]
    if tokens.ndim != 3 or tokens.shape[0] != b:
        raise ValueError(f"responses must be (B={b}, G, T), got shape {tokens.shape}")
    mask = np.ones(tokens.shape, np.int32) if mask is None else np.asarray(mask)
    if mask.shape != tokens.shape:
        raise ValueError(f"response mask shape {mask.shape} != tokens shape {tokens.shape}")
    start = (prompts.n_valid + prompts.rope_deltas).astype(np.int32)
    if index is None:
        return ScoreInputs(
            prompts.input_ids,
            prompts.attention_mask,
            prompts.positions,
            start,
            prompts.pixel_values,
            prompts.vision,
            tokens.astype(np.int32),
            mask.astype(np.int32),
        )
    if config is None:
        raise ValueError("score_inputs(index=...) needs the model config to index the images")
    idx = np.asarray(index)
    pv, grid = _prompt_images(prompts, idx)
    return ScoreInputs(
        prompts.input_ids[idx],
        prompts.attention_mask[idx],
        prompts.positions[:, idx],
        start[idx],
        pv,
        None if pv is None else vision_inputs(grid, config.vision),
        tokens[idx].astype(np.int32),
        mask[idx].astype(np.int32),
    )


def _prompt_images(inputs: PrefillInputs, index: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """pixel_values rows and grid_thw rows of a subset of prompts (None, empty grid without images)."""
    if inputs.pixel_values is None:
        return None, np.zeros((0, 3), np.int64)
    img_bounds = np.concatenate([[0], np.cumsum(inputs.images_per_prompt)]).astype(int)
    patch_bounds = np.concatenate([[0], np.cumsum(inputs.grid_thw.prod(axis=1))]).astype(int)
    rows = [inputs.pixel_values[patch_bounds[img_bounds[i]] : patch_bounds[img_bounds[i + 1]]] for i in index]
    grid = np.concatenate([inputs.grid_thw[img_bounds[i] : img_bounds[i + 1]] for i in index], 0)
    return (np.concatenate(rows, 0), grid) if len(grid) else (None, grid)


def chunked_logprobs(
    hidden: jax.Array, weight: jax.Array, targets: jax.Array, chunk_size: int = DEFAULT_CHUNK
) -> jax.Array:
    """log_softmax(hidden @ weight)[targets] without materialising the (N, T, V) logits; differentiable.

    Args:
      hidden: (N, T, D) final-norm hidden states predicting each target.
      weight: (D, V) output projection.
      targets: (N, T) int token ids.
      chunk_size: positions per chunk c; T is padded up to a multiple of c.

    Returns:
      (N, T) float32 log-probs.
    """
    n, t = hidden.shape[:2]
    if targets.shape != (n, t):
        raise ValueError(f"targets shape {targets.shape} != hidden's (N, T) = {(n, t)}")
    c = max(1, min(int(chunk_size), t))
    n_chunks = -(-t // c)
    pad = n_chunks * c - t
    h = rearrange(jnp.pad(hidden, ((0, 0), (0, pad), (0, 0))), "n (k c) d -> k n c d", c=c)
    y = rearrange(jnp.pad(targets, ((0, 0), (0, pad))), "n (k c) -> k n c", c=c)

    @jax.checkpoint
    def one(h_c, y_c):  # (N, c, D), (N, c): the backward pass recomputes this chunk's logits
        logits = jnp.einsum("ncd,dv->ncv", h_c, weight, preferred_element_type=jnp.float32)  # (N, c, V)
        picked = jnp.take_along_axis(logits, y_c[..., None], -1)[..., 0]
        return picked - jax.nn.logsumexp(logits, -1)

    _, out = jax.lax.scan(lambda carry, xs: (carry, one(*xs)), None, (h, y))  # (n_chunks, N, c)
    return rearrange(out, "k n c -> n (k c)")[:, :t]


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
    rvalid = rearrange(jnp.asarray(resp_mask).astype(bool), "p g t -> (p g) t")
    causal_l = jnp.tril(jnp.ones((length, length), bool))
    causal_t = jnp.tril(jnp.ones((t, t), bool))
    prompt = causal_l[None] & pvalid[:, None, :]  # (P, L, L)
    to_prompt = jnp.broadcast_to(jnp.repeat(pvalid, g, axis=0)[:, None, :], (p * g, t, length))
    response = jnp.concatenate([to_prompt, causal_t[None] & rvalid[:, None, :]], axis=2)  # (P·G, T, L + T)
    return PackedMask(prompt[:, None], response[:, None])


def response_logprobs(
    model: Any, batch: ScoreInputs, *, chunk: int = DEFAULT_CHUNK, prompt_gradient: bool = True
) -> jax.Array:
    """log π(response token | prompt, earlier tokens) for every response token (module docstring).

    Args:
      model: a merged QwenVL (inside jit: ``nnx.merge(graphdef, params)``).
      batch: ScoreInputs of P prompts × G responses.
      chunk: vocabulary-projection chunk along T.
      prompt_gradient: False = the prompt and its images are a stop-gradient prefix.

    Returns:
      (P·G, T) float32, rollout g of prompt p at row p·G + g, 0 where the mask is 0.
    """
    tokens = jnp.asarray(batch.tokens)  # (P, G, T)
    resp_mask = rearrange(jnp.asarray(batch.mask), "p g t -> (p g) t")
    hidden = (_packed_hidden if prompt_gradient else _prefix_hidden)(model, batch)  # (P·G, T, D)
    logp = chunked_logprobs(hidden, model.lm_head_weight(), rearrange(tokens, "p g t -> (p g) t"), chunk)
    return jnp.where(resp_mask > 0, logp, 0.0)


def _packed_hidden(model: Any, batch: ScoreInputs) -> jax.Array:
    """(P·G, T, D) states predicting each response token: one packed forward, gradient everywhere."""
    p, g, t = batch.tokens.shape
    ids = jnp.asarray(batch.prompt_ids)
    length = ids.shape[1]
    emb = None if batch.pixel_values is None else model.visual(batch.pixel_values, batch.vision)
    x_prompt = model.embed(ids, emb)  # (P, L, D)
    flat = rearrange(jnp.asarray(batch.tokens), "p g t -> p (g t)")
    x_resp = jnp.take(model.language_model.embed_tokens[...], flat, axis=0)  # (P, G·T, D)
    x = jnp.concatenate([x_prompt, x_resp.astype(x_prompt.dtype)], axis=1)  # (P, S, D)
    resp_pos = (
        jnp.asarray(batch.start)[:, None] + jnp.tile(jnp.arange(t, dtype=jnp.int32), g)[None]
    )  # (P, G·T)
    pos = jnp.concatenate(
        [jnp.asarray(batch.positions), jnp.broadcast_to(resp_pos[None], (3, p, g * t))], axis=2
    )
    mask = packed_mask(jnp.asarray(batch.prompt_mask), jnp.asarray(batch.mask))
    hidden, _ = model.language_model(x, pos, None, packed=mask)  # (P, S, D)
    d = hidden.shape[-1]
    first = jnp.broadcast_to(hidden[:, length - 1][:, None, None], (p, g, 1, d))  # predicts token 0
    rest = rearrange(hidden[:, length:], "p (g t) d -> p g t d", g=g)[:, :, : t - 1]  # slot s − 1 predicts s
    return rearrange(jnp.concatenate([first, rest], axis=2), "p g t d -> (p g) t d")


def _prefix_hidden(model: Any, batch: ScoreInputs) -> jax.Array:
    """(P·G, T, D) like _packed_hidden, with slots [0, L − 1) and the vision tower as a stop-gradient prefill.

    The second pass starts at the last prompt token, so the state that predicts response token 0 (and
    its key and value) is differentiated; response rows attend to the G-times repeated prefix cache.
    """
    p, g, t = batch.tokens.shape
    ids = jnp.asarray(batch.prompt_ids)
    length = ids.shape[1]
    pmask = jnp.asarray(batch.prompt_mask)
    pos = jnp.asarray(batch.positions)
    rmask = rearrange(jnp.asarray(batch.mask), "p g t -> (p g) t")
    emb = None if batch.pixel_values is None else model.visual(batch.pixel_values, batch.vision)
    cache = model.init_cache(p, length + t)
    kv_mask = jnp.pad(pmask, ((0, 0), (0, t)))
    _, cache = model.hidden_states(ids[:, : length - 1], pos[:, :, : length - 1], kv_mask, emb, cache, 0)
    cache = jax.tree.map(lambda a: jnp.repeat(jax.lax.stop_gradient(a), g, axis=0), cache)  # (P·G, KV, S, hd)
    last = jnp.repeat(ids[:, length - 1 :], g, axis=0)  # (P·G, 1): the last prompt token, a text token
    ids2 = jnp.concatenate(
        [last, rearrange(jnp.asarray(batch.tokens), "p g t -> (p g) t")], axis=1
    )  # (P·G, 1 + T)
    start = jnp.repeat(jnp.asarray(batch.start), g)[:, None]  # (P·G, 1)
    pos2 = jnp.concatenate(
        [
            jnp.repeat(pos[:, :, length - 1 :], g, axis=1),
            jnp.broadcast_to((start + jnp.arange(t))[None], (3, p * g, t)),
        ],
        axis=2,
    )
    mask2 = jnp.concatenate([jnp.repeat(pmask, g, axis=0), rmask.astype(pmask.dtype)], axis=1)  # (P·G, L + T)
    h, _ = model.hidden_states(ids2, pos2, mask2, None, cache, length - 1)
    return h[:, :t]


class Scorer:
    """Jitted :func:`response_logprobs` (no grad) over (graphdef, state): one compile per input shape.

    Args:
      graphdef: ``nnx.split(model)[0]``.
      chunk: vocabulary-projection chunk along T.
    """

    def __init__(self, graphdef: Any, chunk: int = DEFAULT_CHUNK):
        self.graphdef = graphdef
        self.chunk = int(chunk)
        self.trace_counts: Counter = Counter()
        self._fn = jax.jit(self._impl)

    def _impl(self, state, inputs: ScoreInputs):
        self.trace_counts["score"] += 1
        return response_logprobs(nnx.merge(self.graphdef, state), inputs, chunk=self.chunk)

    def score(self, state: Any, inputs: ScoreInputs) -> np.ndarray:
        """(P, G, T) float32 log-probs of ``inputs``' responses under ``state`` (0 where masked)."""
        p, g, t = np.shape(inputs.tokens)
        return np.asarray(self._fn(state, inputs)).reshape(p, g, t)
