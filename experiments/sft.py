r"""SFT warm start: stand-in model, simulator datasets and SFT (stages 1-3 of workflows/standin.py).

python experiments/sft.py --config=configs/standin.py --workdir=runs/standin
python experiments/sft.py --config=configs/standin.py:quick --workdir=/tmp/standin_quick

Writes WORKDIR/standin, WORKDIR/data/{train,heldout} and WORKDIR/sft (metrics.jsonl, model/ in HF format);
each stage is skipped when its output exists. `experiments/standin.py` with the same config and workdir then
continues from the warm start.
"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.runtime import run_main, setup_jax_process

_CONFIG = config_flags.DEFINE_config_file("config", "configs/standin.py", "Pipeline config file.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory.", required=True)


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()  # no PyTorch import, compiler heap trimmed (navimaster_jax/runtime.py)
    from navimaster_jax.workflows.standin import prepare

    try:
        out = prepare(_CONFIG.value, _WORKDIR.value)
    except ValueError as e:
        sys.exit(f"error: {e}")
    print(f"warm start: {out['warm']}")


if __name__ == "__main__":
    run_main(main)
