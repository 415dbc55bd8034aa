"""KV-cache sampler: parity with transformers' greedy generate, the shared-prefix group cache against the
naive repeat-the-prompt path, seeds, EOS masking, top-p, retracing and bad inputs.

One tiny stand-in (write_standin) and one prompt bucket (64) for everything, G = 3 and T = 12 in most
tests, so each jitted function compiles a few times per module only.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.models.draw import draw_block_size, inverse_cdf_draw, sample_tokens, top_p_filter
from navimaster_jax.models.policy import Policy
from navimaster_jax.models.sampling import group_slot_tables, prepare_prompts
from navimaster_jax.models.standin import write_standin

G, T = 3, 12


def _image(h, w, seed):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return write_standin(tmp_path_factory.mktemp("tiny"), "tiny", 0)


@pytest.fixture(scope="module")
def policy(model_dir):
    return Policy.from_pretrained(model_dir, buckets=(64,))


@pytest.fixture(scope="module")
def mixed(policy):
    """Two prompts of different lengths, left padded: one with an image, one text only."""
    msgs = [
        [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "click the blue button"}]}],
        [
            {
                "role": "user",
                "content": "go back to the home screen, then open the settings app and scroll down to wifi",
            }
        ],
    ]
    batch = policy.encode(msgs, [[_image(56, 84, 0)], []])
    assert batch.lengths[0] != batch.lengths[1] and (batch.attention_mask == 0).any()
    return batch, prepare_prompts(batch, policy.config)


@pytest.fixture(scope="module")
def text_only(policy):
    msgs = [
        [{"role": "user", "content": "scroll down"}],
        [{"role": "user", "content": "type hello into the box"}],
    ]
    batch = policy.encode(msgs)
    return batch, prepare_prompts(batch, policy.config)


@pytest.fixture(scope="module")
def hf_model(model_dir):
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    torch.set_num_threads(2)
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, dtype=torch.float32).eval()


def _gen(policy, inputs, **kw):
    kw = {"group_size": G, "max_new_tokens": T, **kw}
    return policy.sampler.generate(policy.state, inputs, **kw)


def _hf_greedy(hf, batch, pad_id, n_new):
    import torch

    kw = {}
    if len(batch.grid_thw):
        kw = {
            "pixel_values": torch.from_numpy(batch.pixel_values),
            "image_grid_thw": torch.from_numpy(batch.grid_thw),
            "mm_token_type_ids": torch.from_numpy(batch.mm_token_type_ids.astype(np.int64)),
        }
    with torch.no_grad():
        out = hf.generate(
            input_ids=torch.from_numpy(batch.input_ids.astype(np.int64)),
            attention_mask=torch.from_numpy(batch.attention_mask.astype(np.int64)),
            do_sample=False,
            max_new_tokens=n_new,
            pad_token_id=pad_id,
            **kw,
        )
    new = out[:, batch.input_ids.shape[1] :].numpy()
    return np.pad(new, ((0, 0), (0, n_new - new.shape[1])), constant_values=pad_id)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["mixed", "text_only"])
def test_greedy_equals_transformers_generate(request, policy, hf_model, which):
    batch, inputs = request.getfixturevalue(which)
    ours = _gen(policy, inputs, greedy=True)
    ref = _hf_greedy(hf_model, batch, policy.encoder.pad_token_id, T)
    for g in range(G):  # greedy rollouts of a prompt are identical
        np.testing.assert_array_equal(ours.tokens[:, g], ref)
    assert (ours.tokens[:, 0] != ref[:, :1]).any(), "degenerate check: every token equal to the first"


@pytest.mark.slow
def test_shared_prefix_equals_repeated_prompts(policy, mixed):
    """The group cache path == prompts repeated G times through the model's own cached forward."""
    _, inputs = mixed
    rows = policy.sampler.prefill_rows
    for kw in ({"greedy": True}, {"temperature": 1.0, "seed": 3}):
        n0 = len(rows)
        shared = _gen(policy, inputs, **kw)
        naive = _gen(policy, inputs, shared_prefix=False, **kw)
        assert rows[n0:] == [2, 2 * G]  # the vision tower + prefill ran once per PROMPT on the shared path
        np.testing.assert_array_equal(shared.tokens, naive.tokens)
        np.testing.assert_array_equal(shared.mask, naive.mask)
        np.testing.assert_allclose(shared.logprobs, naive.logprobs, atol=1e-5)
    assert len(set(map(tuple, shared.tokens.reshape(-1, T)))) > 1, "sampled rollouts should differ"


