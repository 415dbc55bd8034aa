"""The clipped GRPO loss: gradients at ρ = 1 and under clipping, aggregations, micro-batching, KL."""

from __future__ import annotations

import functools
import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from navimaster_jax.objective import AGGREGATIONS, ObjectiveConfig, grpo_loss, kl_k3

N, L = 4, 6
AGGS = sorted(AGGREGATIONS)


@functools.cache
def jitted_loss(cfg: ObjectiveConfig):
    """grpo_loss under jit for one config (eager JAX would compile every primitive on its own)."""
    return jax.jit(functools.partial(grpo_loss, config=cfg))


@functools.cache
def loss_and_grad(cfg: ObjectiveConfig):
    """One jitted (loss, metrics), d loss / d logp per config, shared by every example."""

    def f(logp, old, ref, adv, mask):
        return grpo_loss(logp, old, ref, adv, mask, cfg)

    return jax.jit(jax.value_and_grad(f, has_aux=True))


def random_batch(seed, n=N, length=L, spread=0.5):
    rng = np.random.default_rng(seed)
    logp = np.log(rng.uniform(0.05, 0.95, (n, length))).astype(np.float32)
    old = (logp + rng.normal(0, spread, (n, length))).astype(np.float32)
    ref = (logp + rng.normal(0, spread, (n, length))).astype(np.float32)
    adv = rng.normal(0, 1, n).astype(np.float32)
    mask = rng.random((n, length)) < 0.7
    mask[:, 0] = True  # every rollout has a token
    return logp, old, ref, adv, mask.astype(np.float32)


def normaliser(agg, mask):
    """The per-token weight each aggregation puts on a valid token: (N, L)."""
    n_tok, lens = mask.sum(), mask.sum(-1, keepdims=True)
    if agg == "token-mean":
        return mask / n_tok
    if agg == "seq-mean-token-mean":
        return mask / lens / mask.shape[0]
    return mask / (mask.shape[0] * mask.shape[1])


@pytest.mark.parametrize("agg", AGGS)
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_gradient_at_ratio_one_is_the_policy_gradient(agg, seed):
    logp, _, _, adv, mask = random_batch(seed)
    cfg = ObjectiveConfig(beta=0.0, aggregation=agg)
    (loss, metrics), grad = loss_and_grad(cfg)(logp, logp, None, adv, mask)
    want = -adv[:, None] * normaliser(agg, mask)
    np.testing.assert_allclose(np.asarray(grad), want, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(float(loss), float(np.sum(want)), rtol=1e-5, atol=1e-7)
    assert float(metrics["clip_fraction"]) == 0 and float(metrics["ratio_mean"]) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "ratio, adv, zero", [(1.5, 1.0, True), (1.5, -1.0, False), (0.5, -1.0, True), (0.5, 1.0, False)]
)
def test_clipping_zeroes_the_gradient_only_on_the_clipped_side(ratio, adv, zero):
    cfg = ObjectiveConfig(beta=0.0, clip_eps_low=0.2, clip_eps_high=0.3)
    logp = np.full((N, L), -1.0, np.float32)
    old = (logp - np.log(ratio)).astype(np.float32)
    mask = np.ones((N, L), np.float32)
    (_, metrics), grad = loss_and_grad(cfg)(logp, old, None, np.full(N, adv, np.float32), mask)
    grad = np.asarray(grad)
    if zero:
        assert np.all(grad == 0) and float(metrics["clip_fraction"]) == 1.0
    else:  # the unclipped branch is the minimum: d(−ρA)/dlogp = −ρA per token, / N·L
        np.testing.assert_allclose(grad, -ratio * adv / (N * L), rtol=1e-5)
        assert float(metrics["clip_fraction"]) == 0.0


