r"""Run an ablation sweep: one GRPO run per variant × seed, then the evaluator on each export.

  python experiments/sweep.py --config=configs/sweeps.py --sweep=theta_d --root=runs/sweeps --seeds=3
  python experiments/sweep.py --config=configs/sweeps.py:quick --sweep=reward_mode --root=/tmp/sw --jobs=2
  python experiments/sweep.py --config=configs/sweeps.py:tiny --sweep=smoke --root=/tmp/sw \
      --set=model_path=/tmp/tiny_model --set=data.dataset_dirs=/tmp/quick_data
  python experiments/sweep.py --config=configs/sweeps.py --list          # the sweeps and their variants
  python experiments/sweep.py --config=configs/sweeps.py:base --sweep=reward_zoo --root=runs/sweeps_base \
      --seeds=4 --variants=dense,hit                                     # some of a family's variants

Runs land in ROOT/<sweep>/<variant>/seed_<k>/ (navimaster_jax/workflows/sweeps/runner.py); a rerun skips finished
runs and resumes interrupted ones from their checkpoints. Then: python experiments/sweep_report.py --root=ROOT.
--set FIELD=VALUE overrides the base config of every variant; --eval_set the eval config; --eval_config
picks another eval config file ("none" = no evaluation). A bad field fails before any run starts.
"""

import os
import sys

from absl import app, flags

from navimaster_jax.runtime import setup_jax_process
from navimaster_jax.workflows.sweeps import (
    SweepError,
    SweepRunError,
    expand,
    load_module,
    parse_assignment,
    plan,
    run_sweep,
)
from navimaster_jax.workflows.sweeps.spec import split_config_arg, sweep_names

_CONFIG = flags.DEFINE_string("config", None, "Sweep config file (configs/sweeps.py[:arg]).", required=True)
_SWEEP = flags.DEFINE_string("sweep", None, "Sweep name: the config's sweep_<name>(add).")
_ROOT = flags.DEFINE_string("root", None, "Sweep root directory.")
_SEEDS = flags.DEFINE_integer("seeds", 1, "Seeds per variant (seed_0 .. seed_{n-1}; config.seed + k).")
_JOBS = flags.DEFINE_integer("jobs", 1, "Runs in parallel (subprocesses); 1 = in this process.")
_SET = flags.DEFINE_multi_string("set", [], "FIELD=VALUE override of the base config (repeatable).")
_EVAL = flags.DEFINE_string(
    "eval_config", "", "Eval config file[:arg]; '' = the config's get_eval_config; 'none'."
)
_EVAL_SET = flags.DEFINE_multi_string("eval_set", [], "FIELD=VALUE override of the eval config (repeatable).")
_CACHE = flags.DEFINE_string(
    "compile_cache", "auto", "XLA compilation cache dir; 'auto' = ROOT/_jax_cache, '' = off."
)
_VARIANTS = flags.DEFINE_list(
    "variants", None, "Only these of the sweep's variants (default all); later runs add the others."
)
_ARCHIVE = flags.DEFINE_string(
    "archive",
    None,
    "After each finished run, archive the family's finished runs into DIR (experiments/sweep_archive.py), "
    "e.g. experiments/results/runs/sweeps_base, so a machine lost mid-sweep leaves its finished runs behind.",
)
_LIST = flags.DEFINE_bool("list", False, "List the sweeps and their variants, then exit.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    setup_jax_process()  # no PyTorch import, compiler heap trimmed (navimaster_jax/runtime.py)
    try:
        if _LIST.value:
            path, arg = split_config_arg(_CONFIG.value)
            module = load_module(path)
            for name in sweep_names(module):
                print(f"{name}:")
                for v in expand(module, name, arg):
                    print(f"  {v.name}: {dict(v.overrides)}")
            return
        if not _SWEEP.value or not _ROOT.value:
            raise app.UsageError("--sweep and --root are required (or --list)")
        runs = plan(
            _CONFIG.value,
            _SWEEP.value,
            _ROOT.value,
            seeds=_SEEDS.value,
            set_overrides=dict(parse_assignment(s) for s in _SET.value),
            eval_config=_EVAL.value,
            eval_set=dict(parse_assignment(s) for s in _EVAL_SET.value),
            variants=_VARIANTS.value,
        )
        cache = _CACHE.value
        if cache == "auto":
            cache = os.path.join(_ROOT.value, "_jax_cache")
        on_done = None
        if _ARCHIVE.value:
            from navimaster_jax.workflows.sweeps.archive import archive_after

            on_done = archive_after(_ROOT.value, _SWEEP.value, _ARCHIVE.value)
        out = run_sweep(runs, jobs=_JOBS.value, compile_cache=cache or None, on_done=on_done)
        print(
            f"sweep {_SWEEP.value}: ran {len(out['ran'])}, skipped {len(out['skipped'])} (finished earlier)"
        )
    except (SweepError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
    except SweepRunError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    app.run(main)
