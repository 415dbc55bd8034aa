"""Qwen2 decoder with M-RoPE, GQA and a preallocated KV cache (qwen2_5_vl.md §3).

Positions are always explicit: ``positions`` (3, B, L) int rows (temporal, height, width) from
:func:`positions.get_rope_index` (prefill) or ``next + rope_delta`` (decode). Nothing is stored on the
module between calls.

Cache: :class:`KVCache`, per-layer (B, kv_heads, S, head_dim) arrays.

Masks. Without a cache, ``attention_mask`` is (B, L) key validity and attention is causal over the L
tokens. With a cache of S slots, this call writes its L tokens at slots [cache_index, cache_index + L) of
every layer (``lax.dynamic_update_slice``) and ``attention_mask`` is (B, S) validity of *all* slots; query
i sees slot j iff j <= cache_index + i and mask[b, j]. Left padding is just mask 0 on the leading slots.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from einops import rearrange
from flax import nnx

from navimaster_jax.models.config import TextConfig
from navimaster_jax.models.layers import Dense, RMSNorm, masked_softmax, rotate_half

#: The packed layout's prompt block attends in causal query chunks of this many rows (Attention._packed).
PROMPT_QUERY_CHUNK = 192


class KVCache(NamedTuple):
    """Keys and values: one (B, kv_heads, S, head_dim) array per layer in each tuple. A pytree; donate it.

    Layout choices measured on XLA:CPU (tiny 4-layer decoder, B=5, S=328, 128-step decode loop):
    slots on the second-to-last axis let both attention dots read the cache without a transpose (4x faster
    attention than (B, S, KV, hd) in isolation), and separate per-layer arrays avoid the per-step copy XLA
    makes when slicing one layer out of a stacked (layers, …) array (1.6 → 1.2 ms per step).
    """

    k: tuple[jax.Array, ...]
    v: tuple[jax.Array, ...]


class PackedMask(NamedTuple):
    """Masks of the packed group layout (models/scoring.py): each row is a prompt of L tokens followed by
    G responses of T tokens; the shapes carry L, G and T.

    prompt: (P, 1, L, L) boolean, causal over the prompt and its valid (non-padding) keys.
    response: (P·G, 1, T, L + T) boolean: response token s of rollout g sees the valid prompt keys, then
      tokens 0..s of its own rollout (valid ones).
    """

    prompt: jax.Array
    response: jax.Array

    @property
    def group(self) -> int:
        return self.response.shape[0] // self.prompt.shape[0]


def init_cache(cfg: TextConfig, batch: int, max_len: int, dtype: jnp.dtype = jnp.float32) -> KVCache:
    """A zeroed cache for ``batch`` rows of ``max_len`` slots."""
    shape = (batch, cfg.num_kv_heads, max_len, cfg.head_dim)
    return KVCache(
        tuple(jnp.zeros(shape, dtype) for _ in range(cfg.num_layers)),
        tuple(jnp.zeros(shape, dtype) for _ in range(cfg.num_layers)),
    )


def mrope_cos_sin(cfg: TextConfig, positions: jax.Array, dtype: jnp.dtype) -> tuple[jax.Array, jax.Array]:
    """M-RoPE tables (B, L, head_dim): frequency chunk c of mrope_section takes positions from axis c.

    Computed in float32 and cast to the activation dtype, as HF does (text rope then runs in that dtype).
    """
    hd = cfg.head_dim
    inv_freq = 1.0 / (cfg.rope_theta ** (jnp.arange(0, hd, 2, dtype=jnp.float32) / hd))  # (hd/2,)
    freqs = positions.astype(jnp.float32)[..., None] * inv_freq  # (3, B, L, hd/2)
    bounds = [0, *itertools.accumulate(cfg.mrope_section)]
    f = jnp.concatenate([freqs[c, ..., bounds[c] : bounds[c + 1]] for c in range(3)], -1)  # (B, L, hd/2)
    emb = jnp.concatenate([f, f], -1)
    return jnp.cos(emb).astype(dtype), jnp.sin(emb).astype(dtype)


class FusedProjections(NamedTuple):
    """One decoder layer's decode-time fused weights (TextModel.fused_projections).

    qkv: ((D, (2H + 3KV)·hd) kernel, bias) = [q | k | v | rotate_half(q) | rotate_half(k)] columns, so a
      single matmul gives q, k, v and the rotated q, k (RoPE is then one elementwise fusion).
    gate_up: (D, 2F) = [gate | up].
    """

    qkv: tuple[jax.Array, jax.Array]
    gate_up: jax.Array


def _rotate_columns(w: jax.Array, heads: int) -> jax.Array:
    """Columns of a (…, heads·hd) projection permuted/negated so x @ result == rotate_half(x @ w) exactly."""
    h = rearrange(w, "... (h d) -> ... h d", h=heads)
    half = h.shape[-1] // 2
    return rearrange(jnp.concatenate([-h[..., half:], h[..., :half]], -1), "... h d -> ... (h d)")


class Attention(nnx.Module):
    """q/k/v with biases, o without; GQA with repeat_interleave grouping (query head j → kv head j // G)."""

    def __init__(self, cfg: TextConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        d, hd = cfg.hidden_size, cfg.head_dim
        self.q_proj = Dense(d, cfg.num_heads * hd, bias=True, dtype=dtype, rngs=rngs)
        self.k_proj = Dense(d, cfg.num_kv_heads * hd, bias=True, dtype=dtype, rngs=rngs)
        self.v_proj = Dense(d, cfg.num_kv_heads * hd, bias=True, dtype=dtype, rngs=rngs)
        self.o_proj = Dense(cfg.num_heads * hd, d, bias=False, dtype=dtype, rngs=rngs)
        self.heads, self.kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, hd

    def fused_qkv(self) -> tuple[jax.Array, jax.Array]:
        """The (kernel, bias) of FusedProjections.qkv for this layer (a copy of the weights)."""
        wq, wk, wv = self.q_proj.weight(), self.k_proj.weight(), self.v_proj.weight()  # adapters folded in
        bq, bk, bv = self.q_proj.bias[...], self.k_proj.bias[...], self.v_proj.bias[...]
        h, kvh = self.heads, self.kv_heads
        w = jnp.concatenate([wq, wk, wv, _rotate_columns(wq, h), _rotate_columns(wk, kvh)], -1)
        b = jnp.concatenate([bq, bk, bv, _rotate_columns(bq, h), _rotate_columns(bk, kvh)], -1)
        return w, b

    def qkv(
        self, x: jax.Array, cos: jax.Array, sin: jax.Array, fused: tuple[jax.Array, jax.Array] | None = None
    ):
        """q (..., H, hd), k and v (..., KV, hd) of x (..., D), RoPE applied to q and k.

        cos, sin broadcast against (..., heads, hd) (a head axis of size 1). ``fused`` = fused_qkv(): one
        matmul instead of three (decoding); the result is the same up to float rounding.
        """
        h, kvh = self.heads, self.kv_heads
        if fused is None:
            q = rearrange(self.q_proj(x), "... (h d) -> ... h d", h=h)
            k = rearrange(self.k_proj(x), "... (h d) -> ... h d", h=kvh)
            v = rearrange(self.v_proj(x), "... (h d) -> ... h d", h=kvh)
            return q * cos + rotate_half(q) * sin, k * cos + rotate_half(k) * sin, v
        w, b = fused
        proj = rearrange(x @ w + b, "... (h d) -> ... h d", h=2 * h + 3 * kvh)  # (..., 2H + 3KV, hd)
        qk, v, qk_rot = (
            proj[..., : h + kvh, :],
            proj[..., h + kvh : h + 2 * kvh, :],
            proj[..., h + 2 * kvh :, :],
        )
        qk = qk * cos + qk_rot * sin  # RoPE on q and k at once
        return qk[..., :h, :], qk[..., h:, :], v

    def __call__(self, x, cos, sin, mask, layer: int, cache: KVCache | None, cache_index):
        hd = self.head_dim
        q, k, v = self.qkv(x, cos[:, :, None, :], sin[:, :, None, :])  # (B, L, H | KV, hd)
        if isinstance(mask, PackedMask):
            return self.o_proj(self._packed(q, k, v, mask)), None
        if cache is None:
            # No cache (training, scoring, SFT): jax.nn.dot_product_attention on the (B, L, heads, hd)
            # layout, GQA grouped inside (head j → kv head j // G, as here). Measured on XLA:CPU (one
            # stand-in layer, 576 tokens): its backward pass is ≈1.5× faster than the einsums below,
            # which keep the cache's (B, KV, S, hd) layout for decoding.
            out = jax.nn.dot_product_attention(
                q,
                k,
                v,
                mask=mask.reshape(mask.shape[0], 1, *mask.shape[-2:]),
                scale=hd**-0.5,
                implementation="xla",
            )
            return self.o_proj(rearrange(out, "b l h d -> b l (h d)")), None
        start = (0, 0, cache_index, 0)
        k, v = (rearrange(a, "b l k d -> b k l d") for a in (k, v))  # (B, KV, L, hd): the cache layout
        ck = jax.lax.dynamic_update_slice(cache.k[layer], k.astype(cache.k[layer].dtype), start)
        cv = jax.lax.dynamic_update_slice(cache.v[layer], v.astype(cache.v[layer].dtype), start)
        cache = KVCache(
            (*cache.k[:layer], ck, *cache.k[layer + 1 :]), (*cache.v[:layer], cv, *cache.v[layer + 1 :])
        )
        q = rearrange(q, "b l (k g) d -> b k g l d", k=self.kv_heads)
        scores = (
            jnp.einsum("bkgld,bksd->bkgls", q, ck.astype(x.dtype), preferred_element_type=jnp.float32)
            * hd**-0.5
        )
        p = masked_softmax(scores, mask).astype(x.dtype)  # mask (B, 1, 1, L, S)
        out = jnp.einsum("bkgls,bksd->blkgd", p, cv.astype(x.dtype))  # head j = kv*G + g
        return self.o_proj(rearrange(out, "b l k g d -> b l (k g d)")), cache

    def decode_group(self, x, cos, sin, kv: tuple[jax.Array, jax.Array], allowed, slot, fused=None):
        """One decode step of the G rollouts of B prompts over their group caches (models/sampling.py).

        Args:
          x: (N, D) normed inputs, N = B·G, rollout-major within a prompt.
          cos, sin: (N, 1, hd) rotary tables of this step's positions.
          kv: this layer's (B, KV, S, hd) keys and values, S = L + G·T: the prompt once, then the
            rollouts' tokens interleaved step-major (slot L + s·G + g holds rollout g's token s).
          allowed: (B, 1, G, 1, S) bool, which slots each rollout's queries may see at this step.
          slot: first slot of this step's G keys (L + s·G).
          fused: fused_qkv() weights, or None.

        Returns:
          (attention output (N, D), updated (k, v)).
        """
        ck, cv = kv
        b, kvh, n_slots, hd = ck.shape
        g, qn = x.shape[0] // b, self.heads // kvh
        q, k, v = self.qkv(x, cos, sin, fused)  # (N, H, hd), (N, KV, hd)
        # Per KV head, the G rollouts' queries / keys sit together.
        q = rearrange(q, "(b g) (k q) d -> b k (g q) d", b=b, k=kvh)
        ck = jax.lax.dynamic_update_slice(
            ck, rearrange(k, "(b g) k d -> b k g d", b=b).astype(ck.dtype), (0, 0, slot, 0)
        )
        cv = jax.lax.dynamic_update_slice(
            cv, rearrange(v, "(b g) k d -> b k g d", b=b).astype(cv.dtype), (0, 0, slot, 0)
        )
        # All G rollouts of a prompt in ONE (G·Q, hd) x (hd, S) matmul per KV head; the mask keeps each
        # rollout on the shared prompt slots plus its own earlier tokens.
        sc = (
            jnp.einsum("bkqd,bksd->bkqs", q, ck.astype(q.dtype), preferred_element_type=jnp.float32)
            * hd**-0.5
        )
        sc = jnp.where(allowed, sc.reshape(b, kvh, g, qn, n_slots), -jnp.inf)  # (B, KV, G, Q, S)
        e = jnp.exp(sc - sc.max(-1, keepdims=True))
        # Normalise after the value product: (G·Q, hd) divisions instead of (G·Q, S).
        o = jnp.einsum(
            "bkqs,bksd->bkqd", e.reshape(b, kvh, g * qn, n_slots).astype(x.dtype), cv.astype(x.dtype)
        )
        o = o.reshape(b, kvh, g, qn, hd) / e.sum(-1, keepdims=True).astype(x.dtype)
        return self.o_proj(rearrange(o, "b k g q d -> (b g) (k q d)")), (ck, cv)

    def _packed(self, q, k, v, mask: PackedMask):
        """Attention of the packed layout: the prompt over itself, each rollout over prompt + itself.

        Only the blocks a token may see are computed: P·(L² + G·T·(L + T)) scores instead of P·(L + G·T)²
        (≈ half on the stand-in step, L = 256, G = 5, T = 64). The prompt's keys and values are broadcast
        to the G rollouts (KV heads only, cheap); their gradient sums over the G copies.
        """
        p, length = mask.prompt.shape[0], mask.prompt.shape[-1]
        g = mask.group
        scale = self.head_dim**-0.5
        # The prompt block in causal query chunks: chunk [i, i + C) needs only the keys before i + C, so the
        # scores above the diagonal are never computed, and each chunk's (heads, C, i + C) scores stay small.
        # q also holds the responses after the L prompt slots: every span stops at L.
        c = min(PROMPT_QUERY_CHUNK, length)
        spans = [(i, min(i + c, length)) for i in range(0, length, c)]
        h = jnp.concatenate(
            [
                jax.nn.dot_product_attention(
                    q[:, i:e],
                    k[:, :e],
                    v[:, :e],
                    mask=mask.prompt[:, :, i:e, :e],
                    scale=scale,
                    implementation="xla",
                )
                for i, e in spans
            ],
            axis=1,
        )  # (P, L, H, hd)

        def per_rollout(a):  # (P, G·T, heads, hd) -> (P·G, T, heads, hd)
            return rearrange(a[:, length:], "p (g t) h d -> (p g) t h d", g=g)

        def with_prompt(a):  # prompt keys/values repeated for each rollout, then the rollout's own
            return jnp.concatenate([jnp.repeat(a[:, :length], g, axis=0), per_rollout(a)], axis=1)

        r = jax.nn.dot_product_attention(
            per_rollout(q),
            with_prompt(k),
            with_prompt(v),
            mask=mask.response,
            scale=scale,
            implementation="xla",
        )  # (P·G, T, H, hd)
        out = jnp.concatenate([h, rearrange(r, "(p g) t h d -> p (g t) h d", p=p)], axis=1)
        return rearrange(out, "p s h d -> p s (h d)")


class MLP(nnx.Module):
    """down(silu(gate(x)) * up(x)), no biases."""

    def __init__(self, cfg: TextConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        d, f = cfg.hidden_size, cfg.intermediate_size
        self.gate_proj = Dense(d, f, bias=False, dtype=dtype, rngs=rngs)
        self.up_proj = Dense(d, f, bias=False, dtype=dtype, rngs=rngs)
        self.down_proj = Dense(f, d, bias=False, dtype=dtype, rngs=rngs)

    def fused_gate_up(self) -> jax.Array:
        """(D, 2F) [gate | up] kernel (FusedProjections.gate_up)."""
        return jnp.concatenate([self.gate_proj.weight(), self.up_proj.weight()], -1)

    def __call__(self, x, fused_gate_up: jax.Array | None = None):
        if fused_gate_up is None:
            gate, up = self.gate_proj(x), self.up_proj(x)
        else:
            gate, up = jnp.split(x @ fused_gate_up, 2, axis=-1)
        return self.down_proj(jax.nn.silu(gate) * up)


class DecoderLayer(nnx.Module):
    """Pre-norm: h = x + attn(in_norm(x)); out = h + mlp(post_norm(h))."""

    def __init__(self, cfg: TextConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        self.input_layernorm = RMSNorm(cfg.hidden_size, eps=cfg.rms_norm_eps, dtype=dtype)
        self.self_attn = Attention(cfg, dtype=dtype, rngs=rngs)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, eps=cfg.rms_norm_eps, dtype=dtype)
        self.mlp = MLP(cfg, dtype=dtype, rngs=rngs)

    def __call__(self, x, cos, sin, mask, layer, cache, cache_index):
        a, cache = self.self_attn(self.input_layernorm(x), cos, sin, mask, layer, cache, cache_index)
        x = x + a
        return x + self.mlp(self.post_attention_layernorm(x)), cache

    def decode_group(self, x, cos, sin, kv, allowed, slot, fused: FusedProjections | None = None):
        """The same layer for one group-cache decode step (Attention.decode_group): x (N, D)."""
        a, kv = self.self_attn.decode_group(
            self.input_layernorm(x), cos, sin, kv, allowed, slot, None if fused is None else fused.qkv
        )
        x = x + a
        return x + self.mlp(self.post_attention_layernorm(x), None if fused is None else fused.gate_up), kv


def attention_mask_4d(attention_mask: jax.Array, n_query: int, cache_index) -> jax.Array:
    """(B, 1, 1, L, S) boolean: causal (query i sits at slot cache_index + i) AND key validity."""
    s = attention_mask.shape[1]
    qpos = cache_index + jnp.arange(n_query)[:, None]  # (L, 1)
    causal = jnp.arange(s)[None, :] <= qpos  # (L, S)
    return (causal[None] & attention_mask.astype(bool)[:, None, :])[:, None, None]


@nnx.remat
def _remat_layer(layer: DecoderLayer, x, cos, sin, mask):
    """One decoder layer under rematerialisation (training: no cache)."""
    return layer(x, cos, sin, mask, 0, None, 0)[0]


class TextModel(nnx.Module):
    """embed_tokens, decoder layers, final norm (the lm head lives on the full model).

    ``remat`` (static, default False): recompute each layer's activations in the backward pass
    (``nnx.remat`` per layer) when called without a cache; set it before ``nnx.split``.
    """

    def __init__(self, cfg: TextConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        self.cfg = cfg
        self.dtype = dtype
        self.remat = False
        emb = jax.random.normal(rngs.params(), (cfg.vocab_size, cfg.hidden_size), jnp.float32) * 0.02
        self.embed_tokens = nnx.Param(emb.astype(dtype))
        self.layers = nnx.List([DecoderLayer(cfg, dtype=dtype, rngs=rngs) for _ in range(cfg.num_layers)])
        self.norm = RMSNorm(cfg.hidden_size, eps=cfg.rms_norm_eps, dtype=dtype)

    def __call__(
        self,
        x,
        positions,
        attention_mask,
        cache=None,
        cache_index=0,
        return_layers=False,
        packed: PackedMask | None = None,
    ):
        """Decoder over input embeddings.

        Args:
          x: (B, L, D) input embeddings.
          positions: (3, B, L) int M-RoPE positions (a (B, L) array is broadcast to 3 rows).
          attention_mask: (B, L) without cache, (B, S) with cache; 1 = valid key. Ignored with packed.
          cache: optional KVCache; this call's keys/values are written at cache_index.
          cache_index: int or scalar int array, slot of the first token of this call.
          return_layers: also return every layer's output (before the final norm).
          packed: a PackedMask (no cache): rows are prompt + G responses (models/scoring.py), attention
            runs per block instead of causally over the row.

        Returns:
          (hidden (B, L, D) after the final norm, cache or None[, list of per-layer outputs]).
        """
        if positions.ndim == 2:
            positions = jnp.broadcast_to(positions[None], (3, *positions.shape))
        cos, sin = mrope_cos_sin(self.cfg, positions, x.dtype)
        if packed is not None:
            if cache is not None:
                raise ValueError("a packed layout has no cache; call without one")
            mask = packed
        else:
            mask = attention_mask_4d(attention_mask, x.shape[1], cache_index if cache is not None else 0)
        outs = []
        for i, layer in enumerate(self.layers):
            if self.remat and cache is None:
                x = _remat_layer(layer, x, cos, sin, mask)
            else:
                x, cache = layer(x, cos, sin, mask, i, cache, cache_index)
            if return_layers:
                outs.append(x)
        h = self.norm(x)
        return (h, cache, outs) if return_layers else (h, cache)

    def fused_projections(self) -> tuple[FusedProjections, ...]:
        """Per layer, the decode-time fused q/k/v(+rotated) and gate/up weights (copies of the weights;
        the sampler builds them once per decode call, outside its loop, for models where they are small)."""
        return tuple(
            FusedProjections(layer.self_attn.fused_qkv(), layer.mlp.fused_gate_up()) for layer in self.layers
        )

    def decode_group(
        self, x, cos, sin, cache: KVCache, allowed, slot, fused: tuple[FusedProjections, ...] | None = None
    ) -> tuple[jax.Array, KVCache]:
        """One group-cache decode step through every layer and the final norm (DecoderLayer.decode_group).

        Args:
          x: (N, D) embeddings of the tokens fed at this step, N = B·G.
          cos, sin: (N, 1, hd) rotary tables.
          cache: the group caches, per layer (B, KV, L + G·T, hd).
          allowed: (B, 1, G, 1, S) visibility of the slots for each rollout.
          slot: first slot of this step's G keys.
          fused: fused_projections(), or None for the separate kernels.

        Returns:
          (hidden (N, D) after the final norm, updated cache).
        """
        ks, vs = [], []
        for i, layer in enumerate(self.layers):
            x, (k, v) = layer.decode_group(
                x, cos, sin, (cache.k[i], cache.v[i]), allowed, slot, None if fused is None else fused[i]
            )
            ks.append(k)
            vs.append(v)
        return self.norm(x), KVCache(tuple(ks), tuple(vs))
