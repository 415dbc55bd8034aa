"""SFT warm start: teacher-forced cross-entropy on the trajectories' (thought, action) targets.

The target of sample i is ``<think>{t_i}</think><answer>{a_i.to_answer()}</answer>`` followed by the
first eos id (``<|im_end|>``), with a_i's coordinates mapped into the model-input frame (pixels of the
image after smart_resize, the frame the model answers in). The loss is the token mean of −log π over the
response tokens only. On real Qwen2.5-VL the paper trains GRPO directly (R1-Zero) and SFT is off; a
random stand-in first needs the answer format and coarse grounding, which this gives it in minutes.

Sequence layout, shared with the GRPO scorer (:func:`teacher_forced_batch`):
``[left pads][prompt (bucket L)][response (T, right-padded)]``. M-RoPE positions come from
``get_rope_index`` over the valid tokens, so response token s sits at ``n_valid + s + rope_delta`` exactly
as the sampler places it. Logits are taken only at the T positions that predict the response (the hidden
state at slot L − 1 + s predicts token s), in chunks of the response axis, so no (B, L + T, V) array is
built. The SFT result is an HF directory (``export_hf``) that the GRPO loop loads like any other model.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from navimaster_jax.actions import Action
from navimaster_jax.data import prompts
from navimaster_jax.data.samples import Sample
from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.positions import get_rope_index
from navimaster_jax.models.processor import CoordinateMap
from navimaster_jax.models.scoring import chunked_logprobs
from navimaster_jax.models.tokenizer import EncodedPrompt, PromptEncoder, choose_bucket
from navimaster_jax.models.vision_index import VisionInputs, vision_inputs

LOGIT_CHUNK = 64  # response positions per lm-head chunk


# ---- targets -------------------------------------------------------------------------------------------


def model_frame_action(action: Action, cmap: CoordinateMap) -> Action:
    """The action with its points mapped original → model-input frame and rounded to integer pixels."""

    def conv(p):
        if p is None:
            return None
        x, y = cmap.to_model(p)
        return (float(round(x)), float(round(y)))

    # A scroll's direction is implied by its points; keep it explicit only when there are no points.
    direction = action.direction if action.point is None else None
    kw = dict(type=action.type, point=conv(action.point), end_point=conv(action.end_point), text=action.text)
    return Action(**kw) if direction is None else Action(**kw, direction=direction)


def target_text(sample: Sample, cmap: CoordinateMap) -> str:
    """``<think>thought</think><answer>[json]</answer>`` in the model-input frame (eos not included)."""
    answer = model_frame_action(sample.action, cmap).to_answer()
    return f"<think>{sample.thought.strip()}</think><answer>{answer}</answer>"


class SFTExample(NamedTuple):
    """One encoded (prompt, target) pair."""

    prompt: EncodedPrompt
    target: np.ndarray  # (T_i,) int32, eos last
    key: tuple[str, str, int]


def sample_messages(sample: Sample, encoder: PromptEncoder) -> tuple[list[dict[str, Any]], CoordinateMap]:
    """Chat messages of a sample with its history in the model-input frame, and the coordinate map."""
    h, w = sample.image.shape[:2]
    mh, mw = encoder.image_processor.model_size(h, w)
    cmap = CoordinateMap((h, w), (mh, mw))
    return prompts.build_messages(sample, scale=cmap.scale_xy, with_image=True), cmap


def encode_examples(encoder: PromptEncoder, samples: Sequence[Sample], max_target_length: int) -> list[SFTExample]:
    """Prompt + target ids of every sample.

    Args:
      encoder: the model's PromptEncoder.
      samples: samples with thoughts (an empty thought gives ``<think></think>``).
      max_target_length: T; a longer target (eos included) raises, naming the sample.

    Returns:
      One SFTExample per sample, in order.
    """
    eos = encoder.eos_token_ids[0]
    out = []
    for s in samples:
        messages, cmap = sample_messages(s, encoder)
        ids = encoder.tokenizer(target_text(s, cmap), add_special_tokens=False)["input_ids"]
        target = np.asarray([*ids, eos], np.int32)
        if len(target) > max_target_length:
            raise ValueError(f"sample {s.key}: target has {len(target)} tokens > max_target_length "
                             f"{max_target_length} (raise config.sft.max_target_length)")
        out.append(SFTExample(encoder.encode(messages), target, s.key))
    return out


# ---- teacher-forced batches and log-probs --------------------------------------------------------------


class TeacherForcedBatch(NamedTuple):
    """[prompt ; response] rows for one teacher-forced forward. Prompt bucket L, response length T."""

    input_ids: np.ndarray  # (B, L + T) int32
    attention_mask: np.ndarray  # (B, L + T) int32
    positions: np.ndarray  # (3, B, L + T) int32
    pixel_values: np.ndarray | None  # (P, patch_dim) float32
    vision: VisionInputs | None
    responses: np.ndarray  # (B, T) int32, pad after the end
    response_mask: np.ndarray  # (B, T) int32


def teacher_forced_batch(encoder: PromptEncoder, config: ModelConfig, prompts_: Sequence[EncodedPrompt],
                         responses: Sequence[np.ndarray], *, prompt_length: int | None = None,
                         response_length: int) -> TeacherForcedBatch:
    """Left-padded prompts followed by right-padded responses, with M-RoPE positions and vision indices.

    Args:
      encoder: PromptEncoder (pad id, buckets).
      config: the model config (image token id, merge size).
      prompts_: B encoded prompts (repeat a prompt G times for G responses).
      responses: B response id arrays (each at most response_length long).
      prompt_length: L; default the bucket of the longest prompt.
      response_length: T.

    Returns:
      TeacherForcedBatch.
    """
    if len(prompts_) != len(responses):
        raise ValueError(f"{len(prompts_)} prompts but {len(responses)} responses")
    pb = encoder.batch(list(prompts_), prompt_length)
    b = pb.input_ids.shape[0]
    resp = np.full((b, response_length), encoder.pad_token_id, np.int32)
    rmask = np.zeros((b, response_length), np.int32)
    for i, r in enumerate(responses):
        r = np.asarray(r, np.int32).reshape(-1)
        if len(r) > response_length:
            raise ValueError(f"response {i} has {len(r)} tokens > response_length {response_length}")
        resp[i, :len(r)], rmask[i, :len(r)] = r, 1
    ids = np.concatenate([pb.input_ids, resp], 1)
    mask = np.concatenate([pb.attention_mask, rmask], 1)
    grid = np.asarray(pb.grid_thw, np.int64).reshape(-1, 3)
    pos, _ = get_rope_index(ids, image_token_id=config.image_token_id, video_token_id=config.video_token_id,
                            image_grid_thw=grid, attention_mask=mask, spatial_merge_size=config.vision.merge_size)
    has_img = len(grid) > 0
    return TeacherForcedBatch(ids, mask, pos.astype(np.int32), pb.pixel_values.astype(np.float32) if has_img else None,
                              vision_inputs(grid, config.vision) if has_img else None, resp, rmask)


def response_logprobs(model: nnx.Module, batch: TeacherForcedBatch | tuple, *,
                      prompt_gradient: bool = True) -> jax.Array:
    """log π(response token s | prompt, tokens < s), (B, T) float32, 0 where the response mask is 0.

    Differentiable. The lm head runs on chunks of LOGIT_CHUNK response positions under jax.checkpoint,
    so neither the forward nor the backward pass holds more than one (B, chunk, V) logits block.

    With ``prompt_gradient=False`` the prompt (vision tower included) runs once as a KV-cache prefill under
    stop_gradient and only the response slots are differentiated: the same values, ≈2.5× cheaper on
    ~900-token prompts with ~60-token responses, but no gradient reaches the prompt's representations.
    """
    ids, mask, pos, pv, vision, resp, rmask = batch
    t = resp.shape[1]
    n = ids.shape[1] - t  # prompt bucket L
    emb = None if pv is None else model.visual(pv, vision)
    if prompt_gradient:
        h, _ = model.hidden_states(ids, pos, mask, emb)
        h = h[:, n - 1:n - 1 + t]  # (B, T, D): slot L-1+s predicts response token s
    else:
        # Slots [0, L-1) are prefilled; the second pass starts at the last prompt token so that slot
        # L-1 (which predicts response token 0) is differentiated too.
        cache = model.init_cache(ids.shape[0], ids.shape[1])
        _, cache = model.hidden_states(ids[:, :n - 1], pos[:, :, :n - 1], mask, emb, cache, 0)
        cache = jax.lax.stop_gradient(cache)
        h, _ = model.hidden_states(ids[:, n - 1:], pos[:, :, n - 1:], mask, None, cache, n - 1)
        h = h[:, :t]  # (B, T, D)
    return chunked_logprobs(h, model.lm_head_weight(), resp, LOGIT_CHUNK) * rmask


# ---- training ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class SFTConfig:
    """The ``config.sft`` block.

    Attributes:
      steps: optimizer steps (each one batch).
      batch_size: sequences per step.
      learning_rate: peak AdamW learning rate (linear warmup, then cosine to 10 %).
      warmup_steps: warmup length.
      weight_decay: AdamW weight decay.
      max_grad_norm: global-norm clip.
      max_target_length: T, response slots (the longest target, eos included, must fit).
      seed: batch order.
      log_every: steps between metric lines.
      prompt_gradient: differentiate through the prompt (and the vision tower); False trains only the
        response slots over a stop-gradient prompt cache (response_logprobs), ≈2.5× cheaper on CPU.
    """

    steps: int = 200
    batch_size: int = 8
    learning_rate: float = 1e-3
    warmup_steps: int = 10
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    max_target_length: int = 128
    seed: int = 0
    log_every: int = 10
    prompt_gradient: bool = True

    def __post_init__(self):
        for name in ("steps", "batch_size", "max_target_length", "log_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"config.sft.{name} must be an int >= 1, got {v!r}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"config.sft.learning_rate must be > 0, got {self.learning_rate!r}")
        if self.warmup_steps < 0 or self.weight_decay < 0 or self.max_grad_norm <= 0:
            raise ValueError("config.sft.warmup_steps and weight_decay must be >= 0, max_grad_norm > 0; got "
                             f"{self.warmup_steps}, {self.weight_decay}, {self.max_grad_norm}")

    @classmethod
    def from_config(cls, block: Any) -> SFTConfig:
        """From a ConfigDict / mapping; unknown keys fail naming config.sft.<key>."""
        d = dict(block.to_dict() if hasattr(block, "to_dict") else block)
        d.pop("enabled", None)
        d.pop("follow_mix_ratio", None)  # which samples SFT sees is the pipeline's choice (train/pipeline.py)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"config.sft: unknown key(s) {unknown}; allowed {sorted(names | {'enabled', 'follow_mix_ratio'})}")
        return cls(**d)


def make_optimizer(cfg: SFTConfig) -> optax.GradientTransformation:
    """Clip → AdamW with warmup + cosine decay (to 10 % of the peak)."""
    sched = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, max(cfg.warmup_steps, 1),
                                               max(cfg.steps, cfg.warmup_steps + 1), cfg.learning_rate * 0.1)
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                       optax.adamw(sched, weight_decay=cfg.weight_decay))


def sft_loss(model: nnx.Module, batch: TeacherForcedBatch | tuple, *,
             prompt_gradient: bool = True) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Token-mean cross-entropy over response tokens, and its metrics (loss, mean target log-prob)."""
    logp = response_logprobs(model, batch, prompt_gradient=prompt_gradient)  # (B, T)
    m = batch[6].astype(jnp.float32)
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
        self.tx = make_optimizer(cfg)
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
        return optax.apply_updates(params, updates), opt_state, metrics

    def _eval_impl(self, params, rest, batch):
        return self._loss(params, rest, batch)[1]

    def step(self, batch: TeacherForcedBatch) -> dict[str, float]:
        """One update; raises FloatingPointError naming the step on a non-finite loss."""
        params, opt_state, metrics = self._step(self.params, self.opt_state, self.rest, tuple(batch))
        metrics = {k: float(v) for k, v in metrics.items()}
        if not math.isfinite(metrics["loss"]) or not math.isfinite(metrics["grad_norm"]):
            raise FloatingPointError(f"SFT step {self.step_count}: non-finite loss/grad {metrics}")
        self.params, self.opt_state = params, opt_state
        self.step_count += 1
        return metrics

    def evaluate(self, batch: TeacherForcedBatch) -> dict[str, float]:
        """Loss metrics without an update."""
        return {k: float(v) for k, v in self._eval(self.params, self.rest, tuple(batch)).items()}

    def model(self) -> nnx.Module:
        """The model with the current params."""
        return nnx.merge(self.graphdef, self.params, self.rest)


