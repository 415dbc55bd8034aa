"""The update step on fixed inputs: exact micro-batch accumulation, frozen subsets, non-finite skip, masks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from navimaster_jax.models import load_pretrained, scoring
from navimaster_jax.models.positions import get_rope_index
from navimaster_jax.models.scoring import chunked_logprobs
from navimaster_jax.models.standin import write_standin
from navimaster_jax.models.vision_index import vision_inputs
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.train.config import OptimConfig
from navimaster_jax.train.logprobs import ScoreInputs, packed_mask, response_logprobs
from navimaster_jax.train.state import create_state, make_optimizer, path_str, trainable_mask
from navimaster_jax.train.update import UpdateBatch, Updater

L, T, G = 24, 4, 2
GRID = np.array([[1, 4, 4]])  # 16 patches → 4 merged image tokens per prompt


def optim(**kw) -> OptimConfig:
    base = dict(learning_rate=1e-2, schedule="constant", warmup_steps=0, end_learning_rate=0.0, weight_decay=0.01,
                b1=0.9, b2=0.999, eps=1e-8, max_grad_norm=1.0, trainable="full")
    return OptimConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    m, cfg = load_pretrained(write_standin(str(tmp_path_factory.mktemp("m")), preset="tiny", seed=1))
    return nnx.split(m), cfg


def make_batch(cfg, prompts: list[int], seed: int = 0) -> UpdateBatch:
    """Prompts with one image each, G random responses, fixed advantages; `prompts` picks rows of a pool."""
    rng = np.random.default_rng(seed)
    pool = max(4, max(prompts) + 1)
    ids = rng.integers(10, 900, (pool, L)).astype(np.int32)
    ids[:, 8:12] = cfg.image_token_id
    mask = np.ones((pool, L), np.int32)
    mask[1, :5] = 0  # a left-padded row
    ids[1, :5] = 0
    grid = np.repeat(GRID, pool, 0)
    pos, deltas = get_rope_index(ids, image_token_id=cfg.image_token_id, video_token_id=cfg.video_token_id,
                                 image_grid_thw=grid, attention_mask=mask, spatial_merge_size=2)
    pv = rng.normal(size=(pool, 16, cfg.vision.patch_dim)).astype(np.float32)
    tokens = rng.integers(10, 900, (pool, G, T)).astype(np.int32)
    rmask = np.ones((pool, G, T), np.int32)
    rmask[0, 1, 2:] = 0
    old = rng.normal(-6.5, 0.1, (pool, G, T)).astype(np.float32)
    adv = np.concatenate([np.array([[1.0, -1.0], [0.5, -0.5], [0.7, -0.7], [-1.0, 1.0]], np.float32),
                          rng.normal(size=(pool - 4, G)).astype(np.float32)])
    idx = np.asarray(prompts)
    n = len(idx) * G
    score = ScoreInputs(ids[idx], mask[idx], pos[:, idx], (mask.sum(1) + deltas)[idx].astype(np.int32),
                        pv[idx].reshape(-1, cfg.vision.patch_dim), vision_inputs(grid[idx], cfg.vision),
                        tokens[idx], rmask[idx])
    return UpdateBatch(score, old[idx].reshape(n, T), old[idx].reshape(n, T) + 0.05, adv[idx].reshape(n))


def norms_of(batches):
    m = np.concatenate([np.asarray(b.score.mask) for b in batches])
    return np.array([m.sum(), (m.sum(-1) > 0).sum(), T], np.float32)


def test_chunked_logprobs_match_full_log_softmax():
    rng = np.random.default_rng(0)
    h = jnp.asarray(rng.normal(size=(3, 7, 8)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(8, 11)), jnp.float32)
    tok = jnp.asarray(rng.integers(0, 11, (3, 7)))
    want = jnp.take_along_axis(jax.nn.log_softmax(h @ w, -1), tok[..., None], -1)[..., 0]
    for chunk in (1, 3, 7, 100):
        np.testing.assert_allclose(chunked_logprobs(h, w, tok, chunk), want, rtol=1e-5, atol=1e-5)


def separate_sequences(score: ScoreInputs, image_rows: int) -> scoring.ScoreInputs:
    """The same micro-batch as G separate [prompt | response] rows (models/scoring.py's layout)."""
    ids, pmask, pos = np.asarray(score.prompt_ids), np.asarray(score.prompt_mask), np.asarray(score.positions)
    tokens = np.asarray(score.tokens)
    p, g, t = tokens.shape
    resp = tokens.reshape(p * g, t)
    resp_pos = np.broadcast_to((np.repeat(np.asarray(score.start), g)[:, None] + np.arange(t))[None], (3, p * g, t))
    index = np.concatenate([np.arange(i * image_rows, (i + 1) * image_rows) for i in range(p) for _ in range(g)])
    return scoring.ScoreInputs(np.concatenate([np.repeat(ids, g, 0), resp], 1),
                               np.concatenate([np.repeat(pos, g, 1), resp_pos], 2).astype(np.int32),
                               np.concatenate([np.repeat(pmask, g, 0), np.ones_like(resp)], 1), resp,
                               score.pixel_values, score.vision, index.astype(np.int32))


def test_packed_mask_structure():
    """Hand-checked: L = 3 (slot 0 padding), G = 2, T = 2 (rollout 1's last token invalid)."""
    m = packed_mask(np.array([[0, 1, 1]]), np.array([[[1, 1], [1, 0]]]))
    assert m.group == 2
    np.testing.assert_array_equal(np.asarray(m.prompt)[0, 0], np.array([
        [0, 0, 0],  # p0 (a pad query: fully masked, ignored)
        [0, 1, 0],
        [0, 1, 1]], bool))
    #                                     keys: p0 p1 p2 | own s0 s1
    np.testing.assert_array_equal(np.asarray(m.response)[:, 0], np.array([
        [[0, 1, 1, 1, 0],   # rollout 0, s0
         [0, 1, 1, 1, 1]],  # rollout 0, s1
        [[0, 1, 1, 1, 0],   # rollout 1, s0
         [0, 1, 1, 1, 0]],  # rollout 1, s1 (its own slot is invalid)
    ], bool))


def test_packed_scorer_matches_separate_sequences(model):
    """Packed prompt + G responses per row = G separate sequences (the oracle checked against transformers
    in test_scoring), in value and in every parameter's gradient; left padding, images and an early EOS."""
    (graphdef, params), cfg = model
    batch = make_batch(cfg, [0, 1, 2])
    score, mask = batch.score, np.asarray(batch.score.mask)
    ref_inputs = separate_sequences(score, image_rows=4)
    w = np.random.default_rng(3).normal(size=mask.shape).astype(np.float32).reshape(-1, T)

    def packed(prm):
        return response_logprobs(nnx.merge(graphdef, prm), score, chunk=3)

    def separate(prm):
        return scoring.response_logprobs(nnx.merge(graphdef, prm), ref_inputs, chunk_size=3)

    m = mask.reshape(-1, T)
    got, want = jax.jit(packed)(params), jax.jit(separate)(params)
    np.testing.assert_allclose(np.asarray(got)[m > 0], np.asarray(want)[m > 0], rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(got)[m == 0] == 0)
    g_packed = jax.jit(jax.grad(lambda prm: jnp.sum(packed(prm) * w * m)))(params)
    g_sep = jax.jit(jax.grad(lambda prm: jnp.sum(separate(prm) * w * m)))(params)
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(g_packed)[0], jax.tree.leaves(g_sep)):
        scale = float(np.abs(b).max()) + 1e-12
        np.testing.assert_allclose(np.asarray(a) / scale, np.asarray(b) / scale, atol=2e-5, err_msg=path_str(path))