def test_one_sgd_step_on_a_toy_softmax_policy_moves_probabilities_the_right_way():
    vocab = 7
    rng = np.random.default_rng(0)
    logits = jnp.asarray(rng.normal(0, 1, (N, L, vocab)), jnp.float32)
    tokens = jnp.asarray(rng.integers(0, vocab, (N, L)))
    adv = jnp.array([1.0, -1.0, 0.5, -2.0])
    mask = jnp.ones((N, L)).at[2, 4:].set(0)

    @jax.jit
    def token_logp(lg):
        return jnp.take_along_axis(jax.nn.log_softmax(lg), tokens[..., None], -1)[..., 0]  # (N, L)

    old = token_logp(logits)
    cfg = ObjectiveConfig(beta=0.0)
    grad = jax.jit(jax.grad(lambda lg: grpo_loss(token_logp(lg), old, None, adv, mask, cfg)[0]))(logits)
    new = token_logp(logits - 1.0 * grad)
    delta = np.asarray(new - old)
    m = np.asarray(mask) > 0
    assert np.all(delta[np.asarray(adv) > 0][m[np.asarray(adv) > 0]] > 0)
    assert np.all(delta[np.asarray(adv) < 0] < 0)
    assert np.all(delta[~m] == 0)  # masked tokens get no gradient


def test_aggregations_equal_hand_computed_values():
    # ρ = 1, per-token pg loss = −A; with ref − logp = ln 2 on every token, k3 = 1 − ln 2.
    logp = jnp.log(jnp.full((2, 3), 0.25))
    ref = logp + math.log(2.0)
    adv = jnp.array([1.0, 3.0])
    mask = jnp.array([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    k3 = 1 - math.log(2.0)
    want = {
        "token-mean": (-(1 + 1 + 3) / 3, k3),
        "seq-mean-token-mean": ((-(2 / 2) - 3 / 1) / 2, k3),
        "seq-mean-token-sum-norm": (-5 / (2 * 3), 3 * k3 / 6),
    }
    for agg, (pg, kl) in want.items():
        loss, metrics = jitted_loss(ObjectiveConfig(beta=0.1, aggregation=agg))(logp, logp, ref, adv, mask)
        assert float(metrics["pg_loss"]) == pytest.approx(pg, rel=1e-6), agg
        assert float(metrics["kl_loss"]) == pytest.approx(kl, rel=1e-5), agg
        assert float(loss) == pytest.approx(pg + 0.1 * kl, rel=1e-5), agg
        assert float(metrics["kl_ref"]) == pytest.approx(k3, rel=1e-5)
        assert float(metrics["num_tokens"]) == 3 and float(metrics["num_seqs"]) == 2


@pytest.mark.parametrize("agg", AGGS)
def test_micro_batch_sum_equals_full_batch(agg):
    logp, old, ref, adv, mask = random_batch(3, n=6)
    mask[5] = 0  # an empty rollout, counted by nobody
    cfg = ObjectiveConfig(beta=0.05, aggregation=agg)
    totals = dict(num_tokens=mask.sum(), num_seqs=float((mask.sum(-1) > 0).sum()), max_len=L)

    def loss(lp, sl, **kw):
        return grpo_loss(lp, old[sl], ref[sl], adv[sl], mask[sl], cfg, **kw)[0]

    full, full_grad = jax.jit(jax.value_and_grad(lambda lp: loss(lp, slice(None))))(logp)
    parts = [slice(0, 2), slice(2, 6)]
    sums, grads = zip(
        *(jax.jit(jax.value_and_grad(lambda lp, s=s: loss(lp, s, **totals)))(logp[s]) for s in parts)
    )
    assert float(sum(sums)) == pytest.approx(float(full), rel=1e-5, abs=1e-7)
    np.testing.assert_allclose(
        np.concatenate([np.asarray(g) for g in grads]), np.asarray(full_grad), atol=1e-7
    )


def test_beta_zero_ignores_ref_and_beta_positive_needs_it():
    logp, old, ref, adv, mask = random_batch(4)
    cfg = ObjectiveConfig(beta=0.0)
    a, _ = jitted_loss(cfg)(logp, old, None, adv, mask)
    b, m = jitted_loss(cfg)(logp, old, np.full_like(ref, np.nan), adv, mask)
    assert float(a) == float(b) and float(m["kl_ref"]) == 0.0
    with pytest.raises(ValueError, match="ref_logp"):
        grpo_loss(logp, old, None, adv, mask, ObjectiveConfig(beta=0.01))


@settings(max_examples=30, deadline=None)
@given(
    logp=st.lists(st.floats(-20, 0), min_size=8, max_size=8),
    delta=st.lists(st.floats(-5, 5).filter(lambda x: abs(x) > 1e-3), min_size=8, max_size=8),
)
def test_k3_is_zero_at_ref_and_positive_elsewhere(logp, delta):
    lp = jnp.asarray(logp, jnp.float32)
    assert np.all(np.asarray(kl_k3(lp, lp)) == 0)
    assert np.all(np.asarray(kl_k3(lp, lp + jnp.asarray(delta, jnp.float32))) > 0)


@pytest.mark.slow
def test_gradients_flow_to_logp_only_and_it_jits():
    logp, old, ref, adv, mask = random_batch(5)
    cfg = ObjectiveConfig(beta=0.1)

    def f(lp, o, r, a):
        return grpo_loss(lp, o, r, a, mask, cfg)[0]

    grads = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))(logp, old, ref, adv)
    assert np.any(np.asarray(grads[0]) != 0)
    assert all(np.all(np.asarray(g) == 0) for g in grads[1:])
    np.testing.assert_allclose(
        float(jax.jit(f)(logp, old, ref, adv)), float(f(logp, old, ref, adv)), rtol=1e-6
    )


