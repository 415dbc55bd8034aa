r"""Collects trajectories (embodied and GUI simulators, GUI datasets) into a dataset directory (resumable).

python experiments/collect_trajectories.py --config=configs/collect.py:quick --out=/tmp/emb_quick

The whole config is validated (data/collect_config.CollectConfig) before any episode is drawn; a bad config
field or a missing dataset ends the run with one line naming it.
"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.data.collect import collect
from navimaster_jax.data.collect_config import validate
from navimaster_jax.runtime import run_main

_CONFIG = config_flags.DEFINE_config_file("config", "configs/collect.py", "Collection config file.")
_OUT = flags.DEFINE_string("out", None, "Dataset directory to create or extend.", required=True)
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar and the action table.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    try:
        collect(validate(_CONFIG.value), _OUT.value, progress=_PROGRESS.value)  # validated before any work
    except (ValueError, FileNotFoundError) as e:
        # Configuration and input errors: one line, no traceback (they name the field or file).
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    run_main(main)
