"""What a sweep runs per variant: a plain GRPO run, or the stand-in workflow. Chosen ONCE per config.

A workflow validates its config (its own schema), says what its shared preparation depends on, prepares
it (once per fingerprint, shared by every variant and sweep under a root), turns a variant's config into
the trainer's TrainConfig, and optionally evaluates the export on its held-out samples. The sweep runner
(sweeps/runner.py) only calls these methods, so a new kind of run is a new class here, not a branch there.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any

import ml_collections

from navimaster_jax import schema
from navimaster_jax.train.config import TrainConfig, validate

Log = Callable[[str], None]


class GrpoWorkflow:
    """A plain trainer config (configs/tiny.py, configs/navimaster_7b.py): nothing to prepare, no held-out set."""

    name = "grpo"
    has_heldout = False

    def validate(self, config: Any) -> TrainConfig:
        return validate(config)

    def prep_key(self, cfg: TrainConfig) -> Mapping[str, Any] | None:
        """What the shared preparation depends on (None: nothing to prepare)."""
        return None

    def prepare(self, cfg: TrainConfig, prep_dir: str, log: Log) -> dict[str, str] | None:
        return None

    def train_config(self, cfg: TrainConfig, prep: Mapping[str, str] | None) -> TrainConfig:
        return cfg

    def heldout(
        self, cfg: TrainConfig, base: TrainConfig, prep: Mapping[str, str], export: str, cache: str, log: Log
    ) -> dict[str, float]:
        raise NotImplementedError("a plain GRPO config has no held-out evaluation")


class StandinWorkflow:
    """The stand-in pipeline (configs/standin.py): model, data and SFT shared per data setting, then GRPO."""

    name = "standin"
    has_heldout = True
    _heldout_samples: tuple[Any, list] = (None, [])  # (key, samples) of the last held-out set loaded
    # Fields the shared preparation (model, data, SFT) depends on; a variant that overrides one of them gets
    # its own preparation directory...
    PREP_FIELDS = (
        "pipeline",
        "sft",
        "data.max_prompt_length",
        "data.prompt_buckets",
        "data.instruction_mode",
    )
    # ...and, when the SFT warm start follows the data schedule (config.sft.follow_mix_ratio), these too.
    SELECTION_FIELDS = ("data.mix_ratio", "data.total_samples")

    def validate(self, config: Any):
        from navimaster_jax.workflows.standin import load_config

        return load_config(config)

    def prep_key(self, cfg) -> Mapping[str, Any]:
        flat = schema.to_dict(cfg)
        picked: dict[str, Any] = {"seed": cfg.prep_seed}  # the seed the preparation actually uses
        for field in self.PREP_FIELDS + (self.SELECTION_FIELDS if cfg.sft.follow_mix_ratio else ()):
            node: Any = flat
            for part in field.split("."):
                node = node.get(part) if isinstance(node, Mapping) else None
            if field == "pipeline" and isinstance(node, Mapping):
                node = {k: v for k, v in node.items() if k != "eval"}  # evaluation size: not preparation
            picked[field] = node
        return picked

    def prepare(self, cfg, prep_dir: str, log: Log) -> dict[str, str]:
        from navimaster_jax.workflows.standin import prepare

        out = prepare(cfg, prep_dir, log)
        paths = out["paths"]
        return {
            "standin": out["standin"],
            "warm": out["warm"],
            "train": paths.train,
            "heldout": paths.heldout,
            "dir": prep_dir,
        }

    def train_config(self, cfg, prep: Mapping[str, str] | None) -> TrainConfig:
        from navimaster_jax.workflows.config import train_config

        if not prep:
            raise ValueError("the stand-in workflow's run needs its preparation (prepare first)")
        return train_config(cfg, prep["warm"], prep["train"])

    def heldout(
        self, cfg, base, prep: Mapping[str, str], export: str, cache: str, log: Log
    ) -> dict[str, float]:
        """The export's held-out metrics, scored with the BASE config's reward (sweeps/runner.HELDOUT_PROTOCOL)."""
        from navimaster_jax.workflows.standin import HeldoutEvaluator, heldout_subset, load_samples

        key = (
            prep["standin"],
            prep["heldout"],
            cfg.pipeline.eval.num_samples,
            cfg.prep_seed,
            repr(sorted(self.prep_key(cfg).items())),  # every field the samples are built from
        )
        if self._heldout_samples[0] != key:  # the start model and the export answer the same samples
            samples = load_samples(cfg, prep["standin"], prep["heldout"])
            self._heldout_samples = (key, heldout_subset(samples, key[2], key[3]))
        return HeldoutEvaluator(cfg, self._heldout_samples[1], base.reward, log)(export, cache)


GRPO, STANDIN = GrpoWorkflow(), StandinWorkflow()


def workflow_for(config: ml_collections.ConfigDict | Mapping[str, Any]) -> GrpoWorkflow | StandinWorkflow:
    """The workflow of a config: the stand-in one when it has a `pipeline` block, else plain GRPO."""
    return STANDIN if "pipeline" in config else GRPO


def prep_dir_for(root: str, fingerprint: str) -> str:
    """ROOT/_prep/<fingerprint>: one shared preparation per data setting under a sweep root."""
    return os.path.join(root, "_prep", fingerprint)