def batch_groups(examples: Sequence[SFTExample], encoder: PromptEncoder) -> dict[tuple, list[int]]:
    """Example indices grouped by (prompt bucket, image grids): each group has ONE compiled shape."""
    groups: dict[tuple, list[int]] = {}
    for i, ex in enumerate(examples):
        key = (choose_bucket(len(ex.prompt.input_ids), encoder.buckets), ex.prompt.grid_thw.tobytes())
        groups.setdefault(key, []).append(i)
    return groups


def batch_schedule(groups: dict[tuple, list[int]], batch_size: int, steps: int, seed: int) -> list[list[int]]:
    """``steps`` batches of ``batch_size`` indices, each from one group, groups drawn by their size."""
    rng = np.random.default_rng(seed)
    keys = sorted(groups, key=repr)
    weights = np.array([len(groups[k]) for k in keys], np.float64)
    orders = {k: list(rng.permutation(groups[k])) for k in keys}
    out = []
    for _ in range(steps):
        k = keys[int(rng.choice(len(keys), p=weights / weights.sum()))]
        if len(orders[k]) < batch_size:  # reshuffle the group (an epoch of this group ended)
            orders[k] += list(rng.permutation(groups[k]))
            while len(orders[k]) < batch_size:
                orders[k] += list(groups[k])
        out.append([int(i) for i in orders[k][:batch_size]])
        del orders[k][:batch_size]
    return out


