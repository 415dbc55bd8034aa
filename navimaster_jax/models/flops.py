"""Exact matmul FLOP counts of Qwen2.5-VL / Qwen2-VL at a given shape (for achieved GFLOP/s, peak share).

Convention. Only matrix products are counted, 2·m·n·k each: the text projections (q, k, v, o), the MLPs,
attention scores (q·kᵀ) and values (p·v), the LM head, and in the vision tower the patch embedding, every
block's qkv / proj / MLP / attention and the merger. Norms, RoPE, softmax, biases, activations, gathers and
the optimizer are left out (O(tokens·width) each; XLA's own cost analysis counts them, so it reads a few
per cent higher, see tests/test_flops.py).

The counts are of what our kernels EXECUTE at that shape, padding and masked entries included:

* dense attention (``jax.nn.dot_product_attention``, the KV-cache einsums) computes every (query, key)
  score of its block, masked or not: a causal forward over L tokens costs L² scores per head, a prefill
  into a cache of S slots L·S, the sampler's decode step the whole preallocated group cache;
* the packed scorer (models/scoring.py) computes only its blocks: the prompt over itself (L²) and each
  rollout over prompt + itself (T·(L + T));
* the vision tower attends within its padded segment blocks (vision_index.SegmentLayout: Σ W² per block);
* the sampler's fused decode projection has (2H + 3KV)·hd output columns (q, k, v and the rotated q, k).

Forward + backward = 3 × the forward (the backward runs two products per forward product, one for the
input's gradient and one for the weight's). This is the usual "model FLOPs" convention: recomputation
(``remat``, the chunked LM head's ``jax.checkpoint``) is NOT counted, so a step with remat executes more
than this figure, and the input-gradient of the very first product is counted although nothing needs it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from navimaster_jax.models.config import ModelConfig, TextConfig
from navimaster_jax.models.scoring import DEFAULT_CHUNK
from navimaster_jax.models.vision_index import vision_inputs

__all__ = [
    "decode_flops",
    "forward_backward_flops",
    "forward_flops",
    "packed_score_flops",
    "rollout_flops",
    "vision_flops",
]


def _mm(m: int, k: int, n: int) -> int:
    """FLOPs of an (m, k) @ (k, n) product."""
    return 2 * int(m) * int(k) * int(n)


def _layer_dense(t: TextConfig, tokens: int, fused_qkv: bool = False) -> int:
    """One decoder layer's projections and MLP over ``tokens`` rows (attention products excluded)."""
    d, hd = t.hidden_size, t.head_dim
    qkv_cols = (2 * t.num_heads + 3 * t.num_kv_heads if fused_qkv else t.num_heads + 2 * t.num_kv_heads) * hd
    return (
        _mm(tokens, d, qkv_cols)  # q, k, v (+ rotated q, k when fused)
        + _mm(tokens, t.num_heads * hd, d)  # o
        + 3 * _mm(tokens, d, t.intermediate_size)  # gate, up, down
    )


def _attention(t: TextConfig, pairs: int) -> int:
    """One decoder layer's scores + values for ``pairs`` (query, key) pairs summed over rows."""
    return 2 * _mm(pairs, t.head_dim, t.num_heads)  # q·kᵀ and p·v, each 2·hd FLOPs per pair and head


def _head(t: TextConfig, positions: int) -> int:
    return _mm(positions, t.hidden_size, t.vocab_size)


def vision_flops(config: ModelConfig, grid_thw: Any) -> int:
    """Matmul FLOPs of one vision-tower forward over the images of ``grid_thw``.

    Args:
      config: the model config.
      grid_thw: (n_images, 3) int (t, h, w) patch grids, as the processor returns them; empty or None
        means no image (0).

    Returns:
      FLOPs of patch embedding, every block (window or full attention over the padded segment blocks
      the tower builds) and the merger.
    """
    if grid_thw is None or np.size(grid_thw) == 0:
        return 0
    v = config.vision
    grid = np.asarray(grid_thw, np.int64).reshape(-1, 3)
    inputs = vision_inputs(grid, v)
    n = int(inputs.full.scatter.size)  # patch rows
    w, unit = v.width, v.merge_size**2
    mlp = (3 if config.model_type == "qwen2_5_vl" else 2) * _mm(n, w, v.mlp_dim)  # SwiGLU or fc1/fc2
    total = _mm(n, v.patch_dim, w)
    for i in range(v.depth):
        full = v.window_size is None or i in v.fullatt_block_indexes
        segs, width = (inputs.full if full else inputs.window).gather.shape  # (S, W) padded blocks
        attn = 2 * _mm(segs * width * width, v.head_dim, v.num_heads)
        total += _mm(n, w, 3 * w) + _mm(n, w, w) + mlp + attn
    merged = n // unit
    return total + _mm(merged, w * unit, w * unit) + _mm(merged, w * unit, v.out_dim)


