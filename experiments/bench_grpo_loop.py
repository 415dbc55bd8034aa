r"""End-to-end throughput of the stand-in GRPO loop: rollout samples per second, everything included.

  python experiments/bench_grpo_loop.py --json=runs/bench/bench_grpo_loop.json
  python experiments/bench_grpo_loop.py --config=configs/standin.py:base,pipeline.base_model=assets/base_standin \
      --steps=40 --workdir=runs/bench_loop

Setting: a stand-in workflow config (default `configs/standin.py:base`, the [science] GRPO regime: compact
prompts, empty thoughts, 4 prompts × G = 5 per step, 32 new tokens; without `pipeline.base_model` it starts
from the random stand-in of that preset). The workflow's preparation (stand-in, simulator data) runs in
--workdir and is reused by later runs there; then the trainer (train/loop.py) runs --steps optimizer steps
in a fresh sub-directory with its logging every step and its checkpoints as configured. Figures:

  samples_per_s_end_to_end   rollout samples of the whole run over its wall time: compilation, rollout,
                             update, logging and checkpointing (the `perf/samples_per_s_end_to_end` that
                             the trainer logs, taken at the end of the run)
  samples_per_s_steady       the same from the start of rollout step --skip (default 5; the early steps
                             compile the sampler's and the update's buckets) to the start of the last one
                             (train/logger.steady_throughput; a bucket first met later still compiles)
  s_per_step_steady          wall seconds per optimizer step over that window
  samples_per_step           rollout samples per optimizer step
  peak_rss_mb                the process's peak resident memory

A reproduction of R runs of S steps each takes about R·S·s_per_step_steady plus compiles and evaluation.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "..", "configs", "standin.py:base"), "Workflow config."
)
_STEPS = flags.DEFINE_integer("steps", 20, "Optimizer steps to run (≥ skip + 2).")
_SKIP = flags.DEFINE_integer("skip", 5, "Rollout steps left out of the steady rate (their compiles).")
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Workflow directory (prepared once, reused); default: a temp dir."
)
_JSON = flags.DEFINE_string("json", None, "Write the flat result object here.")


def main(argv):
    del argv
    if _SKIP.value < 1 or _STEPS.value < _SKIP.value + 2:
        raise app.UsageError(
            "need --skip ≥ 1 and --steps ≥ skip + 2 (rollout steps left out of the steady rate)"
        )
    from navimaster_jax.train.logger import read_metrics, steady_throughput
    from navimaster_jax.train.loop import train_and_evaluate
    from navimaster_jax.workflows.config import train_config
    from navimaster_jax.workflows.standin import load_config, prepare

    c = _CONFIG.value
    c.total_steps = _STEPS.value
    c.log.every_steps = 1
    c.log.progress_bar = True
    cfg = load_config(c)
    workdir = _WORKDIR.value or tempfile.mkdtemp(prefix="bench_grpo_loop_")
    prep = prepare(cfg, workdir)
    run_dir = os.path.join(workdir, f"bench_grpo_{int(time.time())}")
    t0 = time.perf_counter()
    last = train_and_evaluate(train_config(cfg, prep["warm"], prep["paths"].train), run_dir)
    wall = time.perf_counter() - t0
    rows = read_metrics(run_dir)
    rate, per_step = steady_throughput(rows, skip=_SKIP.value)
    out = {
        "steps": _STEPS.value,
        "skip": _SKIP.value,
        "samples_per_step": rows[0]["perf/rollout_samples"] / max(cfg.updates_per_rollout, 1),
        "samples_per_s_end_to_end": last["perf/samples_per_s_end_to_end"],
        "samples_per_s_steady": rate,
        "s_per_step_steady": per_step,
        "wall_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    print(json.dumps(out, indent=2))
    if _JSON.value:
        os.makedirs(os.path.dirname(os.path.abspath(_JSON.value)), exist_ok=True)
        with open(_JSON.value, "w") as f:
            json.dump(out, f, indent=2)
    if _WORKDIR.value is None:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    app.run(main)
