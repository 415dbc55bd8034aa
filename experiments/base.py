r"""Base pretraining (`make base`): a random stand-in → a stand-in with grounding skill (workflows/base.py).

python experiments/base.py --config=configs/base.py --root=runs/base
python experiments/base.py --config=configs/base.py:tiny --root=/tmp/base_tiny
python experiments/base.py --config=configs/base.py --root=runs/base --ship=assets/base_standin   # make base

Prints ROOT/<preset>-<fingerprint> and the held-out grounding success per task family; a rerun with the same
config reuses the built base (every stage resumes).
"""

from __future__ import annotations

import json
import shlex
import sys

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.runtime import run_main, setup_jax_process

_CONFIG = config_flags.DEFINE_config_file("config", "configs/base.py", "Base pretraining config file.")
_ROOT = flags.DEFINE_string("root", "runs/base", "Where bases are built (ROOT/<preset>-<fingerprint>).")
_SHIP = flags.DEFINE_string("ship", None, "Also copy the base (model, fingerprint.json, report.json) here.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()
    from navimaster_jax import schema
    from navimaster_jax.workflows.base import BaseConfig, build_base, ship_base

    report = build_base(schema.from_config(BaseConfig, _CONFIG.value), _ROOT.value)
    print(
        json.dumps({k: report.get(k) for k in ("model", "fingerprint", "train_samples", "heldout_samples")})
    )
    if _SHIP.value:
        command = " ".join(["python", *(shlex.quote(a) for a in sys.argv)])
        print(f"shipped to {ship_base(report, _SHIP.value, command)}")
    if "base" in report:
        print("held-out grounding success: init", report["init"]["grounding_success"])
        print("held-out grounding success: base", report["base"]["grounding_success"])


if __name__ == "__main__":
    run_main(main)
