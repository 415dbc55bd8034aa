"""Ablation sweeps as code: definitions (`sweep_<name>(add)` in a config file), the resumable runner,
and the report (tables and plots). Entry points: experiments/sweep.py, experiments/sweep_report.py."""

from navimaster_jax.workflows.sweeps.report import aggregate, build_report, collect_results, flatten_results
from navimaster_jax.workflows.sweeps.runner import (
    RunSpec,
    SweepRunError,
    build_config,
    plan,
    read_results,
    run_one,
    run_sweep,
)
from navimaster_jax.workflows.sweeps.spec import (
    SweepError,
    Variant,
    apply_overrides,
    expand,
    load_module,
    parse_assignment,
)

__all__ = [
    "RunSpec",
    "SweepError",
    "SweepRunError",
    "Variant",
    "aggregate",
    "apply_overrides",
    "build_config",
    "build_report",
    "collect_results",
    "expand",
    "flatten_results",
    "load_module",
    "parse_assignment",
    "plan",
    "read_results",
    "run_one",
    "run_sweep",
]
