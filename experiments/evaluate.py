r"""Evaluate a policy or a reference agent on the configured suites.

python experiments/evaluate.py --config=configs/eval_standin.py --policy=runs/standin/export --out=runs/eval
python experiments/evaluate.py --config=configs/eval_standin.py:quick --policy=oracle --out=/tmp/eval_oracle
python experiments/evaluate.py --config=configs/eval_standin.py --policy=random --out=/tmp/r \
    --predictions=runs/eval/predictions   # rescore saved id-keyed predictions where present

--policy: "random", "centre", "oracle", an HF-format model directory, or a run directory holding export/.
Writes OUT/results.json, OUT/results.md, OUT/case_study.html and OUT/predictions/<suite>.jsonl.
The whole config is validated (eval/config.EvalConfig) before the agent is built; a bad config field, a
missing policy directory or dataset ends the run with one line naming it.
"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

from navimaster_jax.eval.agents import make_agent
from navimaster_jax.eval.config import validate
from navimaster_jax.eval.runner import evaluate
from navimaster_jax.runtime import run_main, setup_jax_process

_CONFIG = config_flags.DEFINE_config_file("config", "configs/eval_standin.py", "Eval config file.")
_POLICY = flags.DEFINE_string(
    "policy", None, "random | centre | oracle | model or run directory.", required=True
)
_OUT = flags.DEFINE_string("out", None, "Output directory.", required=True)
_PREDICTIONS = flags.DEFINE_string("predictions", None, "Directory of <suite>.jsonl predictions to rescore.")
_PROGRESS = flags.DEFINE_bool("progress", True, "Show progress bars.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()  # no PyTorch import, compiler heap trimmed (navimaster_jax/runtime.py)
    try:
        cfg = validate(_CONFIG.value)  # every key and value checked before any work
        p = cfg.policy
        agent = make_agent(
            _POLICY.value,
            seed=cfg.seed,
            dtype=p.dtype,
            policy_kwargs={
                "batch_size": p.batch_size,
                "max_new_tokens": p.max_new_tokens,
                "greedy": p.greedy,
                "temperature": p.temperature,
                "top_p": p.top_p,
            },
        )
        evaluate(cfg, agent, _OUT.value, predictions_dir=_PREDICTIONS.value, progress=_PROGRESS.value)
    except (ValueError, FileNotFoundError) as e:
        # Configuration and input errors: one line, no traceback (they name the field, file or directory).
        sys.exit(f"error: {e}")
    print(f"wrote {_OUT.value}/results.json and results.md")


if __name__ == "__main__":
    run_main(main)
