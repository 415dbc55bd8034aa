"""The SFT block's schema (`config.sft`): the supervised warm start on the trajectories' (thought, action)."""

from __future__ import annotations

import dataclasses

from navimaster_jax.schema import is_finite_number


@dataclasses.dataclass(frozen=True, kw_only=True)
class SFTConfig:
    """Supervised fine-tuning on `<think>t</think><answer>a</answer>` targets.

    Attributes:
      steps: optimizer steps (each one batch).
      batch_size: sequences per step.
      learning_rate: peak AdamW learning rate (linear warm-up, then cosine to 10 % of it).
      warmup_steps: warm-up length in steps.
      weight_decay: AdamW decoupled weight decay.
      max_grad_norm: global-norm gradient clipping.
      max_target_length: T, response slots; the longest target (eos included) must fit.
      seed: batch order.
      log_every: steps between printed progress lines.
      prompt_gradient: differentiate through the prompt and the vision tower; False trains the response
        slots over a stop-gradient prompt prefill (models/scoring.py), ≈2.5× cheaper on CPU.
      checkpoint_every: with an output directory, save (params, optimizer state) every this many steps
        (the last one kept) and resume an interrupted run from it, bit for bit; None saves nothing.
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
    checkpoint_every: int | None = None

    def __post_init__(self):
        for name in ("steps", "batch_size", "max_target_length", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)!r}")
        if not (is_finite_number(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate!r}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be None (off) or ≥ 1, got {self.checkpoint_every!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be ≥ 0, got {self.warmup_steps!r}")
        if not (is_finite_number(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be ≥ 0, got {self.weight_decay!r}")
        if not (is_finite_number(self.max_grad_norm) and self.max_grad_norm > 0):
            raise ValueError(f"max_grad_norm must be > 0, got {self.max_grad_norm!r}")
