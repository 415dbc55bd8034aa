"""models/flops.py: the matmul FLOP counter against a hand count of the tiny preset and against XLA itself.

Two independent references:

* a hand count, written out product by product with the tiny preset's numbers (text D = 64, H = 4, KV = 2,
  hd = 16, F = 128, 2 layers, V = 1024; vision width 32, 2 heads of 16, MLP 64, patch row 1176, depth 2
  with block 1 full attention, 2×2 merge, out 64);
* the dot instructions of the lowered HLO of our own model (every dot: 2 · output elements · contracted
  size), which must match EXACTLY, and XLA's ``cost_analysis()['flops']`` of the compiled forward, which
  also counts elementwise work (norms, softmax, RoPE, SiLU) and so must read 0–10 % higher (measured on
  XLA:CPU: +1.8 % text forward, +4 % vision, +4 % packed scorer). The cost analysis of a gradient is NOT
  checked: it omits the first products' unneeded input gradients and adds the chunked head's recompute, so
  it is not 3 × the forward (0.96 × on the packed scorer); 3 × is the documented convention.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from navimaster_jax.models import flops
from navimaster_jax.models.config import from_hf_dict
from navimaster_jax.models.qwen2_5_vl import QwenVL
from navimaster_jax.models.sampling import group_slot_tables
from navimaster_jax.models.scoring import ScoreInputs, response_logprobs
from navimaster_jax.models.standin import get_preset, hf_config
from navimaster_jax.models.text import mrope_cos_sin
from navimaster_jax.models.vision_index import vision_inputs

CFG = from_hf_dict(hf_config(get_preset("tiny")))
GRID = np.array([[1, 16, 16]])  # one 224² image: 256 patches, 64 merged tokens, 4 windows of 64 patches


@pytest.fixture(scope="module")
def model():
    """(graphdef, abstract state): lowering and compiling need shapes only, never the weights."""
    return nnx.split(nnx.eval_shape(lambda: QwenVL(CFG, rngs=nnx.Rngs(0))))


def hand_text_layer(tokens: int, pairs: int, fused: bool = False) -> int:
    """One tiny decoder layer: q (64→64), k, v (64→32 each), o (64→64), gate/up (64→128), down (128→64);
    scores and values: 2 · 16 (hd) per (query, key) pair and head, 4 heads."""
    qkv = 2 * tokens * 64 * (64 + 32 + 32 + (64 + 32 if fused else 0))
    return qkv + 2 * tokens * 64 * 64 + 3 * 2 * tokens * 64 * 128 + 2 * (2 * pairs * 16 * 4)


HAND_VISION = (
    2 * 256 * 1176 * 32  # patch embedding
    + 2 * (2 * 256 * 32 * 96 + 2 * 256 * 32 * 32 + 3 * 2 * 256 * 32 * 64)  # 2 blocks: qkv, proj, SwiGLU
    + 2 * (2 * 4 * 64 * 64 * 16 * 2)  # block 0: 4 windows of 64 patches, 2 heads, scores + values
    + 2 * (2 * 1 * 256 * 256 * 16 * 2)  # block 1: full attention over the 256 patches
    + 2 * 64 * 128 * 128
    + 2 * 64 * 128 * 64  # merger: 64 rows of 4·32 → 128 → 64
)


def test_config_is_the_tiny_preset_the_hand_count_assumes():
    t, v = CFG.text, CFG.vision
    assert (t.hidden_size, t.num_heads, t.num_kv_heads, t.head_dim, t.intermediate_size) == (
        64,
        4,
        2,
        16,
        128,
    )
    assert (t.num_layers, t.vocab_size, v.width, v.num_heads, v.mlp_dim, v.patch_dim) == (
        2,
        1024,
        32,
        2,
        64,
        1176,
    )
    assert (v.depth, v.fullatt_block_indexes, v.merge_size, v.out_dim) == (2, (1,), 2, 64)


def test_vision_matches_hand_count():
    assert vision_inputs(GRID, CFG.vision).window.gather.shape == (4, 64)
    assert flops.vision_flops(CFG, GRID) == HAND_VISION
    assert flops.vision_flops(CFG, None) == flops.vision_flops(CFG, np.zeros((0, 3), int)) == 0
    assert flops.vision_flops(CFG, np.tile(GRID, (3, 1))) == 3 * HAND_VISION  # images are independent


def test_vision_counts_each_block_by_its_attention_kind():
    windowed = dataclasses.replace(CFG, vision=dataclasses.replace(CFG.vision, fullatt_block_indexes=()))
    full_minus_window = 2 * (2 * 1 * 256 * 256 * 16 * 2) - 2 * (2 * 4 * 64 * 64 * 16 * 2)
    assert flops.vision_flops(CFG, GRID) - flops.vision_flops(windowed, GRID) == full_minus_window


def test_qwen2_vl_vision_matches_hand_count_and_xla():
    # Qwen2-VL: fc1/fc2 MLP (two products, not three) and full attention in every block.
    vision = dataclasses.replace(
        CFG.vision, window_size=None, fullatt_block_indexes=(), hidden_act="quick_gelu"
    )
    cfg = dataclasses.replace(CFG, model_type="qwen2_vl", vision=vision)
    hand = (
        2 * 256 * 1176 * 32
        + 2 * (2 * 256 * 32 * 96 + 2 * 256 * 32 * 32 + 2 * 2 * 256 * 32 * 64)
        + 2 * 2 * (2 * 1 * 256 * 256 * 16 * 2)  # 2 blocks × (scores + values), full attention
        + 2 * 64 * 128 * 128
        + 2 * 64 * 128 * 64
    )
    assert flops.vision_flops(cfg, GRID) == hand
    gd, st = nnx.split(nnx.eval_shape(lambda: QwenVL(cfg, rngs=nnx.Rngs(0))))
    vi = vision_inputs(GRID, cfg.vision)
    pv = jax.ShapeDtypeStruct((256, cfg.vision.patch_dim), jnp.float32)
    assert hlo_dot_flops(jax.jit(lambda st, pv: nnx.merge(gd, st).visual(pv, vi)).lower(st, pv)) == hand


def test_forward_matches_hand_count():
    # B = 2 rows of L = 24 tokens, dense causal attention (24 × 24 scores per row), logits everywhere.
    hand = 2 * hand_text_layer(48, 2 * 24 * 24) + 2 * 48 * 64 * 1024
    assert flops.forward_flops(CFG, 24, batch=2) == hand
    # A sampler prefill into a 40-slot cache with only the last position's logits.
    hand = 2 * hand_text_layer(48, 2 * 24 * 40) + 2 * 2 * 64 * 1024 + HAND_VISION
    assert flops.forward_flops(CFG, 24, batch=2, key_len=40, head_positions=1, grid_thw=GRID) == hand


def test_decode_matches_hand_count():
    # 3 steps after a 10-token prompt, 2 rows: a growing cache sees 11, 12, 13 keys.
    hand = 2 * hand_text_layer(6, 2 * (11 + 12 + 13)) + 2 * 6 * 64 * 1024
    assert flops.decode_flops(CFG, 10, 3, batch=2) == hand
    hand = 2 * hand_text_layer(6, 2 * 3 * 50, fused=True) + 2 * 6 * 64 * 1024
    assert flops.decode_flops(CFG, 10, 3, batch=2, cache_len=50, fused=True) == hand


def test_rollout_is_prefill_plus_decode_over_the_group_cache():
    # 1 prompt of L = 24, G = 3, T = 8, the loop stopped after 5 tokens: vision + prefill (24 × 24, last
    # logits) + 4 decode steps of 3 rows over 24 + 3·8 = 48 slots, fused projections.
    prefill = HAND_VISION + 2 * hand_text_layer(24, 24 * 24) + 2 * 1 * 64 * 1024
    decode = 2 * hand_text_layer(12, 12 * 48, fused=True) + 2 * 12 * 64 * 1024
    assert flops.rollout_flops(CFG, 24, 3, 8, steps=5, grid_thw=GRID) == prefill + decode
    full = flops.rollout_flops(CFG, 24, 3, 8, grid_thw=GRID)
    assert full - prefill == 2 * hand_text_layer(21, 21 * 48, fused=True) + 2 * 21 * 64 * 1024


def test_packed_score_matches_hand_count():
    # 1 prompt of 24 + 3 responses of 8: 48 tokens; 24² prompt scores + 3·8·(24 + 8) response scores.
    hand = HAND_VISION + 2 * hand_text_layer(48, 24 * 24 + 3 * 8 * 32) + 2 * 24 * 64 * 1024
    assert flops.packed_score_flops(CFG, 24, 3, 8, grid_thw=GRID) == hand
    # T = 10 in chunks of 4 pads the head to 12 positions per response.
    padded = flops.packed_score_flops(CFG, 24, 3, 10, chunk=4)
    assert padded - flops.packed_score_flops(CFG, 24, 3, 10, chunk=10) == 2 * 3 * 2 * 64 * 1024
    assert flops.forward_backward_flops(hand) == 3 * hand


_DEF = re.compile(r"^\s*(?:ROOT )?([\w.\-]+) = \w+\[([\d,]*)\]")
_DOT = re.compile(
    r"^\s*(?:ROOT )?[\w.\-]+ = \w+\[([\d,]*)\]\S* dot\(([\w.\-]+), [\w.\-]+\)"
    r".*lhs_contracting_dims=\{([\d,]*)\}"
)


def hlo_dot_flops(lowered) -> int:
    """Σ 2 · output size · contracted size over the dot instructions of a lowered (unoptimised) module."""
    text = lowered.as_text(dialect="hlo")
    dims = lambda s: [int(x) for x in s.split(",") if x]  # noqa: E731
    shapes = {m.group(1): dims(m.group(2)) for m in map(_DEF.match, text.splitlines()) if m}
    total, n = 0, 0
    for line in text.splitlines():
        if " dot(" not in line:
            continue
        m = _DOT.match(line)
        assert m, f"unparsed dot: {line[:200]}"
        lhs = shapes[m.group(2)]
        total += 2 * int(np.prod(dims(m.group(1)))) * int(np.prod([lhs[i] for i in dims(m.group(3))]))
        n += 1
    assert n > 0
    return total


def _cost(lowered) -> float:
    ca = lowered.compile().cost_analysis()
    return float((ca[0] if isinstance(ca, list) else ca)["flops"])


def test_forward_equals_the_dots_xla_runs_and_its_cost_analysis(model):
    gd, st = model
    length = 24

    def fwd(st, ids, pos, mask):
        return nnx.merge(gd, st)(ids, pos, mask)[0]

    ids, mask = jnp.zeros((2, length), jnp.int32), jnp.ones((2, length), jnp.int32)
    lowered = jax.jit(fwd).lower(st, ids, jnp.zeros((3, 2, length), jnp.int32), mask)
    count = flops.forward_flops(CFG, length, batch=2)
    assert hlo_dot_flops(lowered) == count
    assert 1.0 <= _cost(lowered) / count < 1.10


def test_vision_and_packed_scorer_equal_the_dots_xla_runs(model):
    gd, st = model
    vi = vision_inputs(GRID, CFG.vision)
    pv = jnp.zeros((256, CFG.vision.patch_dim))
    lowered = jax.jit(lambda st, pv: nnx.merge(gd, st).visual(pv, vi)).lower(st, pv)
    assert hlo_dot_flops(lowered) == flops.vision_flops(CFG, GRID)

    p, length, g, t = 1, 80, 3, 8
    ids = np.ones((p, length), np.int32)
    ids[0, 4:68] = CFG.image_token_id  # the image's 64 merged tokens
    batch = ScoreInputs(
        ids,
        np.ones((p, length), np.int32),
        np.zeros((3, p, length), np.int32),
        np.full((p,), length, np.int32),
        pv,
        vi,
        np.ones((p, g, t), np.int32),
        np.ones((p, g, t), np.int32),
    )
    lowered = jax.jit(lambda st, b: response_logprobs(nnx.merge(gd, st), b)).lower(st, batch)
    assert hlo_dot_flops(lowered) == flops.packed_score_flops(CFG, length, g, t, grid_thw=GRID)


def test_decode_step_equals_the_dots_of_the_sampler_step(model):
    gd, st = model
    b, g, length, t = 1, 3, 16, 8
    slots = length + g * t
    owner, _ = group_slot_tables(length, g, t)
    allowed = jnp.broadcast_to(jnp.asarray(owner < g), (b, 1, g, 1, slots))  # every slot visible

    def step(st, x, cache):
        m = nnx.merge(gd, st)
        cos, sin = mrope_cos_sin(CFG.text, jnp.zeros((3, b * g, 1), jnp.int32), x.dtype)  # (N, 1, hd)
        fused = m.language_model.fused_projections()
        h, _ = m.language_model.decode_group(x, cos, sin, cache, allowed, length, fused)
        return h @ m.lm_head_weight()

    cache = jax.eval_shape(lambda: nnx.merge(gd, st).init_cache(b, slots))
    lowered = jax.jit(step).lower(st, jax.ShapeDtypeStruct((b * g, CFG.text.hidden_size), jnp.float32), cache)
    # fused_projections() itself is a concatenation (no dot), so the step is exactly one decode step.
    assert hlo_dot_flops(lowered) == flops.decode_flops(
        CFG, length, 1, batch=b * g, cache_len=slots, fused=True
    )
