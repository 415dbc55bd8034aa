"""Teacher-forced scorer: chunked log-softmax vs the unchunked one (values and gradients), equality with
the sampler's log-probs, the per-prompt image sharing against a naive repeated forward, retracing and
bad inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from navimaster_jax.models.policy import Policy
from navimaster_jax.models.sampling import prepare_prompts
from navimaster_jax.models.scoring import (
    chunked_logprobs,
    full_logprobs,
    response_logprobs,
    score_inputs,
)
from navimaster_jax.models.standin import write_standin

G, T = 3, 10


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return Policy.from_pretrained(write_standin(tmp_path_factory.mktemp("tiny"), "tiny", 1), buckets=(64,))


@pytest.fixture(scope="module")
def prompts(policy):
    img = np.random.default_rng(0).integers(0, 256, (84, 56, 3), dtype=np.uint8)
    msgs = [[{"role": "user", "content": "open the calculator app and type twelve"}],
            [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "where is wifi"}]}]]
    return prepare_prompts(policy.encode(msgs, [[], [img]]), policy.config)


@pytest.fixture(scope="module")
def sampled(policy, prompts):
    return policy.sampler.generate(policy.state, prompts, group_size=G, max_new_tokens=T, temperature=1.0, seed=7)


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
        return (chunked(h, w), full(h, w), jax.grad(loss(chunked), argnums=(0, 1))(h, w),
                jax.grad(loss(full), argnums=(0, 1))(h, w))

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


def test_scorer_equals_sampler_logprobs(policy, prompts, sampled):
    lp = policy.scorer.score(policy.state, score_inputs(prompts, sampled.tokens), G)
    assert lp.shape == (2, G, T)
    np.testing.assert_allclose(lp * sampled.mask, sampled.logprobs, atol=1e-5)
    cold = policy.sampler.generate(policy.state, prompts, group_size=G, max_new_tokens=T, temperature=0.6, seed=8)
    lp = policy.scorer.score(policy.state, score_inputs(prompts, cold.tokens), G)
    np.testing.assert_allclose(lp * cold.mask, cold.logprobs, atol=1e-5)  # untempered on both sides


def test_shared_images_equal_a_naive_repeated_forward(policy, prompts, sampled):
    """Images encoded once per prompt and gathered for G rows == repeating pixels G times, full logits."""
    inputs = score_inputs(prompts, sampled.tokens)
    pv, vis = policy.sampler._repeat_images(prompts, G)
    n = prompts.input_ids.shape[1]

    @jax.jit
    def run(state, inputs, pv, vis):
        model = nnx.merge(policy.graphdef, state)
        ours = response_logprobs(model, inputs, chunk_size=4)
        h, _ = model.hidden_states(inputs.input_ids, inputs.positions, inputs.attention_mask, model.visual(pv, vis))
        ref = full_logprobs(h[:, n - 1:n + T - 1], model.lm_head_weight(), inputs.targets)
        pre = model.visual(inputs.pixel_values, inputs.vision)
        return ours, ref, response_logprobs(model, inputs, image_embeds=pre, chunk_size=4)

    ours, ref, with_pre = run(policy.state, inputs, pv, vis)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    np.testing.assert_allclose(with_pre, ours, atol=1e-6)


def test_image_pad_id_inside_a_response_is_a_plain_token(policy, prompts, sampled):
    tokens = sampled.tokens.copy()
    tokens[0, 0, 5] = policy.config.image_token_id  # prompt 0 has no image; a naive scatter would shift rows
    tokens[1, 2, 3] = policy.config.image_token_id
    lp = policy.scorer.score(policy.state, score_inputs(prompts, tokens), G)
    base = policy.scorer.score(policy.state, score_inputs(prompts, sampled.tokens), G)
    np.testing.assert_allclose(lp[0, 0, :5], base[0, 0, :5], atol=1e-6)  # causal: earlier tokens unchanged
    np.testing.assert_allclose(lp[1, 2, :3], base[1, 2, :3], atol=1e-6)
    np.testing.assert_allclose(lp[1, :2], base[1, :2], atol=1e-6)  # other rows keep their image rows


def test_gradient_through_chunked_scorer_matches_single_chunk(policy, prompts, sampled):
    inputs = score_inputs(prompts, sampled.tokens)
    mask = jnp.asarray(sampled.mask.reshape(-1, T), jnp.float32)
    graphdef, params, rest = nnx.split(policy.model, nnx.Param, ...)

    def loss(p, chunk):
        return jnp.sum(response_logprobs(nnx.merge(graphdef, p, rest), inputs, chunk_size=chunk) * mask)

    g_chunked, g_single = jax.jit(lambda p: (jax.grad(loss)(p, 3), jax.grad(loss)(p, T)))(params)
    flat_a, flat_b = jax.tree.leaves(g_chunked), jax.tree.leaves(g_single)
    assert len(flat_a) == len(flat_b) > 10
    for a, b in zip(flat_a, flat_b):
        np.testing.assert_allclose(a, b, atol=2e-5, rtol=1e-4)
    # The vision tower is on the differentiated path too (image embeddings are computed inside).
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g_chunked["visual"])) > 0


def test_no_retrace_and_bad_inputs(policy, prompts, sampled):
    scorer = policy.scorer
    scorer.score(policy.state, score_inputs(prompts, sampled.tokens), G)
    n = scorer.trace_counts["score"]
    scorer.score(policy.state, score_inputs(prompts, sampled.tokens[:, ::-1].copy()), G)
    assert scorer.trace_counts["score"] == n
    with pytest.raises(ValueError, match=r"responses must be \(B=2"):
        score_inputs(prompts, sampled.tokens[0])
    with pytest.raises(ValueError, match="targets shape"):
        chunked_logprobs(jnp.zeros((2, 3, 4)), jnp.zeros((4, 5)), jnp.zeros((2, 4), jnp.int32))
    with pytest.raises(ValueError, match="multiple of group_size"):
        scorer.score(policy.state, score_inputs(prompts, sampled.tokens), 4)
