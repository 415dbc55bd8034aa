"""The subprocess entry of a parallel sweep run: `python -m navimaster_jax.workflows.sweeps.worker SPEC.json`
(sweeps/parallel.py starts it) runs the RunSpec stored in SPEC.json with `runner.run_one`."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

from navimaster_jax.workflows.sweeps.runner import run_one
from navimaster_jax.workflows.sweeps.runs import RunSpec


def main(argv: Sequence[str]) -> int:
    """Subprocess entry: runs the RunSpec stored in argv[1]."""
    if len(argv) != 2:
        print("usage: python -m navimaster_jax.workflows.sweeps.worker SPEC.json", file=sys.stderr)
        return 2
    from navimaster_jax.runtime import setup_jax_process

    setup_jax_process()  # a JAX-only process (navimaster_jax/runtime.py)
    with open(argv[1]) as f:
        run = RunSpec(**json.load(f))
    run_one(run)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
