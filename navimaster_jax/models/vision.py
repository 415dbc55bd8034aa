"""Vision towers of Qwen2.5-VL and Qwen2-VL as one NNX module (qwen2_5_vl.md §2).

Qwen2.5-VL blocks: RMSNorm (eps 1e-6), biased SwiGLU, window attention except in
``fullatt_block_indexes``; merger ln_q is RMSNorm. Qwen2-VL blocks: LayerNorm, QuickGELU fc1/fc2 MLP,
full (per-frame) attention everywhere; merger ln_q is LayerNorm. Both: linear patch embedding over
1176-wide rows, 2-D rotary applied in float32 over the whole head, non-causal attention within segments (packed blocks)
with a float32 softmax, merger Linear → erf GELU → Linear, then the reverse window permutation.

The data-dependent indices come from :func:`vision_index.vision_inputs` on the host, so
``VisionTower.__call__(pixel_values, inputs)`` is jittable for fixed shapes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from einops import rearrange
from flax import nnx

from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.layers import Dense, LayerNorm, RMSNorm, masked_softmax, rotate_half
from navimaster_jax.models.vision_index import SegmentLayout, VisionInputs

VISION_EPS = 1e-6  # hard-coded in HF for every vision norm
QUERY_CHUNK = 128  # segments longer than this attend in query chunks of this many rows


class VisionAttention(nnx.Module):
    """Fused qkv attention restricted to segments (windows or frames)."""

    def __init__(self, width: int, heads: int, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        self.qkv = Dense(width, 3 * width, bias=True, dtype=dtype, rngs=rngs)
        self.proj = Dense(width, width, bias=True, dtype=dtype, rngs=rngs)
        self.heads = heads

    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, seg: SegmentLayout) -> jax.Array:
        d = x.shape[-1]
        q, k, v = rearrange(
            self.qkv(x), "n (three h d) -> three n h d", three=3, h=self.heads
        )  # (N, H, hd) each
        c, s = cos[:, None, :], sin[:, None, :]  # float32, broadcast over heads
        q = (q.astype(jnp.float32) * c + rotate_half(q.astype(jnp.float32)) * s).astype(x.dtype)
        k = (k.astype(jnp.float32) * c + rotate_half(k.astype(jnp.float32)) * s).astype(x.dtype)
        gather = jnp.asarray(seg.gather)
        qb, kb, vb = q[gather], k[gather], v[gather]  # (S, W, H, hd): one padded block per segment
        scale = (d // self.heads) ** -0.5
        valid = jnp.asarray(seg.valid)[:, None, None, :]

        def attend(qc):  # (S, Q, H, hd) queries against the whole segment
            scores = jnp.einsum("sqhd,skhd->shqk", qc, kb, preferred_element_type=jnp.float32) * scale
            p = masked_softmax(scores, valid).astype(x.dtype)
            return jnp.einsum("shqk,skhd->sqhd", p, vb)

        # Long segments (full attention over a big image) in query chunks: their scores stay in cache.
        width = qb.shape[1]
        chunks = [attend(qb[:, i : i + QUERY_CHUNK]) for i in range(0, width, QUERY_CHUNK)]
        out = chunks[0] if len(chunks) == 1 else jnp.concatenate(chunks, axis=1)
        out = rearrange(out, "s q h d -> (s q) (h d)")  # (S·W, D), padding included
        return self.proj(out[jnp.asarray(seg.scatter)])  # back to (N, D), padding dropped


class VisionMLP(nnx.Module):
    """Qwen2.5-VL: down(silu(gate(x)) * up(x)), all biased. Qwen2-VL: fc2(quick_gelu(fc1(x)))."""

    def __init__(self, width: int, hidden: int, *, gated: bool, dtype: jnp.dtype, rngs: nnx.Rngs):
        self.gated = gated
        if gated:
            self.gate_proj = Dense(width, hidden, bias=True, dtype=dtype, rngs=rngs)
            self.up_proj = Dense(width, hidden, bias=True, dtype=dtype, rngs=rngs)
            self.down_proj = Dense(hidden, width, bias=True, dtype=dtype, rngs=rngs)
        else:
            self.fc1 = Dense(width, hidden, bias=True, dtype=dtype, rngs=rngs)
            self.fc2 = Dense(hidden, width, bias=True, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.gated:
            return self.down_proj(jax.nn.silu(self.gate_proj(x)) * self.up_proj(x))
        h = self.fc1(x)
        return self.fc2(h * jax.nn.sigmoid(1.702 * h))


class VisionBlock(nnx.Module):
    """Pre-norm block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, cfg: ModelConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        v = cfg.vision
        qwen25 = cfg.model_type == "qwen2_5_vl"
        norm = RMSNorm if qwen25 else LayerNorm
        self.norm1 = norm(v.width, eps=VISION_EPS, dtype=dtype)
        self.norm2 = norm(v.width, eps=VISION_EPS, dtype=dtype)
        self.attn = VisionAttention(v.width, v.num_heads, dtype=dtype, rngs=rngs)
        self.mlp = VisionMLP(v.width, v.mlp_dim, gated=qwen25, dtype=dtype, rngs=rngs)

    def __call__(self, x, cos, sin, seg):
        x = x + self.attn(self.norm1(x), cos, sin, seg)
        return x + self.mlp(self.norm2(x))


