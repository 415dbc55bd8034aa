"""The GRPO training loop: `train_and_evaluate(config, workdir)` (skeleton until the loop lands)."""

from __future__ import annotations

import os
from typing import Any

import ml_collections

from navimaster_jax.train.config import validate


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict[str, Any]:
    """Runs (or resumes) GRPO training in `workdir` and returns the final metrics.

    Args:
      config: a ConfigDict shaped like `train.config.default_config()`.
      workdir: run directory (config.json, metrics.jsonl, events, checkpoints, export).

    Returns:
      The last logged metrics, with "step".
    """
    validate(config)
    raise NotImplementedError("train_and_evaluate: the GRPO loop is being written (T1)")
