r"""Sampling headroom of a model on a prepared workdir's held-out samples (workflows/headroom.py).

  python experiments/headroom.py --config=configs/sweeps.py:tune --workdir=runs/sweeps_tune/_prep/<fp> \
      --samples=400 --k=5 --json=runs/headroom.json

Prints per task family: greedy and sampled grounding success, pass@k, the share of greedy failures with a
sampled hit, and the share of samples whose k rewards are all equal.
"""

from __future__ import annotations

import json

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.runtime import run_main, setup_jax_process

_CONFIG = config_flags.DEFINE_config_file("config", None, "The workdir's stand-in (or sweeps) config.")
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "A prepared workdir (standin/, data/heldout/).", required=True
)
_MODEL = flags.DEFINE_string("model", None, "Model directory (default: the workdir's start model).")
_SAMPLES = flags.DEFINE_integer("samples", None, "A seeded random subset of this many held-out samples.")
_K = flags.DEFINE_integer("k", 5, "Sampled answers per sample (GRPO's G).")
_SEED = flags.DEFINE_integer("seed", 0, "Subset and sampling seed.")
_JSON = flags.DEFINE_string("json", None, "Also write the result here.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()
    from navimaster_jax.workflows.headroom import measure_headroom

    out = measure_headroom(
        _CONFIG.value, _WORKDIR.value, model_path=_MODEL.value, num_samples=_SAMPLES.value, k=_K.value,
        seed=_SEED.value,
    )  # fmt: skip
    for name, row in out["families"].items():
        print(
            f"{name:22s} " + "  ".join(f"{k} {v:.3f}" if k != "n" else f"n {int(v)}" for k, v in row.items())
        )
    if _JSON.value:
        with open(_JSON.value, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    run_main(main)