def test_metrics_on_a_hand_made_case():
    logp = jnp.zeros((1, 4))
    old = jnp.log(jnp.array([[1.0, 0.5, 2.0, 1.0]]))  # ρ = 1, 2, 0.5, 1
    mask = jnp.array([[1.0, 1.0, 1.0, 0.0]])
    _, m = jitted_loss(ObjectiveConfig(beta=0.0))(logp, old, None, jnp.array([1.0]), mask)
    assert float(m["clip_fraction"]) == pytest.approx(1 / 3)  # ρ = 2 with A > 0 is clipped; ρ = 0.5 is not
    assert float(m["ratio_mean"]) == pytest.approx((1 + 2 + 0.5) / 3)
    assert float(m["approx_kl"]) == pytest.approx(0.5 * 2 * math.log(2) ** 2 / 3, rel=1e-6)


def test_kl_clamp_keeps_far_off_tokens_finite():
    logp = jnp.full((1, 2), -100.0)
    ref = jnp.zeros((1, 2))  # ref − logp = 100: exp overflows float32 without the clamp
    args = (logp, logp, ref, jnp.ones(1), jnp.ones((1, 2)))
    clamped = ObjectiveConfig(beta=1.0, kl_clamp=10.0)
    (loss, _), grad = loss_and_grad(clamped)(*args)
    assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(grad)))
    assert float(loss) == pytest.approx(-1.0 + math.exp(10) - 10 - 1, rel=1e-5)
    assert not np.isfinite(float(loss_and_grad(ObjectiveConfig(beta=1.0))(*args)[0][0]))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(clip_eps_low=0.0), "clip_eps_low"),
        (dict(clip_eps_low=1.0), "clip_eps_low"),
        (dict(clip_eps_high=-0.1), "clip_eps_high"),
        (dict(clip_eps_high=0.0), "clip_eps_high"),
        (dict(beta=-0.01), "beta"),
        (dict(beta=math.nan), "beta"),
        (dict(kl_estimator="k4"), "kl_estimator"),
        (dict(kl_clamp=0.0), "kl_clamp"),
        (dict(aggregation="sum"), "aggregation"),
    ],
)
def test_bad_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ObjectiveConfig(**kwargs)


def test_shape_mismatch_raises():
    logp, old, ref, adv, mask = random_batch(6)
    with pytest.raises(ValueError, match="advantages"):
        grpo_loss(logp, old, ref, adv[:-1], mask, ObjectiveConfig())
    with pytest.raises(ValueError, match="ref_logp"):
        grpo_loss(logp, old, ref[:, :-1], adv, mask, ObjectiveConfig())
    with pytest.raises(ValueError, match="old_logp"):
        grpo_loss(logp, old[:-1], ref, adv, mask, ObjectiveConfig())
