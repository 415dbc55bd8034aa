"""The GRPO training loop: `train_and_evaluate(config, workdir)`.

Per rollout step r (B = rollout.prompts_per_rollout prompts from the DataMixer):
  1. rollout: G responses per prompt with the current params (sampler dtype), seed from fold_in(rng, r);
  2. parse → original frame → reward kernel → advantages (rollout.RolloutEngine);
  3. π_old log-probs: the sampler's, or recomputed by the scorer (config.recompute_old_logprobs);
     π_ref log-probs from the frozen reference params (only when β > 0; otherwise never loaded);
  4. updates_per_rollout optimizer steps over consecutive slices of train.prompts_per_update prompts,
     each accumulated exactly over micro-batches of whole prompts (update.Updater).
With rollout.dynamic_sampling (DAPO) step 1 is repeated on further prompts of the schedule, up to max_tries
rounds of B prompts, until B groups with an informative reward spread are collected; steps 2–4 then run on
those B groups (fixed shapes: nothing recompiles). A batch still short after max_tries rounds is handled by
dynamic_sampling.on_exhausted and logged with the step and the counts (`dynamic/*` metrics every step);
reward/, parse/ and response/ metrics stay the first round's (the policy on fresh prompts, unfiltered).
Non-finite rewards/advantages skip the rollout step's updates; a non-finite loss or gradient skips that
optimizer step (params and optimizer state kept). Both are logged with the step and counted; after
train.max_consecutive_nonfinite skips in a row the run stops with an error.

With config.online (issue #16) steps 1–2 are online_loop.OnlineRollouts: B groups of G episodes in the
simulators, one turn per row; step 4 is then one optimizer step over all the rows.

Checkpoints (checkpoint.Checkpointer) at rollout boundaries every checkpoint.every_steps optimizer
steps and at the end; a workdir with a checkpoint resumes from it (state, mixer position, counters,
metrics.jsonl lines). The final policy is exported to workdir/export as an HF directory.
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import logging
from flax import nnx

from navimaster_jax.data.pools import DataError, load_pools, make_mixer
from navimaster_jax.models.host_memory import to_host
from navimaster_jax.models.loading import export_hf, load_pretrained
from navimaster_jax.models.policy import Policy
from navimaster_jax.models.qwen2_5_vl import QwenVL
from navimaster_jax.models.scoring import ScoreInputs
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.train import local_rows, lora_state
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.checkpoint import Checkpointer
from navimaster_jax.train.config import TrainConfig, validate
from navimaster_jax.train.logger import MetricsLogger, write_config
from navimaster_jax.train.online_loop import OnlineRollouts
from navimaster_jax.train.rollout import (
    DynamicSamplingExhausted,
    RolloutBatch,
    RolloutEngine,
    rollout_seed,
    sample_dynamic,
)
from navimaster_jax.train.state import TrainState, create_state, make_optimizer, trainable_mask
from navimaster_jax.train.update import UpdateBatch, Updater

__all__ = [
    "DataError",
    "DynamicSamplingExhausted",
    "NonFiniteError",
    "build_graphdef",
    "put_batch",
    "rollout_seed",
    "train_and_evaluate",
]


class NonFiniteError(RuntimeError):
    """Too many consecutive non-finite steps."""


def build_graphdef(model_config: Any, dtype: Any, remat: bool) -> Any:
    """The compute-dtype graph of the policy (no weights), with decoder remat set for training."""
    abstract = nnx.eval_shape(lambda: QwenVL(model_config, dtype=dtype, rngs=nnx.Rngs(0)))
    abstract.language_model.remat = remat
    return nnx.split(abstract)[0]


class _Run:
    """Everything a run holds between steps (built once by train_and_evaluate)."""

    def __init__(self, cfg: TrainConfig, workdir: str):
        self.cfg, self.workdir = cfg, workdir
        if not cfg.model_path or not os.path.isdir(cfg.model_path):
            raise FileNotFoundError(f"config.model_path: model directory not found: {cfg.model_path!r}")
        self.mesh = shd.make_mesh(cfg.mesh)
        if not cfg.online.enabled:  # the rollout batch splits over the batch shards: checked before any load
            local_rows.check_layout(cfg.rollout.prompts_per_rollout, self.mesh)
        encoder = PromptEncoder.from_pretrained(cfg.model_path, buckets=cfg.data.prompt_buckets)
        if cfg.online.enabled:  # no data schedule: tasks are drawn from the simulators (online_loop.py)
            self.mixer, self.data_counts, self.total_steps = None, {}, cfg.total_steps
        else:
            self.total_steps = self._load_data(encoder)

        model, self.model_config = load_pretrained(cfg.model_path, jnp.dtype(cfg.param_dtype))
        compute = jnp.dtype(cfg.dtype)
        self.graphdef = build_graphdef(self.model_config, compute, cfg.train.remat)
        self.weights = lora_state.split_policy(cfg, self.graphdef, model, self.mesh)
        params = self.weights.trained
        del model
        shards = shd.num_batch_shards(self.mesh)
        per_prompt = 1 if cfg.online.enabled else cfg.rollout.group_size  # online: a turn row, one response
        self.prompts_per_micro = cfg.train.micro_batch_size // per_prompt
        if self.prompts_per_micro % shards:
            raise ValueError(
                f"config.train.micro_batch_size={cfg.train.micro_batch_size} holds "
                f"{self.prompts_per_micro} prompts, not a multiple of the {shards} batch shards "
                f"(config.mesh data × fsdp)"
            )
        self.mask = trainable_mask(params, cfg.optim.trainable)
        self.tx, self.schedule = make_optimizer(cfg.optim, self.mask, self.total_steps)
        state = create_state(params, self.tx, cfg.seed)
        self.state_sharding = shd.state_shardings(state, self.mesh)
        self.state: TrainState = shd.put_tree(state, self.state_sharding)
        # π_ref = the initial policy, frozen, in the compute dtype; not even built when β = 0.
        # A real copy: the state's buffers are donated to the update, the reference must outlive them.
        self.ref_params = (
            shd.put_tree(
                jax.tree.map(lambda p: jnp.array(p, dtype=compute, copy=True), params),
                self.state_sharding.params,
            )
            if cfg.needs_reference
            else None
        )
        del params, state
        self.updater = Updater(
            self.weights.graphdef,
            self.tx,
            cfg.objective,
            self.mask,
            compute_dtype=compute,
            state_sharding=self.state_sharding,
            frozen=self.weights.frozen,
        )
        # RolloutBatch are data-parallel like the update: each device decodes its share of the prompts.
        mesh = self.mesh
        policy = Policy(
            self.graphdef,
            None,
            self.model_config,
            encoder,
            batch_placement=lambda x, axis: shd.place_batch(mesh, x, axis),
            num_shards=shards,
        )
        self.engine = RolloutEngine(policy, cfg, mesh)
        strips = os.path.join(workdir, "filmstrips") if jax.process_index() == 0 else None
        self.online = (
            OnlineRollouts(policy, cfg, self.prompts_per_micro, strips, mesh) if cfg.online.enabled else None
        )
        self.sampler_dtype = jnp.dtype(cfg.sampler_dtype)
        self.ckpt = Checkpointer(workdir, cfg.checkpoint.keep)
        self.meta: dict[str, Any] = {
            "rollout_step": 0,
            "nonfinite_total": 0,
            "nonfinite_consecutive": 0,
            "metrics_lines": 0,
        }
        self.resumed_from = self.ckpt.latest_step()
        if self.resumed_from is not None:
            self.state, meta = self.ckpt.restore(self.state)
            self.meta.update(meta)
            if self.mixer is not None:
                self.mixer.load_state_dict(meta["mixer"])
            logging.info("resumed from %s at step %d", self.ckpt.directory, self.resumed_from)
        self.logger = MetricsLogger(
            workdir,
            keep_lines=self.meta["metrics_lines"] if self.resumed_from is not None else None,
            primary=jax.process_index() == 0,  # one writer of metrics.jsonl and TensorBoard
        )

    def _load_data(self, encoder: PromptEncoder) -> int:
        """The offline pools and their DataMixer (self.mixer); returns the run's total optimizer steps."""
        cfg, d = self.cfg, self.cfg.data
        pools, self.data_counts = load_pools(
            d.dirs,
            encoder,
            max_prompt_length=d.max_prompt_length,
            instruction_mode=d.instruction_mode,
            parquet_scroll_convention=d.parquet_scroll_convention,
            # Several processes: decoded where a prompt is built, each process its own rows (local_rows.py);
            # one process decodes every image once, here.
            lazy_images=jax.process_count() > 1,
        )
        self.mixer = make_mixer(
            pools, d.ratio, total=d.total_samples, stages=d.stages, epochs=d.num_epochs, seed=cfg.seed
        )
        per_rollout = cfg.rollout.prompts_per_rollout
        if len(self.mixer) < per_rollout:
            raise DataError(
                f"config.rollout.prompts_per_rollout={per_rollout} > the {len(self.mixer)} samples "
                f"of the data schedule (config.data)"
            )
        return cfg.total_steps or (len(self.mixer) // per_rollout) * cfg.updates_per_rollout

    # --- one rollout step ----------------------------------------------------------------------------
    def next_samples(self) -> list:
        out = []
        for _ in range(self.cfg.rollout.prompts_per_rollout):
            if self.mixer.position >= len(self.mixer):
                self.mixer.position = 0  # total_steps beyond one schedule: start the schedule again
            out.append(next(self.mixer))
        return out

    def score_all(self, params: Any, ro: RolloutBatch) -> np.ndarray:
        """(B, G, T) log-probs of the rollouts under params, scored in micro-batches."""
        b, g, t = ro.generations.tokens.shape
        out = np.zeros((b, g, t), np.float32)
        for idx in self.micro_indices(np.arange(b)):
            lp = self.updater.score(params, self.put(micro_score_inputs(ro, idx, self.model_config)))
            out[idx] = to_host(lp).reshape(len(idx), g, t)
        return out

    def micro_indices(self, prompts: np.ndarray) -> list[np.ndarray]:
        m = self.prompts_per_micro
        return [prompts[i : i + m] for i in range(0, len(prompts), m)]

    def put(self, tree: Any) -> Any:
        """Batch arrays onto the mesh: leading prompt axis split over all devices (positions: axis 1)."""
        if shd.num_batch_shards(self.mesh) == 1:
            return tree
        return put_batch(tree, self.mesh)

    def rollout_step(self) -> dict[str, float]:
        cfg, r = self.cfg, self.meta["rollout_step"]
        ds = cfg.rollout.dynamic_sampling
        offline = not ds.enabled and self.online is None
        samples = self.next_samples() if offline else None  # the schedule first, as before
        sampler_params = self.weights.full(self.state.params, self.sampler_dtype)
        if self.online is not None:
            ro, dynamic = self.online.run(sampler_params, r, self.state.rng), {}
        elif ds.enabled:
            ro, dynamic = sample_dynamic(
                self.engine, cfg, sampler_params, self.next_samples, self.state.rng, r, int(self.state.step)
            )
        else:
            ro, dynamic = self.engine.run(sampler_params, samples, rollout_seed(self.state.rng, r)), {}
        del sampler_params
        metrics = dict(ro.metrics)
        metrics.update({f"time/{k}": v for k, v in ro.timings.items()})
        live = np.asarray(ro.reward_inputs.valid, bool)
        metrics["perf/rollout_samples"] = float(live.sum())  # responses generated and scored this step
        metrics.update(dynamic)
        if not (np.isfinite(ro.rewards[live]).all() and np.isfinite(ro.advantages[live]).all()):
            step = int(self.state.step)
            logging.warning(
                "step %d (rollout %d): non-finite rewards or advantages; updates skipped", step, r
            )
            self._count_nonfinite(step, skipped=cfg.updates_per_rollout)
            metrics["nonfinite/skipped"] = float(cfg.updates_per_rollout)
            # The skipped updates still count as steps, so schedule, checkpoints and the loop advance.
            self.state = self.state._replace(step=self.state.step + cfg.updates_per_rollout)
            return self._finish_rollout(metrics, ro)
        short = dynamic.get("dynamic/exhausted", 0.0) > 0
        if short and (ds.on_exhausted == "skip" or not dynamic["dynamic/groups_kept"]):
            # Logged by sample_dynamic; the skipped updates count as steps, as non-finite ones do.
            metrics["dynamic/updates_skipped"] = float(cfg.updates_per_rollout)
            self.state = self.state._replace(step=self.state.step + cfg.updates_per_rollout)
            return self._finish_rollout(metrics, ro)

        t0 = time.perf_counter()
        old = (
            ro.generations.logprobs
            if not cfg.recompute_old_logprobs
            else self.score_all(self.state.params, ro)
        )
        ref = self.score_all(self.ref_params, ro) if self.ref_params is not None else None
        metrics["time/logprobs_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        per_update = cfg.train.prompts_per_update if self.online is None else len(ro.samples)  # all rows
        update_metrics: list[dict[str, float]] = []
        if ds.enabled:
            metrics["dynamic/updates_skipped"] = 0.0
        for u in range(cfg.updates_per_rollout):
            prompts = np.arange(u * per_update, (u + 1) * per_update)
            if ds.enabled and not ro.generations.mask[prompts].any():
                # An exhausted batch trained on: its informative groups come first, so a slice of only
                # fillers has nothing to learn from (and an empty step would still apply weight decay).
                metrics["dynamic/updates_skipped"] += 1.0
                self.state = self.state._replace(step=self.state.step + 1)
                continue
            batches = [
                self.put(make_update_batch(ro, idx, old, ref, self.model_config))
                for idx in self.micro_indices(prompts)
            ]
            mask = ro.generations.mask[prompts]  # (P, G, T)
            norms = (
                max(float(mask.sum()), 1.0),
                max(float((mask.sum(-1) > 0).sum()), 1.0),
                float(mask.shape[-1]),
            )
            step = int(self.state.step)
            lr = float(self.schedule(step))
            self.state, m = self.updater.step(self.state, batches, norms)
            m = {k: float(v) for k, v in jax.device_get(m).items()}
            m["learning_rate"] = lr
            if not m.pop("finite"):
                logging.warning(
                    "step %d: non-finite loss or gradient (loss=%s, grad_norm=%s); step skipped",
                    step,
                    m["loss"],
                    m["grad_norm"],
                )
                self._count_nonfinite(step, skipped=1)
            else:
                self.meta["nonfinite_consecutive"] = 0
            update_metrics.append(m)
        metrics["time/update_s"] = time.perf_counter() - t0
        for k in update_metrics[0]:
            vals = [m[k] for m in update_metrics]
            key = {
                "kl_ref": "kl/ref",
                "approx_kl": "kl/old_vs_new",
                "clip_fraction": "loss/clip_fraction",
                "ratio_mean": "loss/ratio_mean",
                "grad_norm": "optim/grad_norm",
                "learning_rate": "optim/learning_rate",
            }.get(k, f"loss/{k}" if "loss" in k else k)
            metrics[key] = float(np.mean(vals))
        # Each of the updates_per_rollout updates trains on its own slice of the prompts: the tokens trained
        # in this rollout step are the response tokens of all of them, once.
        n_tok = float(ro.generations.mask.sum())
        metrics["perf/train_tokens_per_s"] = n_tok / max(metrics["time/update_s"], 1e-9)
        return self._finish_rollout(metrics, ro)

    def _count_nonfinite(self, step: int, skipped: int) -> None:
        self.meta["nonfinite_total"] += skipped
        self.meta["nonfinite_consecutive"] += skipped
        limit = self.cfg.train.max_consecutive_nonfinite
        if self.meta["nonfinite_consecutive"] >= limit:
            raise NonFiniteError(
                f"step {step}: {self.meta['nonfinite_consecutive']} consecutive non-finite steps "
                f"(config.train.max_consecutive_nonfinite={limit}); stopping"
            )

    def _finish_rollout(self, metrics: dict[str, float], ro: RolloutBatch) -> dict[str, float]:
        self.meta["rollout_step"] += 1
        metrics["nonfinite/total"] = float(self.meta["nonfinite_total"])
        metrics["rollout_step"] = float(self.meta["rollout_step"])
        if self.mixer is not None:
            metrics["data/position"] = float(self.mixer.position)
        self._text(ro)
        return metrics

    def _text(self, ro: RolloutBatch) -> None:
        lc = self.cfg.log
        if lc.text_every_steps is None or (self.meta["rollout_step"] - 1) % lc.text_every_steps:
            return
        for b in range(min(lc.num_text_samples, len(ro.samples))):
            s = ro.samples[b]
            lines = [
                f"**{s.source}/{s.episode_id} step {s.step_index}** ({s.task}) — {s.instruction}",
                f"ground truth: `{s.action.to_json()}`",
            ]
            for g, text in enumerate(ro.generations.texts[b]):
                lines.append(
                    f"- R={ro.rewards[b, g]:.3f} A={ro.advantages[b, g]:+.3f} "
                    f"[{ro.parsed[b][g].status.name}] `{text!r}`"
                )
            self.logger.text(int(self.state.step), f"samples/{b}", "\n".join(lines))

    # --- checkpoints and export ------------------------------------------------------------------------
    def save(self) -> None:
        meta = dict(self.meta)
        meta.update(
            mixer=None if self.mixer is None else self.mixer.state_dict(), metrics_lines=self.logger.lines
        )
        self.ckpt.save(int(self.state.step), self.state, meta)

    def export(self) -> str:
        model = self.weights.model(self.state.params, jnp.dtype(self.cfg.dtype))
        out = os.path.join(self.workdir, "export")
        return str(export_hf(model, self.model_config, out, source_dir=self.cfg.model_path))


def put_batch(tree: Any, mesh: Any) -> Any:
    """An UpdateBatch / ScoreInputs on the mesh: prompt-major arrays split, images replicated (sharding.put_global:
    on several hosts each process transfers only its own devices' shards)."""

    def split(x, axis=0):
        return None if x is None else shd.place_batch(mesh, x, axis)

    def rep(x):
        return None if x is None else shd.put_global(x, shd.replicated(mesh))

    def score(s: ScoreInputs) -> ScoreInputs:
        return ScoreInputs(
            split(s.prompt_ids),
            split(s.prompt_mask),
            split(s.positions, 1),
            split(s.start),
            rep(s.pixel_values),
            None if s.vision is None else jax.tree.map(rep, s.vision),
            split(s.tokens),
            split(s.mask),
        )

    if isinstance(tree, ScoreInputs):
        return score(tree)
    return UpdateBatch(score(tree.score), split(tree.old_logp), split(tree.ref_logp), split(tree.advantages))


def micro_score_inputs(ro: RolloutBatch, idx: np.ndarray, model_config: Any) -> ScoreInputs:
    """The scorer inputs of prompts `idx` (sorted) of a rollout batch, with just their images."""
    return local_rows.rollout_score_inputs(ro.generations, idx, model_config)


def make_update_batch(
    ro: RolloutBatch, idx: np.ndarray, old: np.ndarray, ref: np.ndarray | None, model_config: Any
) -> UpdateBatch:
    """The UpdateBatch of prompts `idx` of a rollout batch."""
    g, t = ro.generations.tokens.shape[1:]
    n = len(idx) * g
    return UpdateBatch(
        score=micro_score_inputs(ro, idx, model_config),
        old_logp=np.asarray(old[idx], np.float32).reshape(n, t),
        ref_logp=None if ref is None else np.asarray(ref[idx], np.float32).reshape(n, t),
        advantages=np.asarray(ro.advantages[idx], np.float32).reshape(n),
    )


def train_and_evaluate(
    config: ml_collections.ConfigDict | TrainConfig, workdir: str | os.PathLike
) -> dict[str, Any]:
    """Runs (or resumes) GRPO training in `workdir` and returns the final metrics.

    Args:
      config: a ConfigDict shaped like `train.config.default_config()` (or a validated TrainConfig).
      workdir: run directory (config.json, metrics.jsonl, tensorboard/, checkpoints/, export/).

    Returns:
      The last rollout step's metrics with "step" (optimizer steps done) and "export_dir" when exported.

    Raises:
      ValueError: a bad config field (named); FileNotFoundError: the model directory;
      DataError: the datasets; NonFiniteError: too many consecutive non-finite steps.
    """
    cfg = config if isinstance(config, TrainConfig) else validate(config)
    workdir = os.path.abspath(os.fspath(workdir))
    os.makedirs(workdir, exist_ok=True)
    shd.maybe_initialize_distributed(cfg.mesh.distributed)
    if jax.process_index() == 0:  # one writer per run directory
        write_config(workdir, cfg.to_dict())
    run = _Run(cfg, workdir)
    last: dict[str, Any] = {"step": int(run.state.step)}
    every = cfg.checkpoint.every_steps
    bar = None
    if cfg.log.progress_bar and jax.process_index() == 0:
        from tqdm import tqdm

        bar = tqdm(total=run.total_steps, initial=int(run.state.step), desc="grpo", unit="step")
    # End-to-end throughput of this process: rollout samples of the finished rollout steps over the wall time
    # since the loop began, so compilation, logging and checkpointing are all paid for.
    t_start, samples_done = time.perf_counter(), 0.0
    try:
        while int(run.state.step) < run.total_steps:
            before = int(run.state.step)
            elapsed = time.perf_counter() - t_start
            metrics = run.rollout_step()
            if samples_done:
                metrics["perf/samples_per_s_end_to_end"] = samples_done / elapsed
            samples_done += metrics["perf/rollout_samples"]
            step = int(run.state.step)
            if (run.meta["rollout_step"] - 1) % cfg.log.every_steps == 0 or step >= run.total_steps:
                run.logger.scalars(step, metrics)
            last = {"step": step, **metrics}
            if bar is not None:
                bar.update(step - before)
                bar.set_postfix(
                    reward=f"{metrics.get('reward/total', float('nan')):.3f}",
                    kl=f"{metrics.get('kl/ref', 0.0):.4f}",
                )
            if every is not None and step // every > before // every and step < run.total_steps:
                run.save()
        if run.ckpt.latest_step() != int(run.state.step):
            run.save()
        if samples_done:
            last["perf/samples_per_s_end_to_end"] = samples_done / (time.perf_counter() - t_start)
        run.logger.flush()
        if cfg.checkpoint.export_hf and jax.process_index() == 0:
            last["export_dir"] = run.export()
        # Traces per jitted function (one per shape bucket is the budget; more means a retrace).
        last["trace_counts"] = {
            **{f"update/{k}": v for k, v in run.updater.trace_counts.items()},
            **{f"sampler/{k}": v for k, v in run.engine.policy.sampler.trace_counts.items()},
        }
    finally:
        if bar is not None:
            bar.close()
        with contextlib.suppress(Exception):
            run.logger.close()
        run.ckpt.close()
    return last
