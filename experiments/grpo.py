r"""GRPO training (NaviMaster): a thin absl main around `train.loop.train_and_evaluate`. It runs GRPO only;
the stand-in workflow (configs/standin.py: model → data → SFT → GRPO → held-out eval) is experiments/standin.py.

  python experiments/grpo.py --config=configs/tiny.py --workdir=/tmp/grpo \
      --config.model_path=DIR --config.data.dataset_dirs=DATA
  python experiments/grpo.py --config=configs/navimaster_7b.py --workdir=runs/7b \
      --config.model_path=/path/to/Qwen2.5-VL-7B-Instruct --config.data.dataset_dirs=/data/gui,/data/emb
  python experiments/grpo.py --config=configs/navimaster_7b.py --memory_plan [--num_devices=8]

Overrides: any field, e.g. --config.reward.theta_d=100 --config.rollout.group_size=8.
A bad config field, a missing model directory or dataset ends the run with one line naming it.
"""

import sys

from absl import app, flags, logging
from ml_collections import config_flags

from navimaster_jax.data.dataset import DatasetError
from navimaster_jax.data.pools import DataError
from navimaster_jax.runtime import run_main, setup_jax_process
from navimaster_jax.train.config import validate

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Config file (configs/*.py[:arg]).", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory (created; resumed when it has checkpoints).")
_PLAN = flags.DEFINE_bool("memory_plan", False, "Print the per-device memory plan of the config and exit.")
_DEVICES = flags.DEFINE_integer("num_devices", 8, "Devices assumed by --memory_plan.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()  # no PyTorch import, compiler heap trimmed (navimaster_jax/runtime.py)
    config = _CONFIG.value
    if config is None:
        raise app.UsageError("--config is required")
    try:
        if "pipeline" in config:
            raise ValueError(
                "this config is the stand-in workflow's (it has a `pipeline` block); run it with "
                "experiments/standin.py, or give experiments/grpo.py a trainer config"
            )
        cfg = validate(config)  # every key and value checked before any work
        if _PLAN.value:
            from navimaster_jax.workflows.memory_plan import format_plan, memory_plan

            for fused in (False, True):
                print(f"## {'fused' if fused else 'materialised'} attention, {_DEVICES.value} devices")
                print(format_plan(memory_plan(cfg, _DEVICES.value, fused_attention=fused)))
            return
        if not _WORKDIR.value:
            raise app.UsageError("--workdir is required")
        from navimaster_jax.train.loop import train_and_evaluate

        result = train_and_evaluate(cfg, _WORKDIR.value)
        logging.info("finished at step %s", result.get("step"))
    except (ValueError, FileNotFoundError, DataError, DatasetError) as e:
        # Configuration and input errors: one line, no traceback (they name the field or file).
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    run_main(main)
