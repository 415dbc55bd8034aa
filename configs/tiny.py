"""Tiny preset: a couple of GRPO steps on the `tiny` stand-in and the toy squares dataset (tests, smoke).

Command (CPU, ≈2 min including compilation, measured 2026-12-16):
  python experiments/make_standin.py --out=/tmp/tiny_model --preset=tiny   # or models.standin.write_standin
  python experiments/collect_trajectories.py --config=configs/collect.py:quick --out=/tmp/quick_data
  python experiments/grpo.py --config=configs/tiny.py --workdir=/tmp/grpo_tiny \
      --config.model_path=/tmp/tiny_model --config.data.dataset_dirs=/tmp/quick_data
Expected: 2 optimizer steps, metrics.jsonl with 2 lines, checkpoints/2, export/ loadable by load_pretrained.
A random stand-in never writes the answer format, so every reward is 0 here: this checks plumbing, not
learning. The tests run the same config on a toy dataset with a stand-in parser that gives rewards that
vary within a group (tests/toy.py), and tests/test_train_learning.py covers learning.
"""

import ml_collections

from navimaster_jax import schema
from navimaster_jax.train.config import TrainConfig, default_config


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """The tiny config. arg: "" or "nokl" (β = 0: no reference model), then typed key=value pairs."""
    preset, pairs = schema.split_arg(arg, ("", "nokl"), "configs/tiny.py")
    c = default_config()
    c.seed = 0
    c.dtype = "float32"
    c.param_dtype = "float32"
    c.total_steps = 2
    c.data.mix_ratio = "1:1"
    c.data.num_epochs = 1
    c.data.max_prompt_length = 1024
    c.data.prompt_buckets = (1024,)  # one padded length: every jitted function compiles once
    c.rollout.group_size = 2
    c.rollout.prompts_per_rollout = 2
    c.rollout.max_new_tokens = 8
    c.train.prompts_per_update = 2
    c.train.micro_batch_size = 2  # one prompt per micro-batch: exercises the exact accumulation
    c.train.remat = False
    c.optim.learning_rate = 1e-3
    c.optim.schedule = "constant"
    c.checkpoint.every_steps = 1
    c.checkpoint.keep = 2
    c.log.text_every_steps = 1
    c.log.progress_bar = False
    if preset == "nokl":
        c.objective.beta = 0.0
    return schema.apply_arg(c, pairs, TrainConfig, where="configs/tiny.py")
