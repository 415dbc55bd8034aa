"""The SFT loop: token-mean cross-entropy on the targets of sft/data.py, one jitted donated AdamW step.

The loss is −mean log π over the response tokens (models/scoring.response_logprobs with G = 1, optionally
with a stop-gradient prompt). The optimizer is the trainer's own (train/state.make_optimizer): AdamW with
global-norm clipping, linear warm-up then cosine to 10 % of the peak, non-finite steps skipped; SFT stops
at the first non-finite step. On real Qwen2.5-VL the paper trains GRPO directly (R1-Zero) and SFT is off;
a random stand-in first needs the answer format and coarse grounding, which this gives it in minutes. The
result is an HF directory (`export_hf`) that the GRPO loop loads like any other model.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from navimaster_jax.data.samples import Sample
from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.loading import export_hf
from navimaster_jax.models.scoring import ScoreInputs, response_logprobs
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.sft.config import SFTConfig
from navimaster_jax.sft.data import batch_groups, batch_schedule, encode_examples, make_batch
from navimaster_jax.train.config import OptimConfig
from navimaster_jax.train.state import last_step_finite, make_optimizer


def optim_config(cfg: SFTConfig) -> OptimConfig:
    """The OptimConfig SFT trains with: cosine from the peak to 10 % after cfg.warmup_steps of warm-up."""
    return OptimConfig(
        learning_rate=cfg.learning_rate,
        schedule="cosine",
        warmup_steps=cfg.warmup_steps,
        end_learning_rate=cfg.learning_rate * 0.1,
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
    )


def sft_loss(
    model: nnx.Module,
    batch: ScoreInputs,
    *,
    prompt_gradient: bool = True,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Token-mean cross-entropy over response tokens, and its metrics (loss, mean target log-prob)."""
    logp = response_logprobs(model, batch, prompt_gradient=prompt_gradient)  # (P, T)
    m = jnp.asarray(batch.mask, jnp.float32).reshape(logp.shape)
    n_tok = jnp.maximum(m.sum(), 1.0)
    loss = -(logp * m).sum() / n_tok
    return loss, {"loss": loss, "tokens": m.sum(), "target_logp_mean": (logp * m).sum() / n_tok}


class SFTTrainer:
    """One jitted, donated AdamW step over (params, opt_state) for a fixed model graph.

    Args:
      model: the QwenVL to train (its params are the starting point).
      cfg: SFTConfig.
    """

    def __init__(self, model: nnx.Module, cfg: SFTConfig):
        self.graphdef, params, self.rest = nnx.split(model, nnx.Param, ...)
        # Own copies: the step donates its params, which must not delete the caller's model arrays.
        self.params = jax.tree.map(jnp.copy, params)
        mask = jax.tree.map(lambda _: True, self.params)
        self.tx, self.schedule = make_optimizer(optim_config(cfg), mask, cfg.steps)
        self.opt_state = self.tx.init(self.params)
        self.prompt_gradient = cfg.prompt_gradient
        self.step_count = 0
        self.trace_count = 0
        self._step = jax.jit(self._step_impl, donate_argnums=(0, 1))
        self._eval = jax.jit(self._eval_impl)

    def _loss(self, params, rest, batch):
        return sft_loss(nnx.merge(self.graphdef, params, rest), batch, prompt_gradient=self.prompt_gradient)

    def _step_impl(self, params, opt_state, rest, batch):
        self.trace_count += 1
        (_, metrics), grads = jax.value_and_grad(self._loss, has_aux=True)(params, rest, batch)
        updates, opt_state = self.tx.update(grads, opt_state, params)
        metrics["grad_norm"] = optax.global_norm(grads)
        metrics["finite"] = last_step_finite(opt_state) & jnp.isfinite(metrics["loss"])
        return optax.apply_updates(params, updates), opt_state, metrics

    def _eval_impl(self, params, rest, batch):
        return self._loss(params, rest, batch)[1]

    def step(self, batch: ScoreInputs) -> dict[str, float]:
        """One update; raises FloatingPointError naming the step on a non-finite loss or gradient."""
        params, opt_state, metrics = self._step(self.params, self.opt_state, self.rest, batch)
        metrics = {k: float(v) for k, v in metrics.items()}
        if not metrics.pop("finite"):
            raise FloatingPointError(f"SFT step {self.step_count}: non-finite loss/grad {metrics}")
        self.params, self.opt_state = params, opt_state
        self.step_count += 1
        return metrics

    def evaluate(self, batch: ScoreInputs) -> dict[str, float]:
        """Loss metrics without an update."""
        return {k: float(v) for k, v in self._eval(self.params, self.rest, batch).items()}

    def model(self) -> nnx.Module:
        """The model with the current params."""
        return nnx.merge(self.graphdef, self.params, self.rest)