@pytest.mark.slow
def test_unfused_weights_path_equals_fused(policy, mixed):
    """Large models skip the fused q/k/v(+rotate_half)/gate-up copies; both layouts give one answer."""
    from navimaster_jax.models.sampling import Sampler, fused_weight_bytes

    assert policy.sampler.fuse_weights  # the stand-ins are small enough to fuse
    assert fused_weight_bytes(policy.config.text, 4) < 2**20
    plain = Sampler(
        policy.graphdef, policy.config, policy.eos_ids, policy.encoder.pad_token_id, fuse_weights=False
    )
    _, inputs = mixed
    a = _gen(policy, inputs, seed=21, temperature=0.9)
    b = plain.generate(policy.state, inputs, group_size=G, max_new_tokens=T, seed=21, temperature=0.9)
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_allclose(a.logprobs, b.logprobs, atol=1e-5)


@pytest.mark.slow
def test_seed_reproducible_and_seeds_differ(policy, mixed):
    _, inputs = mixed
    a, b, c = (_gen(policy, inputs, seed=s, force_length=True) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_array_equal(a.logprobs, b.logprobs)
    assert (a.tokens != c.tokens).mean() > 0.5
    assert a.mask.all() and a.steps == T
    assert (a.logprobs < 0).all() and np.isfinite(a.logprobs).all()


@pytest.mark.slow
def test_eos_stops_a_row_and_masks_its_tail(policy, mixed):
    _, inputs = mixed
    free = _gen(policy, inputs, seed=11, force_length=True)
    eos = int(free.tokens[0, 1, 4])  # a token rollout (0, 1) samples at step 4
    eos_ids = (eos, eos)  # same count as the sampler's two eos ids: no recompile
    stopped = _gen(policy, inputs, seed=11, eos_ids=eos_ids)
    pad = policy.encoder.pad_token_id
    for b in range(2):
        for g in range(G):
            row = free.tokens[b, g]
            hits = np.flatnonzero(row == eos)
            n = hits[0] + 1 if hits.size else T  # tokens up to and including the first EOS
            np.testing.assert_array_equal(stopped.mask[b, g], np.arange(T) < n)
            np.testing.assert_array_equal(stopped.tokens[b, g, :n], row[:n])  # same draws before the stop
            assert (stopped.tokens[b, g, n:] == pad).all() and (stopped.logprobs[b, g, n:] == 0).all()
            np.testing.assert_allclose(stopped.logprobs[b, g, :n], free.logprobs[b, g, :n], atol=1e-6)
    assert stopped.mask[0, 1, 5:].sum() == 0 and stopped.mask.sum() < free.mask.sum()


@pytest.mark.slow
def test_all_rows_done_exits_the_loop_early(policy, mixed):
    _, inputs = mixed
    free = _gen(policy, inputs, greedy=True)
    first = free.tokens[:, 0, 0]  # every greedy rollout of prompt b starts with first[b]
    out = _gen(policy, inputs, greedy=True, eos_ids=(int(first[0]), int(first[1])))
    assert out.steps == 1 and out.mask[..., 0].all() and not out.mask[..., 1:].any()
    assert out.lengths.tolist() == [[1] * G, [1] * G]


@pytest.mark.slow
def test_tiny_top_p_is_greedy(policy, mixed):
    _, inputs = mixed
    greedy = _gen(policy, inputs, greedy=True)
    nucleus = _gen(policy, inputs, temperature=1.0, top_p=1e-6, seed=2)
    np.testing.assert_array_equal(nucleus.tokens, greedy.tokens)
    np.testing.assert_allclose(nucleus.logprobs, greedy.logprobs, atol=1e-5)  # untempered log-probs


@pytest.mark.slow
def test_no_retrace_within_a_bucket(policy, mixed, text_only):
    _, inputs = mixed
    _gen(policy, inputs, seed=0, temperature=0.9)  # temperature 1 is its own (static) fast path
    before = dict(policy.sampler.trace_counts)
    for seed, temp in ((1, 0.7), (2, 1.3)):
        _gen(policy, inputs, seed=seed, temperature=temp)
    msgs = [
        [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "open maps"}]}],
        [{"role": "user", "content": "wait"}],
    ]
    other = policy.encode(msgs, [[_image(56, 84, 1)], []])  # same bucket, same image grid
    _gen(policy, prepare_prompts(other, policy.config), seed=4, temperature=0.8)
    assert dict(policy.sampler.trace_counts) == before


