"""Logits / hidden-state / vision parity of the JAX QwenVL with transformers' PyTorch models (float32).

Each oracle is a tiny random HF model with large weights, saved with save_pretrained and loaded through
our loader (so loading is exercised too). Tolerance on non-pad positions: max|Δ| ≤ 1e-4·max|ref|.
"""

from __future__ import annotations

import functools

import hf_oracle as O
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.positions import decode_positions, get_rope_index
from navimaster_jax.models.vision_index import vision_inputs


@pytest.fixture(autouse=True, scope="module")
def _highest_precision():
    """fp32 parity needs full-precision matmuls (TF32/bf16 passes on GPU/TPU); scoped to this module."""
    with jax.default_matmul_precision("highest"):
        yield


REL = 1e-4


def close(ours, ref, mask=None, rel=REL, what=""):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (what, ours.shape, ref.shape)
    if mask is not None:
        ours, ref = ours[mask.astype(bool)], ref[mask.astype(bool)]
    err, scale = np.abs(ours - ref).max(), np.abs(ref).max()
    assert err <= rel * scale, f"{what}: max|Δ|={err:.3g} > {rel}·{scale:.3g}"


def _setup(tmp_path_factory, cfg, name):
    m = O.hf_model(cfg)
    d = tmp_path_factory.mktemp(name)
    m.save_pretrained(d)
    model, mcfg = load_pretrained(d)
    return m, model, mcfg


@pytest.fixture(scope="module")
def q25(tmp_path_factory):
    return _setup(tmp_path_factory, O.config("qwen2_5_vl"), "q25")


@pytest.fixture(scope="module")
def q25_tied(tmp_path_factory):
    return _setup(tmp_path_factory, O.config("qwen2_5_vl", tie_word_embeddings=True), "q25t")


@pytest.fixture(scope="module")
def q2(tmp_path_factory):
    return _setup(tmp_path_factory, O.config("qwen2_vl"), "q2")


_JIT = {}


def _jitted(model):
    """One jitted (vision + decoder + head) function per model: a compile per input shape, not per op."""
    if id(model) not in _JIT:
        graphdef, state = nnx.split(model)

        @jax.jit
        def fwd(state, pv, vis, ids, pos, mask):
            m = nnx.merge(graphdef, state)
            emb = None if pv is None else m.visual(pv, vis)
            h, _, layers = m.hidden_states(ids, pos, mask, emb, return_layers=True)
            return m.logits(h), h, layers, emb

        _JIT[id(model)] = (fwd, state, model)  # keep the model alive so its id stays unique
    fwd, state, _ = _JIT[id(model)]
    return functools.partial(fwd, state)


def ours_forward(model, cfg, ids, mask, grids, pv):
    pos, _ = get_rope_index(
        ids,
        image_token_id=O.IMG,
        video_token_id=O.VID,
        image_grid_thw=grids,
        attention_mask=mask,
        spatial_merge_size=cfg.vision.merge_size,
    )
    vis = vision_inputs(grids, cfg.vision) if len(grids) else None
    logits, h, layers, emb = _jitted(model)(None if vis is None else pv, vis, ids, pos, mask)
    return np.asarray(logits), h, layers, emb, pos


def check_all(hf, model, cfg, ids, mask, grids, pv, hf_positions=None):
    ref_logits, ref_hidden, ref_img = O.hf_forward(hf, ids, mask, grids, pv, hf_positions)
    logits, h, layers, emb, _ = ours_forward(model, cfg, ids, mask, grids, pv)
    if ref_img is not None:
        close(emb, ref_img, rel=2e-5, what="vision tower output")  # tanh-GELU alone gives 1.7e-4
    n = len(layers)
    for i in range(n - 1):
        close(layers[i], ref_hidden[i + 1], mask, what=f"decoder layer {i}")
    close(h, ref_hidden[n], mask, what="final norm")
    close(logits, ref_logits, mask, what="logits")


# grids (t, h, w) in patches; window 56 px → 2 merged units: merged 3×4 has a divisible width (padded
# window column), 2×2 divisible both ways, 3×5 and 5×2 not divisible / divisible mixes.
@pytest.mark.slow
@pytest.mark.parametrize("fixture", ["q25", "q2"])
def test_one_image(request, fixture):
    hf, model, cfg = request.getfixturevalue(fixture)
    ids, mask, grids, pv = O.build_batch([[3, (1, 6, 8), 4]])
    check_all(hf, model, cfg, ids, mask, grids, pv)