def test_trainable_masks_by_path(model):
    (_, params), _ = model
    for mode, frozen_prefixes in [("full", ()), ("language_only", ("visual/",)),
                                  ("frozen_vision_tower", ("visual/patch_embed/", "visual/blocks/"))]:
        mask = trainable_mask(params, mode)
        for p, m in jax.tree_util.tree_flatten_with_path(mask)[0]:
            s = path_str(p)
            assert m == (not s.startswith(frozen_prefixes)), (mode, s)
    assert any(not m for m in jax.tree.leaves(trainable_mask(params, "frozen_vision_tower")))
    assert trainable_mask(params, "frozen_vision_tower") != trainable_mask(params, "language_only")
    with pytest.raises(ValueError, match=r"config\.optim\.trainable"):
        trainable_mask(params, "vision_only")


@pytest.fixture(scope="module")
def frozen_updater(model):
    (graphdef, params), _ = model
    mask = trainable_mask(params, "frozen_vision_tower")
    tx, _ = make_optimizer(optim(trainable="frozen_vision_tower"), mask, 10)
    return Updater(graphdef, tx, ObjectiveConfig(beta=0.01), mask), tx, mask


def only(batch: UpdateBatch, keep: int) -> UpdateBatch:
    """The batch with every prompt's responses masked out except prompt `keep` (same shapes: one compile)."""
    m = np.zeros_like(np.asarray(batch.score.mask))
    m[keep] = np.asarray(batch.score.mask)[keep]
    return batch._replace(score=batch.score._replace(mask=m))


