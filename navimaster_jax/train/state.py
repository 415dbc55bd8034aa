"""The explicit training state pytree, the optimizer, and the trainable-subset mask.

`TrainState(step, params, opt_state, rng)` is everything an update changes; it is passed into the jitted
update step and donated, so nothing mutable lives on a module. `params` is the `nnx.State` of the policy
(`nnx.split(model)[1]`); the graph definition stays outside and is merged inside jit.

Trainable subsets (config.optim.trainable) are labels computed from parameter paths:
  full                 every parameter trains;
  language_only        everything under `visual/` is frozen (tower and merger);
  frozen_vision_tower  `visual/patch_embed` and `visual/blocks` are frozen, the merger trains;
  lora                 only LoRA adapters (`…/lora/a`, `…/lora/b`, models/lora.py) train; the trainer's state
                       then holds the adapters alone and the frozen base beside it (train/lora_state.py).
Frozen leaves get `optax.set_to_zero` (no Adam moments are allocated for them) and the update step keeps
their old values by selection, so they stay bit-identical (x + 0.0 would flip a −0.0). The whole optimizer
is wrapped in `skip_nonfinite` (optax.apply_if_finite's contract without its lax.cond): a step with a
non-finite gradient becomes a zero update that leaves the Adam moments as they were, and
`last_step_finite(opt_state)` reports it (the GRPO loop and SFT count, log and stop on it).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from navimaster_jax.train.config import OptimConfig

# Regexes over "/"-joined parameter paths; a match means FROZEN for that mode.
FROZEN_PATTERNS: dict[str, tuple[str, ...]] = {
    "full": (),
    "language_only": (r"^visual/",),
    "frozen_vision_tower": (r"^visual/patch_embed/", r"^visual/blocks/"),
    "lora": (r"^(?!(.*/)?lora/[ab]$)",),  # everything but the adapter weights
}


class TrainState(NamedTuple):
    """Everything the update step reads and writes.

    Attributes:
      step: int32 scalar, optimizer steps attempted so far (skipped non-finite steps included).
      params: the policy's nnx.State (a pytree of arrays).
      opt_state: the optax state.
      rng: uint32 (2,) PRNG key; a step's key is fold_in(rng, step).
    """

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def path_str(path: tuple[Any, ...]) -> str:
    """A tree path from `jax.tree_util.tree_flatten_with_path` as "a/b/0/c" (Variable `.value` dropped)."""
    parts = []
    for k in path:
        name = getattr(k, "key", getattr(k, "idx", getattr(k, "name", None)))
        if name is None:
            name = str(k)
        if name == "value":
            continue
        parts.append(str(name))
    return "/".join(parts)


def trainable_mask(params: Any, trainable: str) -> Any:
    """A pytree of bools like `params`: True where the leaf is trained.

    Args:
      params: the parameter pytree.
      trainable: a key of FROZEN_PATTERNS.

    Returns:
      The mask pytree (same structure, Python bool leaves).
    """
    if trainable not in FROZEN_PATTERNS:
        raise ValueError(
            f"config.optim.trainable must be one of {sorted(FROZEN_PATTERNS)}, got {trainable!r}"
        )
    patterns = [re.compile(p) for p in FROZEN_PATTERNS[trainable]]
    return jax.tree_util.tree_map_with_path(
        lambda p, _: not any(r.search(path_str(p)) for r in patterns), params
    )


def learning_rate_schedule(config: OptimConfig, total_steps: int) -> optax.Schedule:
    """Warm-up then linear / constant / cosine over `total_steps` optimizer steps.

    Args:
      config: the optim block.
      total_steps: the run's optimizer steps (the decay horizon).

    Returns:
      step -> learning rate.
    """
    peak, end, warm = config.learning_rate, config.end_learning_rate, config.warmup_steps
    decay = max(total_steps - warm, 1)
    if config.schedule == "constant":
        main = optax.constant_schedule(peak)
    elif config.schedule == "linear":
        main = optax.linear_schedule(peak, end, decay)
    elif config.schedule == "cosine":
        main = optax.cosine_decay_schedule(peak, decay, alpha=end / peak if peak else 0.0)
    else:
        raise ValueError(f"config.optim.schedule={config.schedule!r} is unknown")
    if warm == 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, peak, warm), main], [warm])


def make_optimizer(
    config: OptimConfig, mask: Any, total_steps: int
) -> tuple[optax.GradientTransformation, Callable]:
    """AdamW with global-norm clipping over the trainable leaves, skipping non-finite steps; frozen leaves
    get zero updates. The one optimizer builder (the GRPO trainer and SFT).

    Args:
      config: the optim block.
      mask: `trainable_mask(params, …)`.
      total_steps: decay horizon of the schedule.

    Returns:
      (optimizer, schedule).
    """
    schedule = learning_rate_schedule(config, total_steps)
    parts = []
    if config.max_grad_norm is not None:
        parts.append(optax.clip_by_global_norm(config.max_grad_norm))
    parts.append(
        optax.adamw(schedule, b1=config.b1, b2=config.b2, eps=config.eps, weight_decay=config.weight_decay)
    )
    train = optax.chain(*parts)
    labels = jax.tree.map(lambda m: "train" if m else "frozen", mask)
    tx = optax.multi_transform({"train": train, "frozen": optax.set_to_zero()}, labels)
    return skip_nonfinite(tx), schedule


class SkipNonFiniteState(NamedTuple):
    """skip_nonfinite's state: the inner optimizer's, and the counters the loop logs and stops on."""

    inner_state: Any
    last_finite: jax.Array  # bool: the last step's gradients were finite (it was applied)
    notfinite_count: jax.Array  # int32: non-finite steps in a row
    total_notfinite: jax.Array  # int32: non-finite steps in all


def skip_nonfinite(inner: optax.GradientTransformation) -> optax.GradientTransformation:
    """`inner`, except that a step with a non-finite gradient is a zero update that keeps the inner state.

    The same contract as `optax.apply_if_finite` (whose field names the state keeps), without its
    `lax.cond`: both outcomes are selected elementwise, which XLA fuses into the donated update, while the
    cond made the update hold a second copy of the optimizer state (+50 MB peak RSS on the stand-in GRPO
    step, measured; the Adam moments' size on a 7B). It never gives up: the loop stops the run after
    train.max_consecutive_nonfinite skips.
    """

    def init(params):
        # Separate arrays: the whole state is donated to the update, one buffer cannot be donated twice.
        return SkipNonFiniteState(
            inner.init(params), jnp.array(True), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)
        )

    def update(updates, state, params=None):
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(u)) for u in jax.tree.leaves(updates)]))
        safe = jax.tree.map(lambda u: jnp.where(finite, u, jnp.zeros_like(u)), updates)
        new_updates, new_inner = inner.update(safe, state.inner_state, params)
        new_updates = jax.tree.map(lambda u: jnp.where(finite, u, jnp.zeros_like(u)), new_updates)
        new_inner = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new_inner, state.inner_state)
        bad = (~finite).astype(jnp.int32)
        return new_updates, SkipNonFiniteState(new_inner, finite, (state.notfinite_count + bad) * bad,
                                               state.total_notfinite + bad)  # fmt: skip

    return optax.GradientTransformation(init, update)


def last_step_finite(opt_state: Any, default: Any = True) -> jax.Array:
    """Whether the optimizer's last step was applied (its gradients were finite), a bool scalar.

    `default` answers for an optimizer without make_optimizer's skip_nonfinite wrapper (which skips nothing).
    """
    return getattr(opt_state, "last_finite", jnp.asarray(default))


def create_state(params: Any, tx: optax.GradientTransformation, seed: int) -> TrainState:
    """The initial state: step 0, the given params, fresh optimizer state, PRNGKey(seed).

    Args:
      params: the policy's parameters (nnx.State).
      tx: the optimizer.
      seed: config.seed.

    Returns:
      TrainState.
    """
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        rng=jax.random.PRNGKey(seed),
    )