@pytest.mark.slow
@pytest.mark.parametrize("fixture", ["q25", "q2"])
def test_several_images_left_padding(request, fixture):
    hf, model, cfg = request.getfixturevalue(fixture)
    # (2, 4, 6): two frames; full attention is per frame and windows never cross frames
    rows = [[2, (1, 4, 4), 3, (1, 6, 10), 2], [5, (1, 10, 4), 1, (2, 4, 6)], [4]]
    ids, mask, grids, pv = O.build_batch(rows, seed=1)
    assert (mask[1:] == 0).any()  # rows 1 and 2 are left padded
    check_all(hf, model, cfg, ids, mask, grids, pv)


@pytest.mark.slow
@pytest.mark.slow
@pytest.mark.parametrize("fixture", ["q25", "q2"])
def test_query_chunked_vision_attention(request, fixture, monkeypatch):
    """Segments longer than vision.QUERY_CHUNK attend in query chunks: still HF's numbers, and the same
    values and gradients as one unchunked block (several images of unequal sizes, a partial last chunk)."""
    from navimaster_jax.models import vision

    hf, model, cfg = request.getfixturevalue(fixture)
    rows = [[2, (1, 4, 4), 3, (1, 6, 10), 2], [5, (1, 10, 4), 1, (2, 4, 6)]]  # up to 60 patches a frame
    ids, mask, grids, pv = O.build_batch(rows, seed=4)
    vis = vision_inputs(grids, cfg.vision)
    graphdef, state = nnx.split(model)

    def tower(st):
        return nnx.merge(graphdef, st).visual(jnp.asarray(pv), vis)

    def run():  # a fresh trace each time: QUERY_CHUNK is read while tracing
        loss = lambda st: jnp.sum(jnp.sin(tower(st)))  # noqa: E731
        return jax.jit(tower)(state), jax.jit(jax.grad(loss))(state)

    monkeypatch.setattr(vision, "QUERY_CHUNK", 10**6)
    whole, whole_grad = run()
    monkeypatch.setattr(vision, "QUERY_CHUNK", 16)
    assert max(vis.full.gather.shape[1], vis.window.gather.shape[1]) > 16  # the chunked path runs
    chunked, chunked_grad = run()
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(whole), rtol=1e-6, atol=1e-7)
    for a, b in zip(jax.tree.leaves(chunked_grad), jax.tree.leaves(whole_grad), strict=True):
        scale = float(np.abs(np.asarray(b)).max()) or 1.0  # dK, dV sum over the chunks in another order
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6 * scale)
    check_all(hf, model, cfg, ids, mask, grids, pv)  # HF parity with 16-row chunks


def test_text_only_left_padding(q25):
    hf, model, cfg = q25
    ids, mask, grids, pv = O.build_batch([[9], [5]], seed=2)
    # HF forward without grids would use arange positions over pads; pass generate's cumsum(mask)-1 form.
    pos, deltas = get_rope_index(ids, image_token_id=O.IMG, attention_mask=mask)
    assert (deltas == 0).all()
    check_all(hf, model, cfg, ids, mask, grids, pv, hf_positions=pos)


@pytest.mark.slow
def test_tied_head(q25_tied):
    hf, model, cfg = q25_tied
    assert cfg.tie_word_embeddings and model.lm_head is None
    np.testing.assert_array_equal(
        model.lm_head_weight(), np.asarray(model.language_model.embed_tokens[...]).T
    )
    ids, mask, grids, pv = O.build_batch([[2, (1, 8, 8), 3]], seed=3)
    check_all(hf, model, cfg, ids, mask, grids, pv)