def forward_flops(
    config: ModelConfig,
    seq_len: int,
    *,
    batch: int = 1,
    key_len: int | None = None,
    head_positions: int | None = None,
    grid_thw: Any = None,
) -> int:
    """Matmul FLOPs of a forward over ``batch`` sequences of ``seq_len`` tokens (a prefill, or a training
    forward in the plain [prompt ; response] layout).

    Args:
      config: the model config.
      seq_len: L, tokens per sequence (image pads included).
      batch: B sequences.
      key_len: keys each query's scores are computed against; None = L (a dense causal forward without a
        cache computes the whole L × L block), the cache length for a prefill into a preallocated cache.
      head_positions: positions per sequence projected to the vocabulary; None = all L (a full forward),
        1 for a sampler prefill (only the last position's logits).
      grid_thw: the (n_images, 3) grids of every image the forward encodes (vision_flops), or None.

    Returns:
      FLOPs.
    """
    t = config.text
    tokens = batch * seq_len
    keys = seq_len if key_len is None else key_len
    per_layer = _layer_dense(t, tokens) + _attention(t, tokens * keys)
    heads = seq_len if head_positions is None else head_positions
    return vision_flops(config, grid_thw) + t.num_layers * per_layer + _head(t, batch * heads)


def decode_flops(
    config: ModelConfig,
    context_len: int,
    n_steps: int,
    *,
    batch: int = 1,
    cache_len: int | None = None,
    fused: bool = False,
) -> int:
    """Matmul FLOPs of ``n_steps`` KV-cache decode steps, one new token per row per step, logits included.

    Args:
      config: the model config.
      context_len: tokens already in the cache before step 0 (the prompt).
      n_steps: decode steps (forward passes of one token per row).
      batch: rows decoded together.
      cache_len: None = a growing cache (transformers' DynamicCache): step i's query attends the
        context_len + i + 1 keys that exist then. An int = a preallocated cache whose every slot is
        scored at every step (our sampler's group cache: S = L + G·T).
      fused: the projections are the sampler's fused q/k/v/rotated weights (models.text.FusedProjections).

    Returns:
      FLOPs.
    """
    t = config.text
    if cache_len is None:  # Σ_i (context_len + i + 1) keys per row
        pairs = batch * (n_steps * (context_len + 1) + n_steps * (n_steps - 1) // 2)
    else:
        pairs = batch * n_steps * cache_len
    rows = batch * n_steps
    return t.num_layers * (_layer_dense(t, rows, fused) + _attention(t, pairs)) + _head(t, rows)


def rollout_flops(
    config: ModelConfig,
    prompt_len: int,
    group: int,
    max_new_tokens: int,
    *,
    prompts: int = 1,
    steps: int | None = None,
    grid_thw: Any = None,
    fused: bool = True,
) -> int:
    """Matmul FLOPs of one ``Sampler.generate`` call with the shared prompt cache (models/sampling.py).

    The vision tower and the prefill run once per prompt (into an L-slot cache, last-position logits
    give token 0); then ``steps − 1`` decode steps of all B·G rows, each scoring every slot of the
    S = L + G·T group cache.

    Args:
      config: the model config.
      prompt_len: L, the bucketed (padded) prompt length.
      group: G rollouts per prompt.
      max_new_tokens: T, the static response length (sizes the group cache).
      prompts: B prompts in the call.
      steps: tokens the decode loop produced (``SampleOutput.steps`` / ``Generations.steps``: the longest
        response; it stops early once every row has ended); None = T.
      grid_thw: grids of the B prompts' images, or None.
      fused: the sampler fused its projections (``Sampler.fuse_weights``).

    Returns:
      FLOPs.
    """
    steps = max_new_tokens if steps is None else steps
    prefill = forward_flops(
        config, prompt_len, batch=prompts, key_len=prompt_len, head_positions=1, grid_thw=grid_thw
    )
    slots = prompt_len + group * max_new_tokens
    decode = decode_flops(
        config, prompt_len, max(steps - 1, 0), batch=prompts * group, cache_len=slots, fused=fused
    )
    return prefill + decode


def packed_score_flops(
    config: ModelConfig,
    prompt_len: int,
    group: int,
    response_len: int,
    *,
    prompts: int = 1,
    grid_thw: Any = None,
    chunk: int = DEFAULT_CHUNK,
) -> int:
    """Matmul FLOPs of ``scoring.response_logprobs`` (the packed group layout, ``prompt_gradient=True``).

    Each of the P rows holds the prompt once and its G responses: P·(L + G·T) tokens through every layer,
    attention per block (the prompt over itself, each rollout over prompt + itself), the vocabulary
    projection over the P·G·T response positions (T padded up to a multiple of the chunk).

    Args:
      config: the model config.
      prompt_len: L, the padded prompt length.
      group: G responses per prompt.
      response_len: T, the padded response length.
      prompts: P prompts.
      grid_thw: grids of the P prompts' images, or None.
      chunk: the scorer's vocabulary-projection chunk along T.

    Returns:
      FLOPs of one forward; ``forward_backward_flops`` of it for a training step.
    """
    t = config.text
    length, g, n = prompt_len, group, response_len
    tokens = prompts * (length + g * n)
    pairs = prompts * (length * length + g * n * (length + n))
    c = max(1, min(int(chunk), n))
    padded = -(-n // c) * c
    layers = t.num_layers * (_layer_dense(t, tokens) + _attention(t, pairs))
    return vision_flops(config, grid_thw) + layers + _head(t, prompts * g * padded)


def forward_backward_flops(forward: int) -> int:
    """Forward + backward matmul FLOPs of a training step: 3 × ``forward`` (module docstring: the backward
    counts two products per forward product, recomputation is not counted)."""
    return 3 * int(forward)
