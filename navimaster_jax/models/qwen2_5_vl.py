"""The full Qwen2.5-VL / Qwen2-VL policy as one Flax NNX module, with a functional forward API.

API (everything explicit, nothing cached on the module):

* ``model.encode_images(pixel_values (P, C·T·P·P), grid_thw (n, 3) numpy) -> (N_img, D)``: host indices
  (vision_index.py) + the vision tower. For jit, call ``vision_inputs(grid_thw, cfg.vision)`` on the host
  and jit ``model.visual(pixel_values, inputs)``; shapes then depend only on the grids.
* ``model(input_ids (B, L), positions (3, B, L), attention_mask, image_embeds=None, cache=None,
  cache_index=0) -> (logits (B, L, V), cache)``: image embeddings are scattered into the
  ``<|image_pad|>`` slots in row-major order over (B, L); positions come from
  ``positions.get_rope_index`` (prefill) or ``positions.decode_positions`` (decode). Without a cache,
  attention_mask is (B, L); with a cache (``init_cache``) it is (B, S) over all cache slots, and the L
  tokens are written at slots [cache_index, cache_index + L). Returns the updated cache (None if none).
* ``model.hidden_states(...)`` same arguments, returns (hidden (B, L, D) after the final norm, cache), so
  a chunked log-softmax can be done outside against ``model.lm_head_weight()`` (D, V) — the embedding
  table transposed when the head is tied.
* For a jitted decode loop: ``graphdef, state = nnx.split(model)`` and jit a function of (state, cache, …)
  that calls ``nnx.merge(graphdef, state)(…)``; donate the cache. ``cache_index`` may be a traced scalar.

dtype: parameters and activations in ``dtype`` (float32 or bfloat16); norm statistics, softmax and the
vision rotary in float32. Logits come out in ``dtype``; cast to float32 before a log-softmax.
Videos are not wired in (image_embeds only); get_rope_index supports video grids.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.layers import Dense
from navimaster_jax.models.text import KVCache, TextModel, init_cache
from navimaster_jax.models.vision import VisionTower
from navimaster_jax.models.vision_index import vision_inputs


class QwenVL(nnx.Module):
    """Vision tower + Qwen2 decoder + LM head; ``config.model_type`` picks Qwen2.5-VL or Qwen2-VL."""

    def __init__(self, config: ModelConfig, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs | None = None):
        rngs = rngs if rngs is not None else nnx.Rngs(0)
        self.config = config
        self.dtype = dtype
        self.visual = VisionTower(config, dtype=dtype, rngs=rngs)
        self.language_model = TextModel(config.text, dtype=dtype, rngs=rngs)
        t = config.text
        self.lm_head = (
            None
            if config.tie_word_embeddings
            else Dense(t.hidden_size, t.vocab_size, bias=False, dtype=dtype, rngs=rngs)
        )

    def encode_images(self, pixel_values: jax.Array, grid_thw: np.ndarray) -> jax.Array:
        """Image embeddings (Σ t·h·w/m², D) for images concatenated along the rows of pixel_values.

        Args:
          pixel_values: (P, C·T·P·P) float, P = Σ t·h·w.
          grid_thw: (n, 3) concrete integer grids (host array).

        Returns:
          (N_img, D) in the model dtype.
        """
        inputs = vision_inputs(np.asarray(grid_thw), self.config.vision)
        if pixel_values.shape != (inputs.full.scatter.size, self.config.vision.patch_dim):
            raise ValueError(
                f"pixel_values shape {tuple(pixel_values.shape)} does not match grid_thw "
                f"(expects ({inputs.full.scatter.size}, {self.config.vision.patch_dim}))"
            )
        return self.visual(pixel_values, inputs)

    def embed(self, input_ids: jax.Array, image_embeds: jax.Array | None = None) -> jax.Array:
        """Token embeddings (B, L, D) with image rows scattered into the image-pad slots."""
        table = self.language_model.embed_tokens[...]
        x = jnp.take(table, input_ids, axis=0)  # (B, L, D)
        if image_embeds is None:
            return x
        b, n, d = x.shape
        is_img = (input_ids == self.config.image_token_id).reshape(-1)  # (B·L,)
        if not isinstance(is_img, jax.core.Tracer):
            count = int(is_img.sum())
            if count != image_embeds.shape[0]:
                raise ValueError(
                    f"{count} image tokens in input_ids but {image_embeds.shape[0]} image embeddings"
                )
        # k-th image-pad slot (row-major over batch, sequence) takes image row k: a gather, static shapes.
        idx = jnp.clip(jnp.cumsum(is_img) - 1, 0, image_embeds.shape[0] - 1)
        rows = jnp.take(image_embeds.astype(x.dtype), idx, axis=0)  # (B·L, D)
        return jnp.where(is_img[:, None], rows, x.reshape(-1, d)).reshape(b, n, d)

    def hidden_states(
        self,
        input_ids,
        positions,
        attention_mask,
        image_embeds=None,
        cache=None,
        cache_index=0,
        return_layers: bool = False,
    ):
        """Final-norm hidden states (B, L, D) and the updated cache; see the module docstring.

        With ``return_layers`` a third element lists every decoder layer's output (before the norm).
        """
        b, n = input_ids.shape
        positions, attention_mask = jnp.asarray(positions), jnp.asarray(attention_mask)
        if positions.shape not in ((3, b, n), (b, n)):
            raise ValueError(f"positions must be (3, B, L) = (3, {b}, {n}), got {positions.shape}")
        slots = n if cache is None else cache.k[0].shape[2]
        if attention_mask.shape != (b, slots):
            raise ValueError(
                f"attention_mask must be (B, {'L' if cache is None else 'S'}) = ({b}, {slots}), "
                f"got {attention_mask.shape}"
                + ("" if cache is None else " (with a cache it covers every slot)")
            )
        x = self.embed(input_ids, image_embeds)
        return self.language_model(x, positions, attention_mask, cache, cache_index, return_layers)

    def lm_head_weight(self) -> jax.Array:
        """(D, V) output projection: the lm_head kernel, or the embedding table transposed when tied."""
        if self.lm_head is None:
            return self.language_model.embed_tokens[...].T
        return self.lm_head.kernel[...]

    def logits(self, hidden: jax.Array) -> jax.Array:
        """hidden (..., D) -> logits (..., V) in the model dtype."""
        return hidden @ self.lm_head_weight()

    def __call__(
        self,
        input_ids,
        positions,
        attention_mask,
        image_embeds=None,
        cache: KVCache | None = None,
        cache_index=0,
    ):
        """Logits (B, L, V) and the updated cache (None without one)."""
        h, cache = self.hidden_states(input_ids, positions, attention_mask, image_embeds, cache, cache_index)
        return self.logits(h), cache

    def set_remat(self, on: bool = True) -> None:
        """Rematerialise every vision block and decoder layer in the backward pass (call before nnx.split)."""
        self.visual.remat = on
        self.language_model.remat = on

    def init_cache(self, batch: int, max_len: int) -> KVCache:
        """A zeroed KV cache: per layer (batch, kv_heads, max_len, head_dim) keys and values, model dtype."""
        return init_cache(self.config.text, batch, max_len, self.dtype)
