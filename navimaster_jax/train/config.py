"""The GRPO run's configuration: an ml_collections ConfigDict for files and flags, validated into frozen
keyword-only dataclasses before anything is loaded.

`default_config()` is the full tree with every field documented (the paper's symbols named);
`configs/*.py` start from it and override. `validate(config)` turns it into a `TrainConfig` or raises a
`ValueError` naming the dotted field, e.g. ``config.rollout.group_size must be ≥ 2, got 1``. The reward,
advantage and objective blocks are validated by their own kernels' dataclasses (RewardConfig,
AdvantageConfig, ObjectiveConfig), and their messages are re-raised with the dotted config path.

Units: a *rollout step* samples `rollout.prompts_per_rollout` prompts × G responses; it is consumed by
`updates_per_rollout = prompts_per_rollout / train.prompts_per_update` optimizer steps (the public code:
512 / 128 = 4; the paper's setting as we read it: 128 / 128 = 1). `step` in logs, checkpoints and the
learning-rate schedule counts optimizer steps.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from typing import Any

import ml_collections

from navimaster_jax.advantages import AdvantageConfig
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.rewards import RewardConfig

DTYPES = ("float32", "bfloat16")
TRAINABLE = ("full", "language_only", "frozen_vision_tower")
SCHEDULES = ("linear", "constant", "cosine")
OLD_LOGPROBS = ("auto", "sampler", "recompute")
STAGES = ("mix", "gui_then_embodied", "embodied_then_gui")
PARSERS = ("answer", "toy_hash")


def default_config() -> ml_collections.ConfigDict:
    """The whole config tree with defaults close to the paper (appendix E) where one exists.

    Returns:
      A mutable ConfigDict; configs/*.py override fields, flags override those.
    """
    c = ml_collections.ConfigDict()
    c.seed = 0  # every randomness (data order, sampling, init) derives from it
    c.model_path = ""  # HF-format directory of the initial policy (Qwen2.5-VL-7B, or a stand-in)
    c.dtype = "bfloat16"  # compute dtype of policy, sampler and reference: float32 | bfloat16
    c.param_dtype = "float32"  # dtype of the trained (master) params and their Adam moments
    c.total_steps = 0  # optimizer steps to run; 0 = one pass over the data schedule (epochs × N / batch)

    c.data = d = ml_collections.ConfigDict()
    d.dataset_dirs = ""  # comma-separated dataset roots (data/dataset.py format); samples pooled by domain
    d.mix_ratio = "5:5"  # GUI:embodied weights of the selected set (paper 5:5; ablations 0:10, 1:9, 3:7)
    d.total_samples = 0  # N, size of the selected set (paper 20k); 0 = as many as the ratio allows
    d.num_epochs = 3  # passes over the selected set (paper: 3)
    d.stages = "mix"  # mix | gui_then_embodied | embodied_then_gui (appendix E "Data Usage")
    d.max_prompt_length = 7000  # tokens; oldest history steps are dropped until the prompt fits
    d.with_image = True  # put the current observation o_i in the prompt
    # Padded prompt lengths: a batch is padded to the smallest bucket ≥ its longest prompt, and every
    # jitted function compiles once per bucket. The largest must be ≥ max_prompt_length.
    d.prompt_buckets = (256, 512, 1024, 2048, 4096, 8192)
    d.instruction_mode = ""  # samples_from_trajectory's instruction_mode; "" = the dataset's default

    c.rollout = r = ml_collections.ConfigDict()
    r.group_size = 5  # G, responses sampled per prompt (paper: 5)
    r.prompts_per_rollout = 128  # prompts sampled per rollout step (public code: 512)
    r.temperature = 1.0  # sampling temperature (paper: 1.0)
    r.top_p = 1.0  # nucleus sampling; 1.0 = off
    r.max_new_tokens = 1024  # max response length in tokens (paper: 1024)
    r.micro_batch_prompts = 0  # prompts per sampler call; 0 = all prompts_per_rollout at once
    # Old-policy log-probs: "sampler" reuses the sampler's, "recompute" scores with the policy before the
    # first update; "auto" recomputes when updates_per_rollout > 1 (later updates are off-policy anyway,
    # but π_old must be one fixed policy) or when the sampler runs at another precision than the scorer.
    r.old_logprobs = "auto"
    r.sampler_dtype = ""  # "" = same as config.dtype
    r.parser = "answer"  # answer (<think>/<answer> JSON, the real one) | toy_hash (plumbing runs only, train/toy.py)

    c.reward = w = ml_collections.ConfigDict()
    w.variant = "dense"  # dense (paper eq. 7) | sparse | stepped (public code) | relative (appendix H)
    w.theta_d = 200.0  # θd, pixels of the original frame (≥1280×720 images)
    w.theta_h = 1.0  # θh, metres of depth disparity; a negative value switches the depth gate off
    w.lambdas = (0.1, 1.0, 1.0)  # (λ1 format, λ2 type, λ3 grounding)
    w.sparse_radius = 20.0  # θ̂d of the sparse ablation, pixels
    w.relative_threshold = 140.0  # threshold of the relative variant on 0–1000 coordinates

    c.advantage = a = ml_collections.ConfigDict()
    a.mode = "group"  # group (GRPO, eq. 2) | task (task-specific normalisation over GUI / embodied)
    a.eps = 1e-6  # ε added to the group std
    a.std_ddof = 1  # 1 = Bessel (torch.std, public code); 0 = population std

    c.objective = o = ml_collections.ConfigDict()
    o.clip_eps_low = 0.2  # ε (lower clip 1 − ε)
    o.clip_eps_high = 0.2  # ε_high (upper clip 1 + ε_high)
    o.beta = 0.01  # β, KL-to-reference weight (paper 0.01); 0 = no reference model is even loaded
    o.kl_estimator = "k3"  # k1 | k2 | k3 (verl low_var_kl)
    o.kl_clamp = 10.0  # clamp of ref − logp before the estimator (verl: ±10); ≤ 0 = no clamp
    o.aggregation = "token-mean"  # token-mean (public code) | seq-mean-token-mean | seq-mean-token-sum-norm

    c.optim = p = ml_collections.ConfigDict()
    p.learning_rate = 1e-6  # peak lr (paper: 1e-6 decaying to 0)
    p.schedule = "linear"  # linear (to end_lr over total_steps) | constant | cosine
    p.warmup_steps = 0  # linear warm-up from 0 before the schedule
    p.end_learning_rate = 0.0  # the schedule's final lr
    p.weight_decay = 0.01  # AdamW decoupled weight decay
    p.b1 = 0.9  # Adam β1
    p.b2 = 0.999  # Adam β2
    p.eps = 1e-8  # Adam ε
    p.max_grad_norm = 1.0  # global-norm gradient clipping; ≤ 0 = off
    p.trainable = "full"  # full | language_only (all of `visual` frozen) | frozen_vision_tower (merger trains)

    c.train = t = ml_collections.ConfigDict()
    t.prompts_per_update = 128  # global batch in prompts per optimizer step (paper: 128); × G sequences
    t.micro_batch_size = 10  # sequences per micro-batch over all devices, whole prompts (a multiple of G)
    t.remat = True  # rematerialise decoder layers in the backward pass (activation memory)
    t.max_consecutive_nonfinite = 3  # stop after this many skipped (non-finite) steps in a row

    c.mesh = m = ml_collections.ConfigDict()
    m.data = -1  # data-parallel axis size; -1 = all devices left after fsdp
    m.fsdp = 1  # parameter-sharding axis size
    m.distributed = "auto"  # auto (initialise when multi-host env vars are set) | on | off

    c.checkpoint = k = ml_collections.ConfigDict()
    k.every_steps = 50  # save every N optimizer steps (at a rollout boundary) and at the end; 0 = end only
    k.keep = 3  # last K checkpoints kept
    k.export_hf = True  # write the final policy as an HF directory in workdir/export

    c.log = g = ml_collections.ConfigDict()
    g.every_steps = 1  # scalars to TensorBoard / metrics.jsonl every N rollout steps
    g.text_every_steps = 10  # sampled prompts and responses as TensorBoard text every N rollout steps
    g.num_text_samples = 2  # prompts (each with its G responses) written per text dump
    g.progress_bar = True  # tqdm bar on the console

    c.sft = s = ml_collections.ConfigDict()
    s.enabled = False  # SFT warm-up before GRPO (train/sft.py); the paper trains R1-Zero style: off
    return c


# ---------------------------------------------------------------------------------------------------
# Validated blocks.


@dataclasses.dataclass(frozen=True, kw_only=True)
class DataConfig:
    """Validated `config.data` (see default_config for each field's meaning)."""

    dataset_dirs: tuple[str, ...]
    mix_ratio: tuple[float, float]  # (GUI, embodied) weights
    total_samples: int | None
    num_epochs: int
    stages: str
    max_prompt_length: int
    with_image: bool
    instruction_mode: str | None
    prompt_buckets: tuple[int, ...]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RolloutConfig:
    """Validated `config.rollout`; `group_size` is G."""

    group_size: int
    prompts_per_rollout: int
    temperature: float
    top_p: float
    max_new_tokens: int
    micro_batch_prompts: int
    old_logprobs: str
    sampler_dtype: str
    parser: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimConfig:
    """Validated `config.optim`."""

    learning_rate: float
    schedule: str
    warmup_steps: int
    end_learning_rate: float
    weight_decay: float
    b1: float
    b2: float
    eps: float
    max_grad_norm: float | None
    trainable: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class UpdateConfig:
    """Validated `config.train`, with the derived `updates_per_rollout`."""

    prompts_per_update: int
    micro_batch_size: int
    remat: bool
    max_consecutive_nonfinite: int
    updates_per_rollout: int


@dataclasses.dataclass(frozen=True, kw_only=True)
class MeshConfig:
    """Validated `config.mesh`; `data = -1` is resolved against the device count at mesh creation."""

    data: int
    fsdp: int
    distributed: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class CheckpointConfig:
    """Validated `config.checkpoint`."""

    every_steps: int
    keep: int
    export_hf: bool


@dataclasses.dataclass(frozen=True, kw_only=True)
class LogConfig:
    """Validated `config.log`."""

    every_steps: int
    text_every_steps: int
    num_text_samples: int
    progress_bar: bool


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """The validated run: every block typed and checked; `raw` keeps the ConfigDict as a plain dict."""

    seed: int
    model_path: str
    dtype: str
    param_dtype: str
    total_steps: int
    data: DataConfig
    rollout: RolloutConfig
    reward: RewardConfig
    advantage: AdvantageConfig
    objective: ObjectiveConfig
    optim: OptimConfig
    train: UpdateConfig
    mesh: MeshConfig
    checkpoint: CheckpointConfig
    log: LogConfig
    sft: Mapping[str, Any]
    raw: Mapping[str, Any]

    @property
    def needs_reference(self) -> bool:
        """True when β > 0: only then is the frozen reference policy loaded."""
        return self.objective.beta > 0

    @property
    def recompute_old_logprobs(self) -> bool:
        """Whether π_old log-probs are recomputed by the scorer (rollout.old_logprobs resolved)."""
        mode = self.rollout.old_logprobs
        if mode != "auto":
            return mode == "recompute"
        return self.train.updates_per_rollout > 1 or self.rollout.sampler_dtype != self.dtype


# ---------------------------------------------------------------------------------------------------
# Field checks: each names the dotted field.


def _fail(field: str, rule: str, value: Any) -> ValueError:
    return ValueError(f"config.{field} must be {rule}, got {value!r}")


def _int(cfg: Any, field: str, *, lo: int | None = None) -> int:
    value = _get(cfg, field)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _fail(field, "an integer" + ("" if lo is None else f" ≥ {lo}"), value)
    if lo is not None and value < lo:
        raise _fail(field, f"≥ {lo}", value)
    return int(value)


def _float(cfg: Any, field: str, *, lo: float | None = None, strict: bool = False, hi: float | None = None) -> float:
    value = _get(cfg, field)
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise _fail(field, "a finite number", value)
    if lo is not None and (value <= lo if strict else value < lo):
        raise _fail(field, f"{'>' if strict else '≥'} {lo}", value)
    if hi is not None and value > hi:
        raise _fail(field, f"≤ {hi}", value)
    return float(value)


def _choice(cfg: Any, field: str, options: tuple[str, ...]) -> str:
    value = _get(cfg, field)
    if value not in options:
        raise _fail(field, f"one of {list(options)}", value)
    return str(value)


def _bool(cfg: Any, field: str) -> bool:
    value = _get(cfg, field)
    if not isinstance(value, bool):
        raise _fail(field, "True or False", value)
    return value


def _get(cfg: Any, field: str) -> Any:
    node = cfg
    for part in field.split("."):
        try:
            node = node[part]
        except (KeyError, TypeError, AttributeError):
            raise ValueError(f"config.{field} is missing") from None
    return node


def _block(cls: type, field: str, **kwargs: Any) -> Any:
    """Builds a kernel's own config dataclass, re-raising its error with the dotted config path."""
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ValueError(f"config.{field}: {e}") from None


def _ratio(value: Any) -> tuple[float, float]:
    parts = str(value).split(":")
    try:
        gui, emb = (float(x) for x in parts)
    except ValueError:
        raise _fail("data.mix_ratio", "'GUI:embodied' weights like '5:5'", value) from None
    if gui < 0 or emb < 0 or gui + emb <= 0 or not math.isfinite(gui + emb):
        raise _fail("data.mix_ratio", "non-negative weights with a positive sum", value)
    return gui, emb


def _buckets(value: Any) -> tuple[int, ...]:
    if isinstance(value, str):
        value = [v for v in value.split(",") if v.strip()]
    try:
        out = tuple(sorted(int(v) for v in value))
    except (TypeError, ValueError):
        raise _fail("data.prompt_buckets", "a list of positive token counts", value) from None
    if not out or out[0] <= 0:
        raise _fail("data.prompt_buckets", "a non-empty list of positive token counts", value)
    return out


def _dirs(value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v for v in value.split(",") if v]
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) and v for v in value):
        raise _fail("data.dataset_dirs", "a list of directory paths (or a comma-separated string)", value)
    return tuple(value)


def validate(config: ml_collections.ConfigDict | Mapping[str, Any]) -> TrainConfig:
    """Checks every field and builds the typed run configuration.

    Args:
      config: a ConfigDict shaped like `default_config()` (or its `to_dict()`).

    Returns:
      The frozen TrainConfig.

    Raises:
      ValueError: naming the first bad dotted field and the rule it breaks.
    """
    cfg = config.to_dict() if isinstance(config, ml_collections.ConfigDict) else dict(config)
    dtype = _choice(cfg, "dtype", DTYPES)

    data = DataConfig(
        dataset_dirs=_dirs(_get(cfg, "data.dataset_dirs")),
        mix_ratio=_ratio(_get(cfg, "data.mix_ratio")),
        total_samples=_int(cfg, "data.total_samples", lo=0) or None,
        num_epochs=_int(cfg, "data.num_epochs", lo=1),
        stages=_choice(cfg, "data.stages", STAGES),
        max_prompt_length=_int(cfg, "data.max_prompt_length", lo=1),
        with_image=_bool(cfg, "data.with_image"),
        instruction_mode=str(_get(cfg, "data.instruction_mode") or "") or None,
        prompt_buckets=_buckets(_get(cfg, "data.prompt_buckets")),
    )
    if max(data.prompt_buckets) < data.max_prompt_length:
        raise _fail("data.prompt_buckets", f"a largest bucket ≥ data.max_prompt_length={data.max_prompt_length}",
                    data.prompt_buckets)
    sampler_dtype = _get(cfg, "rollout.sampler_dtype") or dtype
    if sampler_dtype not in DTYPES:
        raise _fail("rollout.sampler_dtype", f"'' or one of {list(DTYPES)}", sampler_dtype)
    rollout = RolloutConfig(
        group_size=_int(cfg, "rollout.group_size", lo=2),
        prompts_per_rollout=_int(cfg, "rollout.prompts_per_rollout", lo=1),
        temperature=_float(cfg, "rollout.temperature", lo=0.0, strict=True),
        top_p=_float(cfg, "rollout.top_p", lo=0.0, strict=True, hi=1.0),
        max_new_tokens=_int(cfg, "rollout.max_new_tokens", lo=1),
        micro_batch_prompts=_int(cfg, "rollout.micro_batch_prompts", lo=0),
        old_logprobs=_choice(cfg, "rollout.old_logprobs", OLD_LOGPROBS),
        sampler_dtype=sampler_dtype,
        parser=_choice(cfg, "rollout.parser", PARSERS),
    )
    if rollout.micro_batch_prompts and rollout.prompts_per_rollout % rollout.micro_batch_prompts:
        raise _fail(
            "rollout.micro_batch_prompts",
            f"0 or a divisor of rollout.prompts_per_rollout={rollout.prompts_per_rollout}",
            rollout.micro_batch_prompts,
        )

    theta_h = _float(cfg, "reward.theta_h")
    reward = _block(
        RewardConfig,
        "reward",
        variant=_get(cfg, "reward.variant"),
        theta_d=_get(cfg, "reward.theta_d"),
        theta_h=None if theta_h < 0 else theta_h,
        lambdas=tuple(_get(cfg, "reward.lambdas")),
        sparse_radius=_get(cfg, "reward.sparse_radius"),
        relative_threshold=_get(cfg, "reward.relative_threshold"),
    )
    advantage = _block(
        AdvantageConfig,
        "advantage",
        mode=_get(cfg, "advantage.mode"),
        eps=_get(cfg, "advantage.eps"),
        std_ddof=_get(cfg, "advantage.std_ddof"),
    )
    kl_clamp = _float(cfg, "objective.kl_clamp")
    objective = _block(
        ObjectiveConfig,
        "objective",
        clip_eps_low=_get(cfg, "objective.clip_eps_low"),
        clip_eps_high=_get(cfg, "objective.clip_eps_high"),
        beta=_get(cfg, "objective.beta"),
        kl_estimator=_get(cfg, "objective.kl_estimator"),
        kl_clamp=kl_clamp if kl_clamp > 0 else None,
        aggregation=_get(cfg, "objective.aggregation"),
    )
    grad_norm = _float(cfg, "optim.max_grad_norm")
    optim = OptimConfig(
        learning_rate=_float(cfg, "optim.learning_rate", lo=0.0),
        schedule=_choice(cfg, "optim.schedule", SCHEDULES),
        warmup_steps=_int(cfg, "optim.warmup_steps", lo=0),
        end_learning_rate=_float(cfg, "optim.end_learning_rate", lo=0.0),
        weight_decay=_float(cfg, "optim.weight_decay", lo=0.0),
        b1=_float(cfg, "optim.b1", lo=0.0, hi=1.0),
        b2=_float(cfg, "optim.b2", lo=0.0, hi=1.0),
        eps=_float(cfg, "optim.eps", lo=0.0, strict=True),
        max_grad_norm=grad_norm if grad_norm > 0 else None,
        trainable=_choice(cfg, "optim.trainable", TRAINABLE),
    )

    per_update = _int(cfg, "train.prompts_per_update", lo=1)
    micro = _int(cfg, "train.micro_batch_size", lo=1)
    if rollout.prompts_per_rollout % per_update:
        raise _fail(
            "rollout.prompts_per_rollout",
            f"a multiple of train.prompts_per_update={per_update}",
            rollout.prompts_per_rollout,
        )
    seqs = per_update * rollout.group_size
    if seqs % micro:
        raise _fail(
            "train.micro_batch_size",
            f"a divisor of train.prompts_per_update × rollout.group_size = {seqs}",
            micro,
        )
    if micro % rollout.group_size:
        # Micro-batches hold whole prompts, so a prompt's images are encoded with its own responses.
        raise _fail("train.micro_batch_size", f"a multiple of rollout.group_size={rollout.group_size}", micro)
    train = UpdateConfig(
        prompts_per_update=per_update,
        micro_batch_size=micro,
        remat=_bool(cfg, "train.remat"),
        max_consecutive_nonfinite=_int(cfg, "train.max_consecutive_nonfinite", lo=1),
        updates_per_rollout=rollout.prompts_per_rollout // per_update,
    )

    mesh_data = _int(cfg, "mesh.data")
    if mesh_data == 0 or mesh_data < -1:
        raise _fail("mesh.data", "-1 (all devices) or ≥ 1", mesh_data)
    mesh = MeshConfig(
        data=mesh_data,
        fsdp=_int(cfg, "mesh.fsdp", lo=1),
        distributed=_choice(cfg, "mesh.distributed", ("auto", "on", "off")),
    )
    if mesh.data > 0 and (micro // rollout.group_size) % mesh.data:
        raise _fail(
            "train.micro_batch_size",
            f"G × a multiple of mesh.data={mesh.data} (whole prompts per device)",
            micro,
        )

    checkpoint = CheckpointConfig(
        every_steps=_int(cfg, "checkpoint.every_steps", lo=0),
        keep=_int(cfg, "checkpoint.keep", lo=1),
        export_hf=_bool(cfg, "checkpoint.export_hf"),
    )
    log = LogConfig(
        every_steps=_int(cfg, "log.every_steps", lo=1),
        text_every_steps=_int(cfg, "log.text_every_steps", lo=0),
        num_text_samples=_int(cfg, "log.num_text_samples", lo=0),
        progress_bar=_bool(cfg, "log.progress_bar"),
    )
    sft = dict(_get(cfg, "sft"))
    _bool(cfg, "sft.enabled")
    model_path = _get(cfg, "model_path")
    if not isinstance(model_path, str):
        raise _fail("model_path", "a directory path string", model_path)
    return TrainConfig(
        seed=_int(cfg, "seed", lo=0),
        model_path=model_path,
        dtype=dtype,
        param_dtype=_choice(cfg, "param_dtype", DTYPES),
        total_steps=_int(cfg, "total_steps", lo=0),
        data=data,
        rollout=rollout,
        reward=reward,
        advantage=advantage,
        objective=objective,
        optim=optim,
        train=train,
        mesh=mesh,
        checkpoint=checkpoint,
        log=log,
        sft=sft,
        raw=cfg,
    )