def _run_identity(cfg: SFTConfig, n_examples: int) -> dict[str, Any]:
    """The settings a checkpoint must share with the run that resumes it (else the resume is not exact)."""
    keys = ("steps", "batch_size", "learning_rate", "warmup_steps", "weight_decay", "max_grad_norm",
            "max_target_length", "seed", "prompt_gradient")  # fmt: skip
    return {"examples": n_examples, **{k: getattr(cfg, k) for k in keys}}


def _resume(trainer: SFTTrainer, ckpt: Any, run: dict[str, Any], metrics_path: str) -> list[dict[str, Any]]:
    """Restores the trainer from the latest checkpoint; returns the metrics written up to it (the file is
    cut back there, so a line written after the checkpoint is neither lost nor duplicated)."""
    state, meta = ckpt.restore({"params": trainer.params, "opt_state": trainer.opt_state})
    for k, v in run.items():
        if meta["run"].get(k) != v:
            raise ValueError(
                f"{ckpt.directory}: its checkpoint was written by a run with {k}={meta['run'].get(k)!r}, "
                f"this run has {k}={v!r}; resume with the same settings or use another output directory"
            )
    trainer.params, trainer.opt_state = state["params"], state["opt_state"]
    trainer.step_count = int(meta["step"])
    lines = (
        open(metrics_path).read().splitlines()[: trainer.step_count] if os.path.isfile(metrics_path) else []
    )
    if len(lines) != trainer.step_count:
        raise ValueError(
            f"{metrics_path}: {len(lines)} lines, the checkpoint is at step {trainer.step_count}: the run "
            "directory is incomplete"
        )
    with open(metrics_path, "w") as f:
        f.writelines(line + "\n" for line in lines)
    return [json.loads(line) for line in lines]


def train_sft(
    model: nnx.Module,
    config: ModelConfig,
    encoder: PromptEncoder,
    samples: Sequence[Sample],
    cfg: SFTConfig,
    *,
    out_dir: str | os.PathLike | None = None,
    source_dir: str | None = None,
    log: Callable[[str], None] = print,
) -> tuple[nnx.Module, list[dict[str, Any]]]:
    """Runs SFT and (optionally) exports the result as an HF directory.

    Args:
      model: the starting QwenVL (not modified).
      config: its ModelConfig.
      encoder: its PromptEncoder.
      samples: training samples with thoughts.
      cfg: SFTConfig.
      out_dir: when given, metrics.jsonl is written there during training and the final model is
        exported to ``out_dir/model`` (atomically, so a complete export marks success). With
        ``cfg.checkpoint_every``, ``out_dir/checkpoints`` holds the latest (params, optimizer state) and a
        rerun into the same directory resumes from it: the batch order is a function of the seed, so the
        resumed run ends with the same parameters as an uninterrupted one.
      source_dir: the starting model directory (tokenizer / preprocessor files copied into the export).
      log: progress printer.

    Returns:
      (trained model, per-step metrics).
    """
    if not samples:
        raise ValueError("train_sft: no training samples")
    examples = encode_examples(encoder, samples, cfg.max_target_length)
    trainer = SFTTrainer(model, cfg)
    schedule = batch_schedule(batch_groups(examples, encoder), cfg.batch_size, cfg.steps, cfg.seed)
    history: list[dict[str, Any]] = []
    metrics_file = ckpt = None
    run = _run_identity(cfg, len(examples))
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        metrics_path = os.path.join(out_dir, "metrics.jsonl")
        if cfg.checkpoint_every is not None:
            from navimaster_jax.train.checkpoint import Checkpointer

            ckpt = Checkpointer(out_dir, keep=1)
            if ckpt.latest_step() is not None:
                history = _resume(trainer, ckpt, run, metrics_path)
                log(f"sft: resumed at step {trainer.step_count}/{cfg.steps} from {ckpt.directory}")
        metrics_file = open(metrics_path, "a" if history else "w")
    t0 = time.time() - (history[-1]["seconds"] if history else 0.0)
    try:
        for step in range(trainer.step_count, cfg.steps):
            m = trainer.step(make_batch(encoder, config, examples, schedule[step], cfg.max_target_length))
            m.update(step=step, seconds=time.time() - t0)
            history.append(m)
            if metrics_file is not None:
                metrics_file.write(json.dumps(m) + "\n")
                metrics_file.flush()
            if ckpt is not None and (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.steps:
                ckpt.save(step + 1, {"params": trainer.params, "opt_state": trainer.opt_state},
                          {"step": step + 1, "run": run})  # fmt: skip
            if step % cfg.log_every == 0 or step == cfg.steps - 1:
                log(
                    f"sft step {step:4d}/{cfg.steps}  loss {m['loss']:.4f}  grad_norm {m['grad_norm']:.3f}  "
                    f"{m['seconds']:.0f}s"
                )
    finally:
        if metrics_file is not None:
            metrics_file.close()
        if ckpt is not None:
            ckpt.close()
    trained = trainer.model()
    if out_dir is not None:
        export_hf(trained, config, os.path.join(out_dir, "model"), source_dir=source_dir)
    return trained, history
