"""The one teacher-forced scorer (models/scoring.py): the packed group layout against the one-row-per-response
oracle (tests/oracles.py) in value and gradient, the chunked log-softmax against the unchunked one, equality
with the sampler's log-probs, the stop-gradient prompt, micro-batch subsets, retracing and bad inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from oracles import full_logprobs, separate_inputs, separate_logprobs

from navimaster_jax.models import text
from navimaster_jax.models.policy import Policy
from navimaster_jax.models.sampling import prepare_prompts
from navimaster_jax.models.scoring import (
    Scorer,
    chunked_logprobs,
    packed_mask,
    response_logprobs,
    score_inputs,
)
from navimaster_jax.models.standin import write_standin
from navimaster_jax.train.state import path_str

G, T = 3, 10


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return Policy.from_pretrained(write_standin(tmp_path_factory.mktemp("tiny"), "tiny", 1), buckets=(64,))


@pytest.fixture(scope="module")
def prompts(policy):
    img = np.random.default_rng(0).integers(0, 256, (84, 56, 3), dtype=np.uint8)
    msgs = [
        [{"role": "user", "content": "open the calculator app and type twelve"}],
        [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "where is wifi"}]}],
    ]
    return prepare_prompts(policy.encode(msgs, [[], [img]]), policy.config)


@pytest.fixture(scope="module")
def sampled(policy, prompts):
    out = policy.sampler.generate(
        policy.state, prompts, group_size=G, max_new_tokens=T, temperature=1.0, seed=7
    )
    mask = out.mask.copy()
    mask[1, 2, 6:] = 0  # an early end in the row with the image
    return out._replace(mask=mask)


@pytest.mark.slow
@pytest.mark.parametrize("n,t,chunk", [(3, 12, 5), (4, 9, 1)])  # padded last chunk; chunk of one
def test_chunked_equals_unchunked_values_and_grads(n, t, chunk):
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(n * 100 + t), 4)
    h = jax.random.normal(k1, (n, t, 16))
    w = jax.random.normal(k2, (16, 50)) * 0.5
    y = jax.random.randint(k3, (n, t), 0, 50)
    c = jax.random.normal(k4, (n, t))  # arbitrary cotangent so every position's gradient matters

    @jax.jit
    def both(h, w):
        def loss(fn):
            return lambda h, w: jnp.sum(fn(h, w) * c)

        chunked = lambda h, w: chunked_logprobs(h, w, y, chunk)  # noqa: E731
        full = lambda h, w: full_logprobs(h, w, y)  # noqa: E731
        return (
            chunked(h, w),
            full(h, w),
            jax.grad(loss(chunked), argnums=(0, 1))(h, w),
            jax.grad(loss(full), argnums=(0, 1))(h, w),
        )

    v_c, v_f, g_c, g_f = both(h, w)
    np.testing.assert_allclose(v_c, v_f, atol=1e-5)
    for a, b in zip(g_c, g_f):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_chunked_logprobs_by_hand():
    h = jnp.array([[[1.0, 0.0], [0.0, 2.0]]])  # (1, 2, 2)
    w = jnp.array([[1.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # logits rows: [1, 0, -1], [0, 2, 0]
    y = jnp.array([[0, 1]])
    want = [1 - np.log(np.e + 1 + np.exp(-1)), 2 - np.log(2 + np.e**2)]
    np.testing.assert_allclose(chunked_logprobs(h, w, y, 1)[0], want, rtol=1e-6)


def test_packed_mask_structure():
    """Hand-checked: L = 3 (slot 0 padding), G = 2, T = 2 (rollout 1's last token invalid)."""
    m = packed_mask(np.array([[0, 1, 1]]), np.array([[[1, 1], [1, 0]]]))
    assert m.group == 2
    np.testing.assert_array_equal(
        np.asarray(m.prompt)[0, 0],
        np.array(
            [
                [0, 0, 0],  # p0 (a pad query: fully masked, ignored)
                [0, 1, 0],
                [0, 1, 1],
            ],
            bool,
        ),
    )
    #                                     keys: p0 p1 p2 | own s0 s1
    np.testing.assert_array_equal(
        np.asarray(m.response)[:, 0],
        np.array(
            [
                [
                    [0, 1, 1, 1, 0],  # rollout 0, s0
                    [0, 1, 1, 1, 1],
                ],  # rollout 0, s1
                [
                    [0, 1, 1, 1, 0],  # rollout 1, s0
                    [0, 1, 1, 1, 0],
                ],  # rollout 1, s1 (its own slot is invalid)
            ],
            bool,
        ),
    )


@pytest.mark.slow
def test_scorer_equals_sampler_logprobs(policy, prompts, sampled):
    """Untempered log-probs on both sides: T = 1 (the module's rollouts, one cut short) and T = 0.6."""
    cold = policy.sampler.generate(
        policy.state, prompts, group_size=G, max_new_tokens=T, temperature=0.6, seed=8
    )
    for out in (sampled, cold):
        lp = policy.scorer.score(policy.state, score_inputs(prompts, out.tokens, out.mask))
        assert lp.shape == (2, G, T)
        np.testing.assert_allclose(lp[out.mask > 0], out.logprobs[out.mask > 0], atol=1e-5)
        assert np.all(lp[out.mask == 0] == 0)


@pytest.fixture(scope="module")
def scored(policy, prompts, sampled):
    """Values and parameter gradients (of Σ w·logp) of four scorers, from ONE jit (one compile): the packed
    layout (chunk 3), the packed layout in one chunk, the stop-gradient prompt, and the one-row oracle
    (which has no packed prompt block, so it also checks the prompt's query chunks)."""
    graphdef, params, rest = nnx.split(policy.model, nnx.Param, ...)
    batch = score_inputs(prompts, sampled.tokens, sampled.mask)
    ref = separate_inputs(batch, prompts.image_rows)
    m = sampled.mask.reshape(-1, T)
    w = jnp.asarray(np.random.default_rng(3).normal(size=m.shape).astype(np.float32) * m)
    fns = {
        "packed": lambda mdl: response_logprobs(mdl, batch, chunk=3),
        "one_chunk": lambda mdl: response_logprobs(mdl, batch, chunk=T),
        "stop": lambda mdl: response_logprobs(mdl, batch, chunk=3, prompt_gradient=False),
        "separate": lambda mdl: separate_logprobs(mdl, ref),
    }

    @jax.jit
    def run(p):
        out = {}
        for name, fn in fns.items():
            values, vjp = jax.vjp(lambda q, fn=fn: fn(nnx.merge(graphdef, q, rest)), p)
            out[name] = (values, vjp(w)[0])
        return out

    # The packed prompt block attends in causal query chunks (models/text.PROMPT_QUERY_CHUNK): 24 rows here,
    # so the 64-slot bucket runs three chunks, the last one partial; read while tracing.
    assert batch.prompt_ids.shape[1] == 64
    saved, text.PROMPT_QUERY_CHUNK = text.PROMPT_QUERY_CHUNK, 24
    try:
        return jax.tree.map(np.asarray, run(params)), m
    finally:
        text.PROMPT_QUERY_CHUNK = saved


def _assert_same_grads(a, b, atol=2e-5):
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        scale = float(np.abs(y).max()) + 1e-12
        np.testing.assert_allclose(x / scale, y / scale, atol=atol, err_msg=path_str(path))


@pytest.mark.slow
def test_packed_scorer_equals_separate_rows(scored):
    """Packed prompt + G responses per row == G separate [prompt | response] rows in value and in every
    parameter's gradient (left padding, an image, an early end); 0 where the mask is 0."""
    out, m = scored
    got, want = out["packed"][0], out["separate"][0]
    np.testing.assert_allclose(got[m > 0], want[m > 0], rtol=1e-5, atol=1e-5)
    assert np.all(got[m == 0] == 0)
    _assert_same_grads(out["packed"][1], out["separate"][1])


@pytest.mark.slow
def test_gradient_through_chunks_equals_one_chunk(scored):
    out, _ = scored
    np.testing.assert_allclose(out["one_chunk"][0], out["packed"][0], atol=1e-6)
    assert len(jax.tree.leaves(out["packed"][1])) > 10
    _assert_same_grads(out["one_chunk"][1], out["packed"][1])


@pytest.mark.slow
def test_stop_gradient_prompt_keeps_the_response_path_only(scored):
    """prompt_gradient=False: the same values; the head and the final norm (reached only through the
    response slots) get the same gradient; the vision tower gets none; layers that see the prompt differ."""
    out, m = scored
    np.testing.assert_allclose(out["stop"][0][m > 0], out["separate"][0][m > 0], rtol=1e-5, atol=1e-5)
    full, stop = out["packed"][1], out["stop"][1]
    lm_full, lm_stop = full["language_model"], stop["language_model"]
    np.testing.assert_allclose(lm_stop["norm"]["weight"], lm_full["norm"]["weight"], rtol=1e-4, atol=1e-6)
    assert all(float(np.abs(x).max()) == 0 for x in jax.tree.leaves(stop["visual"]))
    assert max(float(np.abs(x).max()) for x in jax.tree.leaves(full["visual"])) > 0
    k_full = lm_full["layers"][0]["self_attn"]["k_proj"]["kernel"]
    k_stop = lm_stop["layers"][0]["self_attn"]["k_proj"]["kernel"]
    assert float(np.abs(k_full - k_stop).max()) > 1e-6 * float(np.abs(k_full).max())


@pytest.mark.slow
def test_oracle_image_rows_equal_a_repeated_image_forward(policy, prompts, sampled):
    """The oracle itself: images encoded once per prompt and gathered for G rows == repeating the pixels."""
    ref = separate_inputs(score_inputs(prompts, sampled.tokens, sampled.mask), prompts.image_rows)
    pv, vis = policy.sampler._repeat_images(prompts, G)
    n = prompts.input_ids.shape[1]

    @jax.jit
    def run(state):
        model = nnx.merge(policy.graphdef, state)
        h, _ = model.hidden_states(ref.input_ids, ref.positions, ref.attention_mask, model.visual(pv, vis))
        return separate_logprobs(model, ref), full_logprobs(
            h[:, n - 1 : n + T - 1], model.lm_head_weight(), ref.targets
        )

    ours, naive = run(policy.state)
    np.testing.assert_allclose(ours, naive, atol=1e-5)


@pytest.mark.slow
def test_image_pad_id_inside_a_response_is_a_plain_token(policy, prompts, sampled):
    tokens = sampled.tokens.copy()
    tokens[0, 0, 5] = policy.config.image_token_id  # prompt 0 has no image; a naive scatter would shift rows
    tokens[1, 2, 3] = policy.config.image_token_id
    lp = policy.scorer.score(policy.state, score_inputs(prompts, tokens))
    base = policy.scorer.score(policy.state, score_inputs(prompts, sampled.tokens))
    np.testing.assert_allclose(lp[0, 0, :5], base[0, 0, :5], atol=1e-6)  # causal: earlier tokens unchanged
    np.testing.assert_allclose(lp[1, 2, :3], base[1, 2, :3], atol=1e-6)
    np.testing.assert_allclose(lp[1, :2], base[1, :2], atol=1e-6)  # other rows keep their image rows


@pytest.mark.slow
def test_prompt_subset_equals_scoring_those_prompts(policy, prompts, sampled):
    """score_inputs(index=...) (a micro-batch of prompts, with just their images) scores like the full batch."""
    full = policy.scorer.score(policy.state, score_inputs(prompts, sampled.tokens, sampled.mask))
    for idx in ([1], [0], [0, 1]):
        sub = score_inputs(prompts, sampled.tokens, sampled.mask, index=np.array(idx), config=policy.config)
        assert (sub.pixel_values is None) == (idx == [0])
        np.testing.assert_allclose(policy.scorer.score(policy.state, sub), full[idx], atol=1e-5)


@pytest.mark.slow
def test_policy_score_is_the_same_scorer(policy):
    gen = policy.generate(
        [[{"role": "user", "content": "hello there"}]] * 2, group_size=2, max_new_tokens=6, seed=3
    )
    np.testing.assert_allclose(policy.score(gen), gen.logprobs, atol=1e-5)


@pytest.mark.slow
def test_no_retrace_and_bad_inputs(policy, prompts, sampled):
    scorer = Scorer(policy.graphdef)
    scorer.score(policy.state, score_inputs(prompts, sampled.tokens))
    scorer.score(policy.state, score_inputs(prompts, sampled.tokens[:, ::-1].copy(), sampled.mask))
    assert scorer.trace_counts["score"] == 1
    with pytest.raises(ValueError, match=r"responses must be \(B=2"):
        score_inputs(prompts, sampled.tokens[0])
    with pytest.raises(ValueError, match="response mask shape"):
        score_inputs(prompts, sampled.tokens, sampled.mask[:, :2])
    with pytest.raises(ValueError, match="needs the model config"):
        score_inputs(prompts, sampled.tokens, index=np.array([0]))
    with pytest.raises(ValueError, match="targets shape"):
        chunked_logprobs(jnp.zeros((2, 3, 4)), jnp.zeros((4, 5)), jnp.zeros((2, 4), jnp.int32))
