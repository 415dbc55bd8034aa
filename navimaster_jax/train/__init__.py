"""The GRPO training system (DESIGN.md layer `train/`).

Public surface:

* ``default_config()`` / ``validate(config) -> TrainConfig`` (config.py): the ConfigDict tree and its
  validated, frozen dataclass form (errors name the dotted field).
* ``train_and_evaluate(config, workdir) -> dict`` (loop.py): rollout → reward → advantages → update, with
  resume, checkpoints, logging and HF export.
* Building blocks for other drivers and benchmarks: ``TrainState`` / ``make_optimizer`` /
  ``trainable_mask`` (state.py), ``Updater`` / ``UpdateBatch`` (update.py), ``RolloutEngine`` /
  ``RolloutBatch`` (rollout.py), ``OnlineConfig`` / ``OnlineRolloutEngine`` / ``OnlineRollouts`` (online
  multi-turn GRPO: online_rewards.py, online.py, online_loop.py), ``PolicyWeights`` / ``split_policy``
  (lora_state.py: what the state trains and what stays frozen, LoRA), ``make_mesh`` / ``state_shardings`` (sharding.py), ``Checkpointer``
  (checkpoint.py), ``MetricsLogger`` (logger.py). The scorer is ``models.scoring``, the pools
  ``data.pools``, SFT ``navimaster_jax.sft``, the stand-in workflow and sweeps ``navimaster_jax.workflows``.

Imports are lazy so `import navimaster_jax.train` stays cheap for the config files.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "default_config": "config", "validate": "config", "TrainConfig": "config",
    "train_and_evaluate": "loop", "NonFiniteError": "loop", "DynamicSamplingExhausted": "loop",
    "TrainState": "state", "make_optimizer": "state", "trainable_mask": "state", "create_state": "state",
    "Updater": "update", "UpdateBatch": "update", "PolicyWeights": "lora_state", "split_policy": "lora_state",
    "RolloutEngine": "rollout", "RolloutBatch": "rollout",
    "OnlineConfig": "online_rewards", "OnlineRolloutEngine": "online", "OnlineRollouts": "online_loop",
    "make_mesh": "sharding", "state_shardings": "sharding",
    "Checkpointer": "checkpoint", "MetricsLogger": "logger", "read_metrics": "logger",
}  # fmt: skip
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"navimaster_jax.train.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'navimaster_jax.train' has no attribute {name!r}")