def make_batch(encoder: PromptEncoder, config: ModelConfig, examples: Sequence[SFTExample], idx: Sequence[int],
               max_target_length: int) -> TeacherForcedBatch:
    """The teacher-forced batch of examples[idx] (one group, so one shape)."""
    chosen = [examples[i] for i in idx]
    return teacher_forced_batch(encoder, config, [e.prompt for e in chosen], [e.target for e in chosen],
                                response_length=max_target_length)


def train_sft(model: nnx.Module, config: ModelConfig, encoder: PromptEncoder, samples: Sequence[Sample],
              cfg: SFTConfig, *, out_dir: str | os.PathLike | None = None, source_dir: str | None = None,
              log: Callable[[str], None] = print) -> tuple[nnx.Module, list[dict[str, float]]]:
    """Runs SFT and (optionally) exports the result as an HF directory.

    Args:
      model: the starting QwenVL (not modified).
      config: its ModelConfig.
      encoder: its PromptEncoder.
      samples: training samples with thoughts.
      cfg: SFTConfig.
      out_dir: when given, metrics.jsonl is appended there during training and the final model is
        exported to ``out_dir/model`` (config.json written last, so a complete export marks success).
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
    history: list[dict[str, float]] = []
    metrics_file = None
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        metrics_file = open(os.path.join(out_dir, "metrics.jsonl"), "w")
    t0 = time.time()
    try:
        for step, idx in enumerate(schedule):
            m = trainer.step(make_batch(encoder, config, examples, idx, cfg.max_target_length))
            m.update(step=step, seconds=time.time() - t0)
            history.append(m)
            if metrics_file is not None:
                metrics_file.write(json.dumps(m) + "\n")
                metrics_file.flush()
            if step % cfg.log_every == 0 or step == cfg.steps - 1:
                log(f"sft step {step:4d}/{cfg.steps}  loss {m['loss']:.4f}  grad_norm {m['grad_norm']:.3f}  "
                    f"{m['seconds']:.0f}s")
    finally:
        if metrics_file is not None:
            metrics_file.close()
    trained = trainer.model()
    if out_dir is not None:
        export(trained, config, os.path.join(out_dir, "model"), source_dir)
    return trained, history


def export(model: nnx.Module, config: ModelConfig, out: str, source_dir: str | None) -> str:
    """export_hf into a temporary directory, then rename: a half-written export is never taken as done."""
    import shutil

    from navimaster_jax.models.loading import export_hf

    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    export_hf(model, config, tmp, source_dir=source_dir)
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    return out
