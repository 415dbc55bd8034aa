"""Supervised fine-tuning: the warm start (and base pretraining) on the same scorer as GRPO.

* ``SFTConfig`` (config.py): the ``config.sft`` block.
* ``target_text`` / ``encode_examples`` / ``make_batch`` (data.py): targets in the model frame and batches.
* ``SFTTrainer`` / ``train_sft`` (trainer.py): the jitted AdamW step and the loop with export.
"""

from navimaster_jax.sft.config import SFTConfig
from navimaster_jax.sft.data import (
    SFTExample,
    batch_groups,
    batch_schedule,
    encode_examples,
    make_batch,
    target_text,
)
from navimaster_jax.sft.trainer import SFTTrainer, optim_config, sft_loss, train_sft

__all__ = [
    "SFTConfig",
    "SFTExample",
    "SFTTrainer",
    "batch_groups",
    "batch_schedule",
    "encode_examples",
    "make_batch",
    "optim_config",
    "sft_loss",
    "target_text",
    "train_sft",
]
