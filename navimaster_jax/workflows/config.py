"""The stand-in workflow's config schema: the GRPO run (train/config.py) plus the `sft` and `pipeline` blocks.

`StandinConfig` extends `TrainConfig` (so every trainer field keeps its dotted name) with the SFT warm
start and the pipeline's own settings: which stand-in to write, which simulator data to collect for the
train and held-out splits, and the held-out evaluation. `train_config(cfg, model, data)` is the GRPO run
it hands to the trainer.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from navimaster_jax import schema
from navimaster_jax.data import collect
from navimaster_jax.data.collect_config import EmbodiedConfig, GuiSimSourceConfig
from navimaster_jax.models.standin import PRESETS
from navimaster_jax.models.tokenizer import KNOWN_PROMPT_STYLES
from navimaster_jax.sft.config import SFTConfig
from navimaster_jax.train.config import TrainConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class StandinSFTConfig(SFTConfig):
    """The workflow's SFT block: SFTConfig's fields plus whether, and on which samples, it runs.

    Attributes:
      enabled: run the SFT warm start before GRPO (the paper trains R1-Zero style: off).
      follow_mix_ratio: train on the samples GRPO's data schedule selects (data.mix_ratio), so a data-ratio
        ablation changes the data of both stages; False = every train sample.
    """

    enabled: bool = False
    follow_mix_ratio: bool = False

    def sft(self) -> SFTConfig:
        """The library's SFTConfig (without the workflow's switches)."""
        names = [f.name for f in dataclasses.fields(SFTConfig)]
        return SFTConfig(**{n: getattr(self, n) for n in names})


@dataclasses.dataclass(frozen=True, kw_only=True)
class HeldoutEvalConfig:
    """The held-out evaluation of the workflow (`config.pipeline.eval`).

    Attributes:
      num_samples: held-out samples evaluated (a fixed random subset, domains in proportion); None = all.
      batch_size: prompts per sampler call.
      max_new_tokens: response budget of the evaluation answers.
      random_init: also evaluate the random stand-in (the "init" column).
      sampled_per_sample: also answer each sample this many times at the rollout temperature
        ("sampled/…" metrics: the distribution GRPO optimises, next to the greedy answers the paper reports).
    """

    num_samples: int | None = None
    batch_size: int = 8
    max_new_tokens: int = 48
    random_init: bool = False
    sampled_per_sample: int = 0

    def __post_init__(self):
        if self.num_samples is not None and self.num_samples < 1:
            raise ValueError(f"num_samples must be None (all) or ≥ 1, got {self.num_samples!r}")
        for name in ("batch_size", "max_new_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)!r}")
        if self.sampled_per_sample < 0:
            raise ValueError(f"sampled_per_sample must be ≥ 0, got {self.sampled_per_sample!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """What the stand-in workflow writes and collects (`config.pipeline`).

    Attributes:
      preset: the models/standin.py preset written into WORKDIR/standin (standin | tiny).
      standin_seed: weight seed of the stand-in.
      prompt_style: the prompt style written into the random stand-in ("paper" | "compact", data/prompts.py).
      base_model: a base-pretrained model directory (workflows/base.py, `make base`) copied into
        WORKDIR/standin instead of a random stand-in (preset, standin_seed and prompt_style then unused:
        the base carries its own); None starts from random weights.
      gui: the gui_sim source (data/collect_config.GuiSimSourceConfig: scale, resolutions, kinds).
      embodied: the embodied sources (data/collect_config.EmbodiedConfig: camera, scene, nav, episode,
        visual_target, episodes_per_scene, max_attempts).
      train_sources: episodes per collection source in the train split.
      heldout_sources: episodes per source in the held-out split.
      heldout_seed_offset: held-out seed = prep seed + offset: other GUI worlds, other scenes.
      thought_words: template thoughts cut to their first N words (0: empty thoughts); None keeps them whole.
      prep_seed: seed of data collection, the held-out subset and the SFT selection; None = config.seed (a
        fixed prep seed lets sweep seeds vary GRPO only).
      eval: the held-out evaluation.
    """

    preset: str = "standin"
    standin_seed: int = 0
    prompt_style: str = "paper"
    base_model: str | None = None
    gui: GuiSimSourceConfig = schema.block(GuiSimSourceConfig)
    embodied: EmbodiedConfig = schema.block(EmbodiedConfig)
    train_sources: dict[str, int] = dataclasses.field(default_factory=dict)
    heldout_sources: dict[str, int] = dataclasses.field(default_factory=dict)
    heldout_seed_offset: int = 1000
    thought_words: int | None = None
    prep_seed: int | None = None
    eval: HeldoutEvalConfig = schema.block(HeldoutEvalConfig)

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.prompt_style not in KNOWN_PROMPT_STYLES:
            raise ValueError(f"prompt_style must be one of {KNOWN_PROMPT_STYLES}, got {self.prompt_style!r}")
        if self.thought_words is not None and self.thought_words < 0:
            raise ValueError(f"thought_words must be None (whole) or ≥ 0, got {self.thought_words!r}")
        if self.prep_seed is not None and self.prep_seed < 0:
            raise ValueError(f"prep_seed must be None or ≥ 0, got {self.prep_seed!r}")
        for name in ("train_sources", "heldout_sources"):
            for source, n in getattr(self, name).items():
                if source not in collect.SOURCES:
                    raise schema.unknown_key_error(
                        f"config.pipeline.{name}.{source}", source, list(collect.SOURCES)
                    )
                if n < 0:
                    raise ValueError(f"{name}.{source} must be ≥ 0 episodes, got {n!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class StandinConfig(TrainConfig):
    """The stand-in main job: every TrainConfig field (model_path and data.dataset_dirs are set by the
    workflow), the SFT warm start and the pipeline.

    Attributes:
      sft: the SFT warm start.
      pipeline: stand-in, data collection and held-out evaluation.
    """

    sft: StandinSFTConfig = schema.block(StandinSFTConfig)
    pipeline: PipelineConfig = schema.block(PipelineConfig)

    @property
    def prep_seed(self) -> int:
        """pipeline.prep_seed, or config.seed when it is None."""
        return self.seed if self.pipeline.prep_seed is None else self.pipeline.prep_seed


def default_config() -> ml_collections.ConfigDict:
    """The ConfigDict of StandinConfig's defaults (configs/standin.py starts from it)."""
    return schema.to_config_dict(StandinConfig())


def train_config(
    cfg: StandinConfig, model_path: str, dataset_dir: str, *, seed: int | None = None
) -> TrainConfig:
    """The GRPO run the workflow hands to the trainer: the shared fields, with model and data set."""
    base = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(TrainConfig)}
    base.update(model_path=model_path, data=dataclasses.replace(cfg.data, dataset_dirs=dataset_dir))
    if seed is not None:
        base["seed"] = seed
    return TrainConfig(**base)
