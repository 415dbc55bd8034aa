"""The GRPO run's configuration schema: typed, documented dataclasses, the one source of truth.

`default_config()` is the ConfigDict built from the schema's defaults (configs/*.py start from it, flags
override it); `validate(config)` turns a ConfigDict back into the frozen `TrainConfig`, refusing unknown
keys anywhere (dotted path and the nearest valid name) and bad values (``config.rollout.group_size must
be ≥ 2, got 1``). The reward, advantage and objective blocks are the kernels' own config dataclasses.
Optional settings are None, never sentinel values: `reward.theta_h = None` switches the depth gate off.

Units: a *rollout step* samples `rollout.prompts_per_rollout` prompts × G responses; it is consumed by
`updates_per_rollout = prompts_per_rollout / train.prompts_per_update` optimizer steps (the public code:
512 / 128 = 4; the paper's setting as we read it: 128 / 128 = 1). `step` in logs, checkpoints and the
learning-rate schedule counts optimizer steps. Online (`online.enabled`): a rollout step runs
`online.groups_per_rollout` groups of `online.group_size` episodes and is one optimizer step over all their
turns (`train.micro_batch_size` turns per micro-batch).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import ml_collections

from navimaster_jax import schema
from navimaster_jax.actions.parser import PARSERS
from navimaster_jax.advantages import AdvantageConfig
from navimaster_jax.data.mixing import STAGES
from navimaster_jax.models.lora import LoraConfig, check_unused
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.rewards import TEXT_VARIANTS, RewardConfig
from navimaster_jax.train.online_rewards import OnlineConfig

DTYPES = ("float32", "bfloat16")
TRAINABLE = ("full", "language_only", "frozen_vision_tower", "lora")
SCHEDULES = ("linear", "constant", "cosine")
OLD_LOGPROBS = ("auto", "sampler", "recompute")
DISTRIBUTED = ("auto", "on", "off")
ON_EXHAUSTED = ("train", "skip", "error")


def _choice(name: str, value: Any, options) -> None:
    if value not in options:
        raise ValueError(f"{name} must be one of {sorted(options)}, got {value!r}")


def _at_least(name: str, value: Any, lo: float) -> None:
    """value ≥ lo; None passes (the optional settings, where None means off / all / auto)."""
    if value is not None and value < lo:
        raise ValueError(f"{name} must be ≥ {lo}, got {value!r}")


def _minimums(block: Any, **lows: float) -> None:
    """_at_least for several fields of a block: _minimums(self, keep=1, num_epochs=1)."""
    for name, lo in lows.items():
        _at_least(name, getattr(block, name), lo)


def _finite(
    name: str, value: float, lo: float | None = None, *, strict: bool = False, hi: float | None = None
):
    if not schema.is_finite_number(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if lo is not None and (value <= lo if strict else value < lo):
        raise ValueError(f"{name} must be {'>' if strict else '≥'} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ValueError(f"{name} must be ≤ {hi}, got {value!r}")


def parse_ratio(value: str) -> tuple[float, float]:
    """'GUI:embodied' weights ('5:5') → (5.0, 5.0); ValueError naming data.mix_ratio otherwise."""
    try:
        gui, emb = (float(x) for x in str(value).split(":"))
    except ValueError:
        raise ValueError(f"mix_ratio must be 'GUI:embodied' weights like '5:5', got {value!r}") from None
    if gui < 0 or emb < 0 or gui + emb <= 0 or not math.isfinite(gui + emb):
        raise ValueError(f"mix_ratio must be non-negative weights with a positive sum, got {value!r}")
    return gui, emb


@dataclasses.dataclass(frozen=True, kw_only=True)
class DataConfig:
    """The training data (`config.data`).

    Attributes:
      dataset_dirs: comma-separated dataset roots: data/dataset.py directories, or parquet rows (a .parquet
        file, a directory of them, or PATH@SPLIT: data/loaders/parquet.py); samples are pooled by domain.
      mix_ratio: GUI:embodied weights of the selected set (paper 5:5; ablations 0:10, 1:9, 3:7).
      total_samples: N, size of the selected set (paper 20k); None = as many as the ratio allows.
      num_epochs: passes over the selected set (paper: 3).
      stages: mix | gui_then_embodied | embodied_then_gui (appendix E "Data Usage"; data/mixing.STAGES).
      max_prompt_length: tokens; the oldest history steps are dropped until a prompt fits (appendix E).
      prompt_buckets: padded prompt lengths: a batch pads to the smallest bucket ≥ its longest prompt and
        every jitted function compiles once per bucket; the largest must be ≥ max_prompt_length.
      instruction_mode: samples_from_trajectory's instruction_mode; None = the dataset's default.
      parquet_scroll_convention: how parquet roots' `gt_input_text` names scroll directions: "content"
        (AndroidControl and GUI-R1's AC rows, eval_protocols.md §2.4) or "finger" (GUI-Odyssey's own
        converter, §1.3); dataset directories already store the content direction.
    """

    dataset_dirs: str = ""
    mix_ratio: str = "5:5"
    total_samples: int | None = None
    num_epochs: int = 3
    stages: str = "mix"
    max_prompt_length: int = 7000
    prompt_buckets: tuple[int, ...] = (256, 512, 1024, 2048, 4096, 8192)
    instruction_mode: str | None = None
    parquet_scroll_convention: str = "content"

    def __post_init__(self):
        parse_ratio(self.mix_ratio)
        _choice("parquet_scroll_convention", self.parquet_scroll_convention, ("content", "finger"))
        _minimums(self, total_samples=1, num_epochs=1)
        _choice("stages", self.stages, STAGES)
        _at_least("max_prompt_length", self.max_prompt_length, 1)
        if not self.prompt_buckets or min(self.prompt_buckets) <= 0:
            raise ValueError(
                f"prompt_buckets must be a non-empty list of positive token counts, got {self.prompt_buckets!r}"
            )
        object.__setattr__(self, "prompt_buckets", tuple(sorted(self.prompt_buckets)))
        if max(self.prompt_buckets) < self.max_prompt_length:
            raise ValueError(
                f"prompt_buckets must have a largest bucket ≥ max_prompt_length={self.max_prompt_length}, "
                f"got {self.prompt_buckets!r}"
            )

    @property
    def dirs(self) -> tuple[str, ...]:
        """dataset_dirs as a tuple of paths."""
        return tuple(d.strip() for d in self.dataset_dirs.split(",") if d.strip())

    @property
    def ratio(self) -> tuple[float, float]:
        """mix_ratio as (GUI, embodied) weights."""
        return parse_ratio(self.mix_ratio)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DynamicSamplingConfig:
    """DAPO's dynamic sampling (arXiv 2503.14476 §3.2) (`config.rollout.dynamic_sampling`).

    A group (one prompt's G responses) is informative when the std of its valid rewards R (ddof =
    advantage.std_ddof; exactly 0 when they are all equal) lies in the band min_std < std ≤ max_std; the
    others are dropped. While fewer than rollout.prompts_per_rollout informative groups are collected,
    another round of prompts_per_rollout prompts is drawn from the data schedule and sampled (the same
    shapes, so nothing recompiles), up to max_tries rounds; informative groups beyond the batch are
    discarded. R is the reward kernel's total, before any overlong shaping (DAPO filters on accuracy).

    Attributes:
      enabled: filter the groups and resample; False = every sampled group is trained on (plain GRPO).
      min_std: keep a group when its reward std is > min_std; 0 drops exactly the zero-variance groups.
      max_std: and ≤ max_std, the band's upper edge for continuous rewards; None = no upper edge.
      max_tries: sampling rounds per rollout step at most, the first included (1 = filter, never resample).
      on_exhausted: after max_tries rounds with the batch still short: "train" on the informative groups
        collected (the empty slots hold masked-out groups that add nothing to the loss or its normalisers,
        so the step is the step on the smaller batch; an update left with none is skipped), "skip" the
        rollout step's updates, or "error" stop the run. Each is logged with the step and the counts.
    """

    enabled: bool = False
    min_std: float = 0.0
    max_std: float | None = None
    max_tries: int = 4
    on_exhausted: str = "train"

    def __post_init__(self):
        _finite("min_std", self.min_std, 0.0)
        if self.max_std is not None:
            _finite("max_std", self.max_std, 0.0, strict=True)
            if self.max_std <= self.min_std:
                raise ValueError(f"max_std must be > min_std={self.min_std}, got {self.max_std!r}")
        _at_least("max_tries", self.max_tries, 1)
        _choice("on_exhausted", self.on_exhausted, ON_EXHAUSTED)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RolloutConfig:
    """Sampling the G responses per prompt (`config.rollout`).

    Attributes:
      group_size: G, responses sampled per prompt (paper: 5); ≥ 2.
      prompts_per_rollout: prompts sampled per rollout step (public code: 512).
      temperature: sampling temperature (paper: 1.0).
      top_p: nucleus sampling mass in (0, 1]; 1.0 = off.
      max_new_tokens: max response length in tokens (paper: 1024).
      micro_batch_prompts: prompts per sampler call (bounds the KV cache); None = all at once.
      old_logprobs: π_old log-probs: "sampler" reuses the sampler's, "recompute" scores with the policy
        before the first update, "auto" recomputes when updates_per_rollout > 1 or when the sampler runs
        at another precision than the scorer.
      sampler_dtype: float32 | bfloat16 for the sampler; None = the run's dtype.
      parser: a registered response parser (actions.PARSERS): "answer" (<think>/<answer> JSON).
      dynamic_sampling: DAPO's dynamic sampling (DynamicSamplingConfig); off by default.
    """

    group_size: int = 5
    prompts_per_rollout: int = 128
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 1024
    micro_batch_prompts: int | None = None
    old_logprobs: str = "auto"
    sampler_dtype: str | None = None
    parser: str = "answer"
    dynamic_sampling: DynamicSamplingConfig = schema.block(DynamicSamplingConfig)

    def __post_init__(self):
        _minimums(self, group_size=2, prompts_per_rollout=1)
        _finite("temperature", self.temperature, 0.0, strict=True)
        _finite("top_p", self.top_p, 0.0, strict=True, hi=1.0)
        _at_least("max_new_tokens", self.max_new_tokens, 1)
        if self.micro_batch_prompts is not None and (
            self.micro_batch_prompts < 1 or self.prompts_per_rollout % self.micro_batch_prompts
        ):
            raise ValueError(
                f"micro_batch_prompts must be None or a divisor of prompts_per_rollout="
                f"{self.prompts_per_rollout}, got {self.micro_batch_prompts!r}"
            )
        _choice("old_logprobs", self.old_logprobs, OLD_LOGPROBS)
        if self.sampler_dtype is not None:
            _choice("sampler_dtype", self.sampler_dtype, DTYPES)
        _choice("parser", self.parser, PARSERS)


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimConfig:
    """AdamW, its schedule and the trainable subset (`config.optim`).

    Attributes:
      learning_rate: peak learning rate (paper: 1e-6 decaying to 0).
      schedule: linear (to end_learning_rate over the run) | constant | cosine.
      warmup_steps: linear warm-up from 0 before the schedule.
      end_learning_rate: the schedule's final learning rate.
      weight_decay: AdamW decoupled weight decay.
      b1: Adam β1.
      b2: Adam β2.
      eps: Adam ε.
      max_grad_norm: global-norm gradient clipping; None = off.
      trainable: full | language_only (all of `visual` frozen) | frozen_vision_tower (the merger trains) |
        lora (only the adapters of `lora` train; the base stays frozen, in the compute dtype).
      lora: LoRA's rank, α, dropout and target modules (models/lora.LoraConfig); only with trainable=lora.
    """

    learning_rate: float = 1e-6
    schedule: str = "linear"
    warmup_steps: int = 0
    end_learning_rate: float = 0.0
    weight_decay: float = 0.01
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    max_grad_norm: float | None = 1.0
    trainable: str = "full"
    lora: LoraConfig = schema.block(LoraConfig)

    def __post_init__(self):
        _finite("learning_rate", self.learning_rate, 0.0)
        _choice("schedule", self.schedule, SCHEDULES)
        _at_least("warmup_steps", self.warmup_steps, 0)
        _finite("end_learning_rate", self.end_learning_rate, 0.0)
        _finite("weight_decay", self.weight_decay, 0.0)
        _finite("b1", self.b1, 0.0, hi=1.0)
        _finite("b2", self.b2, 0.0, hi=1.0)
        _finite("eps", self.eps, 0.0, strict=True)
        if self.max_grad_norm is not None:
            _finite("max_grad_norm", self.max_grad_norm, 0.0, strict=True)
        _choice("trainable", self.trainable, TRAINABLE)
        check_unused(self.lora, self.trainable)


@dataclasses.dataclass(frozen=True, kw_only=True)
class UpdateConfig:
    """The optimizer step's batch (`config.train`).

    Attributes:
      prompts_per_update: global batch in prompts per optimizer step (paper: 128); × G sequences.
      micro_batch_size: sequences per micro-batch over all devices: whole prompts (a multiple of G).
      remat: rematerialise decoder layers in the backward pass (activation memory).
      max_consecutive_nonfinite: stop after this many skipped (non-finite) steps in a row.
    """

    prompts_per_update: int = 128
    micro_batch_size: int = 10
    remat: bool = True
    max_consecutive_nonfinite: int = 3

    def __post_init__(self):
        _minimums(self, prompts_per_update=1, micro_batch_size=1, max_consecutive_nonfinite=1)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MeshConfig:
    """The device mesh (`config.mesh`).

    Attributes:
      data: data-parallel axis size; None = all devices left after fsdp.
      fsdp: parameter-sharding axis size.
      distributed: auto (initialise when multi-host environment variables are set) | on | off.
    """

    data: int | None = None
    fsdp: int = 1
    distributed: str = "auto"

    def __post_init__(self):
        _minimums(self, data=1, fsdp=1)
        _choice("distributed", self.distributed, DISTRIBUTED)


@dataclasses.dataclass(frozen=True, kw_only=True)
class CheckpointConfig:
    """Checkpoints and the final export (`config.checkpoint`).

    Attributes:
      every_steps: save every N optimizer steps (at a rollout boundary) and at the end; None = end only.
      keep: the last K checkpoints kept.
      export_hf: write the final policy as an HF directory in workdir/export.
    """

    every_steps: int | None = 50
    keep: int = 3
    export_hf: bool = True

    def __post_init__(self):
        _minimums(self, every_steps=1, keep=1)


@dataclasses.dataclass(frozen=True, kw_only=True)
class LogConfig:
    """Logging (`config.log`).

    Attributes:
      every_steps: scalars to TensorBoard / metrics.jsonl every N rollout steps.
      text_every_steps: sampled prompts and responses as TensorBoard text every N rollout steps; None = never.
      num_text_samples: prompts (each with its G responses) written per text dump.
      progress_bar: a tqdm bar on the console.
    """

    every_steps: int = 1
    text_every_steps: int | None = 10
    num_text_samples: int = 2
    progress_bar: bool = True

    def __post_init__(self):
        _minimums(self, every_steps=1, text_every_steps=1, num_text_samples=0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One GRPO run (experiments/grpo.py), defaults close to the paper (appendix E) where one exists.

    Attributes:
      seed: every randomness (data order, sampling, init) derives from it.
      model_path: HF-format directory of the initial policy (Qwen2.5-VL-7B, or a stand-in).
      dtype: compute dtype of policy, sampler and reference: float32 | bfloat16.
      param_dtype: dtype of the trained (master) params and their Adam moments.
      total_steps: optimizer steps to run; None = one pass over the data schedule (epochs × N / batch).
      data: the training data.
      rollout: sampling the G responses per prompt.
      reward: the reward R = λ1·R_F + λ2·R_T + λ3·R_G (rewards.RewardConfig: θd, θh, λ, variant).
      advantage: rewards → advantages (advantages.AdvantageConfig).
      objective: the clipped GRPO surrogate and the KL term (objective.ObjectiveConfig: ε, β).
      optim: AdamW, its schedule and the trainable subset.
      train: the optimizer step's batch.
      mesh: the device mesh.
      checkpoint: checkpoints and the final export.
      log: logging.
      online: online multi-turn GRPO in the simulators instead of the offline samples (issue #16;
        train.online_rewards.OnlineConfig; off by default): groups of G episodes per task, one optimizer
        step per rollout step over all their turns; needs total_steps, refuses dynamic sampling.
    """

    seed: int = 0
    model_path: str = ""
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    total_steps: int | None = None
    data: DataConfig = schema.block(DataConfig)
    rollout: RolloutConfig = schema.block(RolloutConfig)
    reward: RewardConfig = schema.block(RewardConfig)
    advantage: AdvantageConfig = schema.block(AdvantageConfig)
    objective: ObjectiveConfig = schema.block(ObjectiveConfig, kl_clamp=10.0)
    optim: OptimConfig = schema.block(OptimConfig)
    train: UpdateConfig = schema.block(UpdateConfig)
    mesh: MeshConfig = schema.block(MeshConfig)
    checkpoint: CheckpointConfig = schema.block(CheckpointConfig)
    log: LogConfig = schema.block(LogConfig)
    online: OnlineConfig = schema.block(OnlineConfig)

    def __post_init__(self):
        _at_least("config.seed", self.seed, 0)
        _choice("config.dtype", self.dtype, DTYPES)
        _choice("config.param_dtype", self.param_dtype, DTYPES)
        _at_least("config.total_steps", self.total_steps, 1)
        if self.online.enabled:  # the offline batch layout (prompts × G per update) does not apply
            self._check_online()
            return
        r, t = self.rollout, self.train
        if r.prompts_per_rollout % t.prompts_per_update:
            raise ValueError(
                f"config.rollout.prompts_per_rollout must be a multiple of train.prompts_per_update="
                f"{t.prompts_per_update}, got {r.prompts_per_rollout}"
            )
        seqs = t.prompts_per_update * r.group_size
        if seqs % t.micro_batch_size:
            raise ValueError(
                f"config.train.micro_batch_size must be a divisor of train.prompts_per_update × "
                f"rollout.group_size = {seqs}, got {t.micro_batch_size}"
            )
        if t.micro_batch_size % r.group_size:
            # Micro-batches hold whole prompts, so a prompt's images are encoded with its own responses.
            raise ValueError(
                f"config.train.micro_batch_size must be a multiple of rollout.group_size="
                f"{r.group_size}, got {t.micro_batch_size}"
            )
        if self.mesh.data is not None and (t.micro_batch_size // r.group_size) % self.mesh.data:
            raise ValueError(
                f"config.train.micro_batch_size must be G × a multiple of mesh.data={self.mesh.data} "
                f"(whole prompts per device), got {t.micro_batch_size}"
            )

    def _check_online(self) -> None:
        if self.rollout.dynamic_sampling.enabled:
            raise ValueError(
                "config.rollout.dynamic_sampling.enabled must be False with config.online.enabled: online "
                "groups are trained as sampled (dynamic sampling refills offline prompt groups only)"
            )
        if self.reward.variant in TEXT_VARIANTS:
            raise ValueError(
                f"config.reward.variant={self.reward.variant!r} scores whole response texts (the public "
                "code's offline reward); the online trainer scores parsed turns: use variant='stepped' with "
                "theta_h=None"
            )
        if self.total_steps is None:
            raise ValueError(
                "config.total_steps must be set with config.online.enabled (online training has no data "
                "schedule to make one pass over), got None"
            )
        mb, data = self.train.micro_batch_size, self.mesh.data
        if data is not None and mb % data:
            raise ValueError(
                f"config.train.micro_batch_size must be a multiple of mesh.data={data} with config.online "
                f"(turn rows per device), got {mb}"
            )

    @property
    def updates_per_rollout(self) -> int:
        """Optimizer steps per rollout step (rollout.prompts_per_rollout / train.prompts_per_update; online: 1)."""
        if self.online.enabled:
            return 1
        return self.rollout.prompts_per_rollout // self.train.prompts_per_update

    @property
    def sampler_dtype(self) -> str:
        """The sampler's dtype (rollout.sampler_dtype, else dtype)."""
        return self.rollout.sampler_dtype or self.dtype

    @property
    def needs_reference(self) -> bool:
        """True when the loss uses a KL term (β > 0 and a loss type with one; dapo has none): only then is
        the frozen reference policy loaded."""
        return self.objective.kl_coef > 0

    @property
    def recompute_old_logprobs(self) -> bool:
        """Whether π_old log-probs are recomputed by the scorer (rollout.old_logprobs resolved)."""
        mode = self.rollout.old_logprobs
        if mode != "auto":
            return mode == "recompute"
        return self.updates_per_rollout > 1 or self.sampler_dtype != self.dtype

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (workdir/config.json)."""
        return schema.to_dict(self)


def default_config() -> ml_collections.ConfigDict:
    """The ConfigDict of TrainConfig's defaults; configs/*.py override fields, flags override those."""
    return schema.to_config_dict(TrainConfig())


def validate(config: ml_collections.ConfigDict | Any, cls: type = TrainConfig) -> Any:
    """Checks every key and value and builds the frozen config (TrainConfig, or a schema extending it).

    Raises:
      schema.ConfigError (a ValueError): naming the first bad or unknown dotted field.
    """
    return schema.from_config(cls, config)