def test_group_slot_tables_hand_case():
    owner, step = group_slot_tables(2, 3, 2)
    np.testing.assert_array_equal(owner, [-1, -1, 0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(step, [-1, -1, 0, 0, 0, 1, 1, 1])


def test_top_p_filter_hand_case():
    import jax.numpy as jnp

    logits = jnp.log(jnp.array([[0.5, 0.3, 0.15, 0.05]]))
    kept = np.isfinite(np.asarray(top_p_filter(logits, jnp.float32(0.7))))
    np.testing.assert_array_equal(kept, [[True, True, False, False]])  # 0.5 < 0.7, 0.8 >= 0.7 stops
    kept = np.isfinite(np.asarray(top_p_filter(logits, jnp.float32(1.0))))
    assert kept.all()


@pytest.mark.slow
def test_sample_tokens_frequencies_follow_the_distribution():
    import jax
    import jax.numpy as jnp

    p = np.array([0.6, 0.3, 0.1, 0.0], np.float32)
    logits = jnp.log(jnp.asarray(np.tile(p, (4000, 1))))
    tok, lp = sample_tokens(
        logits, jax.random.PRNGKey(0), jnp.float32(1.0), jnp.float32(1.0), greedy=False, use_top_p=False
    )
    freq = np.bincount(np.asarray(tok), minlength=4) / 4000
    np.testing.assert_allclose(freq, p, atol=0.03)
    assert freq[3] == 0  # a zero-probability token is never drawn
    np.testing.assert_allclose(np.asarray(lp), np.log(p[np.asarray(tok)]), rtol=1e-5)
    hot, _ = sample_tokens(
        logits, jax.random.PRNGKey(0), jnp.float32(0.05), jnp.float32(1.0), greedy=False, use_top_p=False
    )
    assert (np.asarray(hot) == 0).mean() > 0.99  # low temperature sharpens towards the mode


def _reference_draw(weights: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float64 inverse CDF: the first i with w_0 + … + w_i ≥ u·Σw, and that target's distance to the
    nearest CDF step (relative to Σw), where float32 rounding may legitimately pick a neighbour."""
    cdf = np.cumsum(weights.astype(np.float64), axis=-1)
    target = u.astype(np.float64) * cdf[:, -1]
    tok = np.array([np.searchsorted(c, t, side="left") for c, t in zip(cdf, target, strict=True)])
    gap = np.min(np.abs(cdf - target[:, None]), axis=-1) / cdf[:, -1]
    return tok, gap


_DRAW = None  # one jitted draw for the module (4 rows; one compile per vocabulary size)


@given(
    vocab=st.sampled_from([7, 100, 257, 4096]),
    sharp=st.floats(0.1, 6.0),
    zero_fraction=st.sampled_from([0.0, 0.5, 0.95]),
    seed=st.integers(0, 2**16),
)
@settings(max_examples=40, deadline=None)
def test_inverse_cdf_draw_matches_a_float64_reference(vocab, sharp, zero_fraction, seed):
    import jax
    import jax.numpy as jnp

    global _DRAW
    _DRAW = _DRAW or jax.jit(inverse_cdf_draw)
    rows = 4
    rng = np.random.default_rng(seed)
    w = np.exp(sharp * rng.standard_normal((rows, vocab))).astype(np.float32)
    w[rng.random((rows, vocab)) < zero_fraction] = 0.0  # a top-p filter's zeros, anywhere
    w[np.arange(rows), rng.integers(0, vocab, rows)] += 1e-3  # every row keeps some mass
    u = rng.uniform(np.finfo(np.float32).tiny, 1.0, rows).astype(np.float32)
    tok = np.asarray(_DRAW(jnp.asarray(w), jnp.asarray(u)))
    ref, gap = _reference_draw(w, u)
    assert (w[np.arange(rows), tok] > 0).all(), "a zero-weight token was drawn"
    clear = gap > 1e-5  # targets not within float32 rounding of a CDF step
    np.testing.assert_array_equal(tok[clear], ref[clear])


def test_inverse_cdf_draw_edges():
    import jax.numpy as jnp

    assert [draw_block_size(v) for v in (4, 4096, 151936)] == [16, 64, 512]
    w = np.zeros((4, 300), np.float32)
    w[:, 299] = 1.0  # all mass on the last token, after padding blocks of zeros
    w[1, 0] = 1.0  # two tokens, half each
    w[2, 150:152] = 1.0  # mass on a block boundary-crossing pair
    w[3] = 1.0  # uniform
    u = np.array([0.999999, 0.25, 0.5, 0.5], np.float32)
    tok = np.asarray(inverse_cdf_draw(jnp.asarray(w), jnp.asarray(u)))
    assert tok[0] == 299 and tok[1] == 0 and tok[2] in (150, 151) and tok[3] == 149


def test_bad_inputs_fail_clearly(policy, mixed):
    batch, inputs = mixed
    with pytest.raises(ValueError, match="temperature"):
        _gen(policy, inputs, temperature=0.0)
    with pytest.raises(ValueError, match="top_p"):
        _gen(policy, inputs, top_p=1.5)
    with pytest.raises(ValueError, match="group_size"):
        _gen(policy, inputs, group_size=0)
    with pytest.raises(ValueError, match="eos_ids"):
        _gen(policy, inputs, eos_ids=())
    right = batch._replace(
        input_ids=batch.input_ids[:, ::-1].copy(), attention_mask=batch.attention_mask[:, ::-1].copy()
    )
    with pytest.raises(ValueError, match="LEFT padded"):
        prepare_prompts(right, policy.config)


@pytest.mark.slow
def test_policy_generate_texts_and_score(policy):
    msgs = [
        [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "click the blue button"}]}],
        [
            {
                "role": "user",
                "content": "go back to the home screen, then open the settings app and scroll down to wifi",
            }
        ],
    ]
    ro = policy.generate(msgs, [[_image(56, 84, 0)], []], group_size=G, max_new_tokens=T, seed=9)
    assert ro.tokens.shape == ro.logprobs.shape == ro.mask.shape == (2, G, T)
    assert len(ro.texts) == 2 and all(len(t) == G for t in ro.texts)
    assert ro.texts[0][0] == policy.encoder.decode(ro.tokens[0, 0][ro.mask[0, 0] == 1])
    assert ro.coords[0][0].original_size == (56, 84) and ro.coords[1] == ()
    lp = policy.score(ro)
    np.testing.assert_allclose(lp * ro.mask, ro.logprobs, atol=1e-5)


def test_heap_trimmer_trims_only_after_the_resident_set_grows():
    """Hand sequence of resident sizes (MiB), growth_mb = 64: the first call sets the base (400); 450 and
    464 stay within 64 of it; 470 trims (the base becomes the post-trim 420); 480 stays; 490 trims again.
    Without a readable resident set every call trims (the old behaviour)."""
    from navimaster_jax.models.host_memory import HeapTrimmer

    sizes = iter([400, 450, 464, 470, 420, 480, 490, 430])
    trims = []
    t = HeapTrimmer(64.0, resident=lambda: next(sizes), trim=lambda: trims.append(1))
    assert [t() for _ in range(6)] == [False, False, False, True, False, True]
    assert t.trims == len(trims) == 2 and t.base == 430
    blind = HeapTrimmer(64.0, resident=lambda: None, trim=lambda: trims.append(1))
    assert blind() and blind() and blind.trims == 2
    with pytest.raises(ValueError, match="growth_mb must be ≥ 0"):
        HeapTrimmer(-1.0)


def test_a_sampler_call_leaves_the_heap_to_its_trimmer(policy, mixed, monkeypatch):
    """Each generate asks the sampler's HeapTrimmer (not malloc_trim directly), and not at all with
    trim_memory off."""
    sampler = policy.sampler
    calls = []
    monkeypatch.setattr(sampler, "trimmer", lambda: calls.append(1) or False)
    _gen(policy, mixed[1], seed=0)
    assert calls == [1]
    monkeypatch.setattr(sampler, "trim_memory", False)
    _gen(policy, mixed[1], seed=0)
    assert calls == [1]
