"""The update step on fixed inputs: exact micro-batch accumulation, frozen subsets, non-finite skip, masks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from batches import make_batch, norms_of, optim
from flax import nnx

from navimaster_jax.models import load_pretrained
from navimaster_jax.models.standin import write_standin
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.train.state import create_state, make_optimizer, path_str, trainable_mask
from navimaster_jax.train.update import UpdateBatch, Updater


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    m, cfg = load_pretrained(write_standin(str(tmp_path_factory.mktemp("m")), preset="tiny", seed=1))
    return nnx.split(m), cfg


def test_trainable_masks_by_path(model):
    (_, params), _ = model
    for mode, frozen_prefixes in [
        ("full", ()),
        ("language_only", ("visual/",)),
        ("frozen_vision_tower", ("visual/patch_embed/", "visual/blocks/")),
    ]:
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


@pytest.mark.slow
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
    assert abs(float(wrong["sums"]["loss"]) - float(acc_w["sums"]["loss"])) > 1e-3 * abs(
        float(acc_w["sums"]["loss"])
    )
    assert up.trace_counts["grad"] == 1


def optax_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


@pytest.mark.slow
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
    for (p, a), b, keep in zip(
        jax.tree_util.tree_flatten_with_path(after)[0], jax.tree.leaves(before), jax.tree.leaves(mask)
    ):
        if keep:
            moved += int(not np.array_equal(a, b))
        else:
            assert a.tobytes() == b.tobytes(), f"frozen {path_str(p)} changed"
    assert moved > 0 and int(state.step) == 2

    # A NaN advantage makes the loss non-finite: the step is skipped (state.skip_nonfinite), params and Adam
    # moments kept, the skip counted in the optimizer state and the step counted.
    bad = [b._replace(advantages=np.full_like(b.advantages, np.nan)) for b in batches]  # same shapes
    opt_before = jax.tree.map(np.asarray, state.opt_state)
    state2, m = up.step(state, bad, norms_of(bad))
    assert int(m["finite"]) == 0 and int(state2.step) == 3
    for a, b in zip(jax.tree.leaves(state2.params), jax.tree.leaves(after)):
        np.testing.assert_array_equal(np.asarray(a), b)
    for a, b in zip(jax.tree.leaves(state2.opt_state.inner_state), jax.tree.leaves(opt_before.inner_state)):
        np.testing.assert_array_equal(np.asarray(a), b)
    assert int(state2.opt_state.notfinite_count) == 1 and int(state2.opt_state.total_notfinite) == 1
    assert not bool(state2.opt_state.last_finite)
    state3, m = up.step(state2, batches, norms_of(batches))  # a finite step applies again and resets the run
    assert int(m["finite"]) == 1 and int(state3.opt_state.notfinite_count) == 0
    assert up.trace_counts["apply"] == 1  # the skip path does not retrace
