"""The jitted GRPO update: micro-batch gradients with exact accumulation, then one donated optimizer step.

One optimizer step over a batch of prompts × G responses:

  for each micro-batch m:   acc ← acc + ∇θ Σ_m loss_m      (jit `_grad`, acc donated)
  state ← apply(state, acc)                               (jit `_apply`, state donated)

`grpo_loss` receives the WHOLE batch's normalisers (valid tokens, live sequences, T), so the sum of the
micro-batch losses is the full-batch loss and the accumulated gradient is exact, whatever the split.
Micro-batches are whole prompts (micro_batch_size / G each), so a prompt's images are encoded in the same
micro-batch as its responses; a host loop, not a scan, because image grids may differ between them.

Non-finite loss or gradients: the optimizer is wrapped in `state.skip_nonfinite` (optax.apply_if_finite's contract),
which turns the step into a zero update and keeps its inner state; a non-finite loss poisons the
gradients so it skips too. `_apply` reports `finite = 0` and the loop counts, logs and, after
train.max_consecutive_nonfinite skips in a row, stops. Frozen leaves (state.trainable_mask) are always
returned unchanged (selected, so even a −0.0 stays bit-identical).

LoRA (optim.trainable = "lora", train/lora_state.py): `params` are the adapters and `frozen` the base, merged
into one model inside the loss, so gradients and the accumulator exist for the adapters only; a step's
micro-batch m drops adapter inputs with lora.dropout_key(rng, step, m) when lora.dropout > 0.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from navimaster_jax.models import lora
from navimaster_jax.models.scoring import DEFAULT_CHUNK, ScoreInputs, response_logprobs
from navimaster_jax.objective import ObjectiveConfig, grpo_loss
from navimaster_jax.train.state import TrainState, last_step_finite

#: Loss metrics averaged over valid tokens across micro-batches.
_TOKEN_METRICS = ("clip_fraction", "ratio_mean", "approx_kl", "kl_ref")


def cast(params: Any, dtype: Any) -> Any:
    """Floating leaves cast to `dtype` (a no-op for leaves already in it)."""
    return jax.tree.map(lambda p: p.astype(dtype) if jnp.issubdtype(p.dtype, jnp.floating) else p, params)


class UpdateBatch(NamedTuple):
    """One micro-batch: the scorer inputs plus the per-token/per-rollout training targets.

    score: ScoreInputs of P prompts × G responses.
    old_logp: (P·G, T) float32 π_old log-probs.
    ref_logp: (P·G, T) float32 π_ref log-probs, or None when β = 0.
    advantages: (P·G,) float32.
    """

    score: ScoreInputs
    old_logp: Any
    ref_logp: Any
    advantages: Any


class Updater:
    """Holds the jitted gradient, apply and scoring functions for one graph, optimizer and objective.

    Args:
      graphdef: `nnx.split(model)[0]` (set `model.language_model.remat` before splitting).
      tx: the optimizer (state.make_optimizer).
      objective: the objective block.
      mask: trainable mask pytree (state.trainable_mask).
      compute_dtype: params are cast to it inside the loss (master params stay in their dtype).
      chunk: T-chunk of the vocabulary projection.
      state_sharding: optional TrainState of NamedShardings (sharding.state_shardings); pins the output
        layout of the update so donated buffers keep their mesh layout step after step.
      frozen: params merged with the trained ones in every forward pass but never differentiated (the base
        under LoRA adapters), or None (the state's params are the whole model).
    """

    def __init__(
        self,
        graphdef: Any,
        tx: optax.GradientTransformation,
        objective: ObjectiveConfig,
        mask: Any,
        *,
        compute_dtype: Any = jnp.float32,
        chunk: int = DEFAULT_CHUNK,
        state_sharding: Any = None,
        frozen: Any = None,
    ):
        self.graphdef, self.tx, self.objective, self.mask, self.chunk = graphdef, tx, objective, mask, chunk
        self.frozen = frozen
        self.compute_dtype = jnp.dtype(compute_dtype)
        self.trace_counts: collections.Counter[str] = collections.Counter()
        grad_out = apply_out = None
        if state_sharding is not None:
            rep = jax.sharding.NamedSharding(state_sharding.step.mesh, jax.sharding.PartitionSpec())
            grads = jax.tree.map(lambda s: s, state_sharding.params)
            grad_out = {"grads": grads, "sums": rep}
            apply_out = (state_sharding, rep)
        self._grad = jax.jit(self._grad_impl, donate_argnames=("acc",), out_shardings=grad_out)
        self._zeros = jax.jit(self._zeros_impl, out_shardings=grad_out)
        # acc is not donated to _apply: its buffers have no output to alias (the state's outputs take the
        # state's own buffers), so donating it would only raise a warning.
        self._apply = jax.jit(self._apply_impl, donate_argnames=("state",), out_shardings=apply_out)
        self._score = jax.jit(self._score_impl)

    # --- jitted bodies -------------------------------------------------------------------------------
    def _model(self, params, frozen):
        trained = cast(params, self.compute_dtype)
        if frozen is None:
            return nnx.merge(self.graphdef, trained)
        return nnx.merge(self.graphdef, cast(frozen, self.compute_dtype), trained)

    def _loss(self, params, batch: UpdateBatch, norms, frozen=None, key=None):
        model = self._model(params, frozen)
        lora.set_dropout_keys(model, key)  # a no-op without adapters that drop
        logp = response_logprobs(model, batch.score, chunk=self.chunk)  # (N, T)
        mask = jnp.asarray(batch.score.mask).reshape(logp.shape)
        loss, metrics = grpo_loss(
            logp,
            batch.old_logp,
            batch.ref_logp,
            batch.advantages,
            mask,
            self.objective,
            num_tokens=norms[0],
            num_seqs=norms[1],
            max_len=norms[2],
        )
        return loss, metrics

    def _grad_impl(self, params, acc, batch: UpdateBatch, norms, frozen=None, key=None):
        self.trace_counts["grad"] += 1
        key = None if key is None else lora.dropout_key(*key)  # key = (state.rng, state.step, micro-batch)
        (loss, metrics), grads = jax.value_and_grad(self._loss, has_aux=True)(
            params, batch, norms, frozen, key
        )
        grads = jax.tree.map(lambda g, m: g if m else jnp.zeros_like(g), grads, self.mask)
        w = metrics["num_tokens"]
        sums = {k: metrics[k] * w for k in _TOKEN_METRICS}
        sums.update(loss=loss, pg_loss=metrics["pg_loss"], kl_loss=metrics["kl_loss"], tokens=w)
        new_grads = jax.tree.map(lambda a, g: a + g.astype(a.dtype), acc["grads"], grads)
        new_sums = {k: acc["sums"][k] + v for k, v in sums.items()}
        return {"grads": new_grads, "sums": new_sums}

    def _apply_impl(self, state: TrainState, acc):
        self.trace_counts["apply"] += 1
        grads, sums = acc["grads"], acc["sums"]
        grad_norm = optax.global_norm(grads)
        loss_ok = jnp.isfinite(sums["loss"])
        grads = jax.tree.map(lambda g: jnp.where(loss_ok, g, jnp.nan).astype(g.dtype), grads)
        updates, opt_state = self.tx.update(grads, state.opt_state, state.params)  # skip_nonfinite inside
        new = optax.apply_updates(state.params, updates)
        params = jax.tree.map(lambda n, o, m: n if m else o, new, state.params, self.mask)
        tokens = jnp.maximum(sums["tokens"], 1.0)
        metrics = {k: sums[k] / tokens for k in _TOKEN_METRICS}
        metrics.update(
            loss=sums["loss"],
            pg_loss=sums["pg_loss"],
            kl_loss=sums["kl_loss"],
            grad_norm=grad_norm,
            finite=last_step_finite(opt_state, loss_ok & jnp.isfinite(grad_norm)).astype(jnp.int32),
        )
        return TrainState(state.step + 1, params, opt_state, state.rng), metrics

    def _score_impl(self, params, score: ScoreInputs, frozen=None):
        self.trace_counts["score"] += 1
        return response_logprobs(self._model(params, frozen), score, chunk=self.chunk)

    # --- host entry points ---------------------------------------------------------------------------
    def _zeros_impl(self, params):
        names = (*_TOKEN_METRICS, "loss", "pg_loss", "kl_loss", "tokens")
        return {
            "grads": jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params),
            "sums": {k: jnp.zeros((), jnp.float32) for k in names},
        }

    def zeros_like_acc(self, params) -> dict[str, Any]:
        """A fresh accumulator: float32 zero gradients like params and zero metric sums, laid out exactly
        like `_grad`'s output (same shardings), so the second micro-batch does not recompile."""
        return self._zeros(params)

    def score(self, params: Any, score: ScoreInputs) -> jax.Array:
        """(P·G, T) log-probs of the responses under `params` (π_old recomputation, π_ref)."""
        return self._score(params, score, self.frozen)

    def step(self, state: TrainState, batches: Sequence[UpdateBatch], norms: Any) -> tuple[TrainState, dict]:
        """One optimizer step over micro-batches whose losses sum to the full-batch loss.

        Args:
          state: the train state (donated: do not reuse it after the call).
          batches: the micro-batches of this optimizer step.
          norms: (3,) float32 [valid tokens, live sequences, T] of the whole step's batch.

        Returns:
          (new state, metrics as device scalars: loss, pg_loss, kl_loss, clip_fraction, ratio_mean,
          approx_kl, kl_ref, grad_norm, finite).
        """
        if not batches:
            raise ValueError("Updater.step needs at least one micro-batch")
        norms = jnp.asarray(norms, jnp.float32)
        acc = self.zeros_like_acc(state.params)
        for i, b in enumerate(batches):
            acc = self._grad(state.params, acc, b, norms, self.frozen, (state.rng, state.step, i))
        return self._apply(state, acc)