@pytest.mark.slow
def test_jit_prefill_and_cached_decode_match_full_forward(q25):
    """Prefill into a KV cache then decode 3 tokens one by one (jit over graphdef/state) == full forward."""
    _, model, cfg = q25
    ids, mask, grids, pv = O.build_batch([[3, (1, 4, 6), 2], [6]], seed=5)
    new = np.random.default_rng(6).integers(3, 90, size=(2, 3))
    full_ids = np.concatenate([ids, new], 1)
    full_mask = np.concatenate([mask, np.ones_like(new)], 1)
    emb = model.encode_images(jnp.asarray(pv), grids)
    ref, *_ = ours_forward(model, cfg, full_ids, full_mask, grids, pv)

    graphdef, state = nnx.split(model)

    traces = []

    @jax.jit
    def step(state, cache, ids, pos, kv_mask, emb, index):
        traces.append(ids.shape)  # runs only when jit traces
        return nnx.merge(graphdef, state)(ids, pos, kv_mask, emb, cache, index)

    b, n = ids.shape
    s = n + 3
    kv_mask = np.concatenate([mask, np.zeros((b, 3), mask.dtype)], 1)
    pos, deltas = get_rope_index(ids, image_token_id=O.IMG, image_grid_thw=grids, attention_mask=mask)
    cache = model.init_cache(b, s)
    logits, cache = step(state, cache, ids, pos, kv_mask, emb, 0)
    close(logits, ref[:, :n], mask, what="prefill logits")
    for t in range(3):
        kv_mask[:, n + t] = 1
        p = decode_positions(mask.sum(1), deltas, t)
        logits, cache = step(state, cache, new[:, t : t + 1], p, kv_mask, None, n + t)
        close(logits[:, 0], ref[:, n + t], what=f"decode step {t}")
    assert traces == [(b, n), (b, 1)]  # one trace for prefill, one for every decode step (index is traced)


@pytest.mark.slow
def test_bf16_logits_within_tolerance_of_fp32(q25, tmp_path):
    """bf16 weights/activations vs fp32: documented tolerance 5e-2·max|logits| (bf16 has 8 mantissa bits)."""
    hf, model, cfg = q25
    hf.save_pretrained(tmp_path)
    m16, _ = load_pretrained(tmp_path, dtype=jnp.bfloat16)
    assert m16.language_model.embed_tokens[...].dtype == jnp.bfloat16
    ids, mask, grids, pv = O.build_batch([[3, (1, 6, 8), 4]])
    ref, *_ = ours_forward(model, cfg, ids, mask, grids, pv)
    got, *_ = ours_forward(m16, cfg, ids, mask, grids, pv)
    assert got.dtype == jnp.bfloat16
    close(got.astype(np.float32), ref, rel=5e-2, what="bf16 logits")


@pytest.mark.slow
def test_image_count_mismatch_is_an_error(q25):
    _, model, cfg = q25
    ids, mask, grids, pv = O.build_batch([[3, (1, 4, 4), 4]])
    emb = ours_forward(model, cfg, ids, mask, grids, pv)[3]
    with pytest.raises(ValueError, match="4 image tokens in input_ids but 3 image embeddings"):
        model.embed(ids, emb[:-1])
    with pytest.raises(ValueError, match="pixel_values shape"):
        model.encode_images(jnp.asarray(pv[:-4]), grids)
    pos = np.zeros((3, *ids.shape), np.int32)
    with pytest.raises(ValueError, match=r"positions must be \(3, B, L\)"):
        model(ids, pos[:, :, :-1], mask, emb)
    with pytest.raises(ValueError, match="with a cache it covers every slot"):
        model(ids, pos, mask, emb, model.init_cache(1, ids.shape[1] + 4), 0)
    with pytest.raises(ValueError, match="grid_thw rows must be positive"):
        model.encode_images(jnp.asarray(pv), np.array([[1, 3, 4]]))


@pytest.mark.slow
def test_remat_gives_identical_gradients(q25):
    """set_remat(True) changes memory, not maths: loss and grads equal the plain model's."""
    _, model, cfg = q25
    ids, mask, grids, pv = O.build_batch([[2, (1, 4, 4), 3]], seed=7)
    pos, _ = get_rope_index(ids, image_token_id=O.IMG, image_grid_thw=grids, attention_mask=mask)
    vis = vision_inputs(grids, cfg.vision)

    def loss(m):
        logits, _ = m(ids, pos, mask, m.visual(jnp.asarray(pv), vis))
        return jnp.mean(jax.nn.log_softmax(logits.astype(jnp.float32))[..., 0])

    graphdef, state = nnx.split(model)
    grads = []
    for on in (False, True):
        m = nnx.merge(graphdef, state)
        m.set_remat(on)
        gd, st = nnx.split(m)
        grads.append(jax.jit(jax.grad(lambda st, gd=gd: loss(nnx.merge(gd, st))))(st))
    for (p, a), (_, b) in zip(nnx.to_flat_state(grads[0]), nnx.to_flat_state(grads[1])):
        close(b.get_value(), a.get_value(), rel=1e-4, what=f"grad {p}")  # fusion order differs: 1e-6 noise
