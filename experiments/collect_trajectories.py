r"""Collects visual-target trajectories into a dataset directory (resumable).

python experiments/collect_trajectories.py --config=configs/collect.py:quick --out=/tmp/emb_quick
"""

from __future__ import annotations

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.data.collect import collect

_CONFIG = config_flags.DEFINE_config_file("config", "configs/collect.py", "Collection config file.")
_OUT = flags.DEFINE_string("out", None, "Dataset directory to create or extend.", required=True)
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar and the action table.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    collect(_CONFIG.value, _OUT.value, progress=_PROGRESS.value)


if __name__ == "__main__":
    app.run(main)