class PatchMerger(nnx.Module):
    """ln_q, concatenate each 2x2 block's 4 rows, Linear(4D, 4D) → erf GELU → Linear(4D, out)."""

    def __init__(self, cfg: ModelConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        v = cfg.vision
        norm = RMSNorm if cfg.model_type == "qwen2_5_vl" else LayerNorm
        self.ln_q = norm(v.width, eps=VISION_EPS, dtype=dtype)
        self.unit = v.merge_size**2
        h = v.width * self.unit
        self.mlp_0 = Dense(h, h, bias=True, dtype=dtype, rngs=rngs)
        self.mlp_2 = Dense(h, v.out_dim, bias=True, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        y = rearrange(self.ln_q(x), "(n m) d -> n (m d)", m=self.unit)  # (N/4, 4D): each 2×2 block's rows
        return self.mlp_2(jax.nn.gelu(self.mlp_0(y), approximate=False))


@nnx.remat
def _remat_block(blk: VisionBlock, x, cos, sin, seg):
    return blk(x, cos, sin, seg)


class VisionTower(nnx.Module):
    """pixel_values (N, C·T·P·P) + host indices → merged image embeddings (N/4, out_dim), raster order.

    ``remat`` (static, default False): rematerialise each block in the backward pass.
    """

    def __init__(self, cfg: ModelConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        v = cfg.vision
        self.remat = False
        self.windowed = cfg.model_type == "qwen2_5_vl"
        self.fullatt = tuple(v.fullatt_block_indexes)
        self.unit = v.merge_size**2
        self.patch_embed = Dense(v.patch_dim, v.width, bias=False, dtype=dtype, rngs=rngs)
        self.blocks = nnx.List([VisionBlock(cfg, dtype=dtype, rngs=rngs) for _ in range(v.depth)])
        self.merger = PatchMerger(cfg, dtype=dtype, rngs=rngs)
        self.head_dim = v.head_dim
        self.rope_theta = v.rope_theta

    def __call__(self, pixel_values: jax.Array, inputs: VisionInputs) -> jax.Array:
        """Run the tower.

        Args:
          pixel_values: (N, C·T·P·P) float; images concatenated in grid order.
          inputs: host indices from ``vision_inputs(grid_thw, cfg.vision)`` (numpy or jnp arrays).

        Returns:
          (N/4, out_dim) image embeddings, images concatenated, merge blocks in raster order.
        """
        w = self.patch_embed.kernel
        x = self.patch_embed(pixel_values.astype(w.dtype))  # (N, D); pixels rounded to the weight dtype
        if self.windowed:  # window order, whole 2×2 merge units at a time
            x = rearrange(
                rearrange(x, "(u m) d -> u m d", m=self.unit)[inputs.window_index], "u m d -> (u m) d"
            )
        half = self.head_dim // 2  # h and w each rotate half the head: hd/4 frequencies each
        inv_freq = 1.0 / (self.rope_theta ** (jnp.arange(0, half, 2, dtype=jnp.float32) / half))
        freqs = rearrange(
            jnp.asarray(inputs.rot_pos, jnp.float32)[:, :, None] * inv_freq, "n a f -> n (a f)"
        )  # (N, hd/2)
        emb = jnp.concatenate([freqs, freqs], -1)  # (N, hd)
        cos, sin = jnp.cos(emb), jnp.sin(emb)
        for i, blk in enumerate(self.blocks):
            full = (not self.windowed) or i in self.fullatt
            seg = inputs.full if full else inputs.window
            x = _remat_block(blk, x, cos, sin, seg) if self.remat else blk(x, cos, sin, seg)
        merged = self.merger(x)  # (N/4, out)
        if self.windowed:
            merged = merged[inputs.reverse_index]
        return merged