def test_microbatch_accumulation_is_exact(model, frozen_updater):
    """Σ over micro-batches (each holding part of the tokens) with global normalisers = the whole batch."""
    (_, params), cfg = model
    up, _, _ = frozen_updater
    whole = make_batch(cfg, [0, 1])
    norms = norms_of([whole])
    acc_w = up._grad(params, up.zeros_like_acc(params), whole, norms)
    acc_s = up.zeros_like_acc(params)
    for b in (only(whole, 0), only(whole, 1)):
        acc_s = up._grad(params, acc_s, b, norms)
    np.testing.assert_allclose(acc_s["sums"]["loss"], acc_w["sums"]["loss"], rtol=1e-5)
    np.testing.assert_allclose(acc_s["sums"]["tokens"], acc_w["sums"]["tokens"])
    for a, b in zip(jax.tree.leaves(acc_s["grads"]), jax.tree.leaves(acc_w["grads"])):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-7)
    assert float(optax_norm(acc_w["grads"])) > 0
    # With each micro-batch's OWN normaliser the sum would be wrong: the global one is what makes it exact.
    wrong = up.zeros_like_acc(params)
    for b in (only(whole, 0), only(whole, 1)):
        wrong = up._grad(params, wrong, b, norms_of([b]))
    assert abs(float(wrong["sums"]["loss"]) - float(acc_w["sums"]["loss"])) > 1e-3 * abs(float(acc_w["sums"]["loss"]))
    assert up.trace_counts["grad"] == 1


def optax_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def test_frozen_subset_bit_identical_and_nonfinite_skip(model, frozen_updater):
    (_, params), cfg = model
    up, tx, mask = frozen_updater
    before = jax.tree.map(np.asarray, params)
    state = create_state(jax.tree.map(jnp.array, params), tx, seed=0)
    whole = make_batch(cfg, [0, 1])
    batches = [only(whole, 0), only(whole, 1)]
    for _ in range(2):
        state, m = up.step(state, batches, norms_of(batches))
        assert int(m["finite"]) == 1
    after = jax.tree.map(np.asarray, state.params)
    moved = 0
    for (p, a), b, keep in zip(jax.tree_util.tree_flatten_with_path(after)[0], jax.tree.leaves(before),
                               jax.tree.leaves(mask)):
        if keep:
            moved += int(not np.array_equal(a, b))
        else:
            assert a.tobytes() == b.tobytes(), f"frozen {path_str(p)} changed"
    assert moved > 0 and int(state.step) == 2

    # A NaN advantage makes the loss non-finite: the step is skipped, params and moments kept, step counted.
    bad = [b._replace(advantages=np.full_like(b.advantages, np.nan)) for b in batches]  # same shapes
    opt_before = jax.tree.map(np.asarray, state.opt_state)
    state2, m = up.step(state, bad, norms_of(bad))
    assert int(m["finite"]) == 0 and int(state2.step) == 3
    for a, b in zip(jax.tree.leaves(state2.params), jax.tree.leaves(after)):
        assert np.asarray(a).tobytes() == b.tobytes()
    for a, b in zip(jax.tree.leaves(state2.opt_state), jax.tree.leaves(opt_before)):
        np.testing.assert_array_equal(np.asarray(a), b)
    assert up.trace_counts["apply"] == 1  # the skip path does not retrace
