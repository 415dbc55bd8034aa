r"""The CPU stand-in workflow (`make run`): stand-in model → simulator data → SFT → GRPO → held-out before/after.

  python experiments/standin.py --config=configs/standin.py --workdir=runs/standin
  python experiments/standin.py --config=configs/standin.py:quick --workdir=/tmp/standin_quick
  python experiments/standin.py --config=configs/standin.py:quick,reward=sparse --workdir=/tmp/sparse_quick

A thin absl main around `workflows.standin.run_standin`: every stage is skipped when its output exists, so a
rerun resumes; WORKDIR/results.json holds the before/after metrics. A bad config field, a missing dataset
or model directory ends the run with one line naming it.
"""

import sys

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.data.dataset import DatasetError
from navimaster_jax.data.pools import DataError
from navimaster_jax.runtime import run_main, setup_jax_process

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/standin.py", "Workflow config file (configs/standin.py[:arg]).", lock_config=True
)
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Run directory (created; resumed when it has outputs).", required=True
)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()  # no PyTorch import, compiler heap trimmed (navimaster_jax/runtime.py)
    from navimaster_jax.workflows.standin import load_config, run_standin

    try:
        cfg = load_config(_CONFIG.value)  # every key and value checked before any work
        run_standin(cfg, _WORKDIR.value)
    except (ValueError, FileNotFoundError, DataError, DatasetError) as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    run_main(main)
