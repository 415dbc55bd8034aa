"""Compositions of the library, above the trainer: the stand-in workflow (standin.py, its schema config.py),
what a sweep runs per variant (kinds.py), the sweeps (sweeps/) and the per-device memory plan (memory_plan.py).
Entry points: experiments/standin.py, experiments/sft.py, experiments/sweep.py, experiments/sweep_report.py."""
