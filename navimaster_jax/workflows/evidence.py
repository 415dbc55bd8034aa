"""Did GRPO learn? Two figures with 95 % intervals for one run's results.json (`make run`).

* ``grounding_gain``: held-out grounding success after − before, paired sample by sample over the held-out
  steps that have a located target in both evaluations (eval/<name>.json "records"; success = R_G > 0).
  One run: the interval is over held-out samples only, so it says whether THIS run's change is more than
  sample noise, not whether another seed would repeat it (the sweeps' seed-paired claims do that).
* ``train_reward_slope``: the least-squares slope of the training reward (`reward/total` of metrics.jsonl)
  against the step, with the t-interval of n − 2 degrees of freedom. It treats the steps' rewards as
  independent given the trend (each step draws fresh prompts and samples); "rising" = the interval is above 0.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any

from navimaster_jax.workflows.sweeps.claims import sample_values
from navimaster_jax.workflows.sweeps.stats import estimate, paired, t_quantile

__all__ = ["grounding_gain", "learning_evidence", "reward_slope", "train_rewards"]


def _successes(path: str, task: str | None = None) -> dict[str, float]:
    with open(path) as f:
        records = json.load(f).get("records") or []
    if task is not None:
        records = [r for r in records if r.get("task") == task]
    return sample_values(records, "heldout/grounding_success_rate") or {}


def grounding_gain(before_json: str, after_json: str, task: str | None = None) -> dict[str, Any]:
    """{mean, ci_low, ci_high, mde, n}: paired after − before grounding success (fractions), over the samples
    of one task family ("gui", "navigation", "affordance": the records' "task") or all of them."""
    diffs, _ = paired(_successes(after_json, task), _successes(before_json, task))
    if not diffs:
        return {"mean": None, "ci_low": None, "ci_high": None, "mde": None, "n": 0}
    est = estimate(diffs)
    return {"mean": est.mean, "ci_low": est.ci_low, "ci_high": est.ci_high, "mde": est.mde, "n": est.n}


def reward_slope(steps: Sequence[float], rewards: Sequence[float]) -> dict[str, Any]:
    """{slope, ci_low, ci_high, n, rising}: the OLS slope per step with its 95 % t-interval (n − 2 dof).

    Fewer than 3 points, or steps all equal, give None for the slope's interval (and rising False).
    """
    n = len(steps)
    if n != len(rewards):
        raise ValueError(f"reward_slope: {n} steps but {len(rewards)} rewards")
    out: dict[str, Any] = {"slope": None, "ci_low": None, "ci_high": None, "n": n, "rising": False}
    if n < 2:
        return out
    mx, my = sum(steps) / n, sum(rewards) / n
    sxx = sum((x - mx) ** 2 for x in steps)
    if sxx == 0:
        return out
    slope = sum((x - mx) * (y - my) for x, y in zip(steps, rewards)) / sxx
    out["slope"] = slope
    if n < 3:
        return out
    resid = sum((y - my - slope * (x - mx)) ** 2 for x, y in zip(steps, rewards))
    half = t_quantile(0.975, n - 2) * math.sqrt(resid / (n - 2) / sxx)
    out.update(ci_low=slope - half, ci_high=slope + half, rising=bool(slope - half > 0))
    return out


def train_rewards(metrics_jsonl: str) -> tuple[list[float], list[float]]:
    steps, rewards = [], []
    with open(metrics_jsonl) as f:
        for line in f:
            row = json.loads(line) if line.strip() else {}
            value = row.get("reward/total")
            if value is not None and "step" in row and math.isfinite(value):
                steps.append(float(row["step"]))
                rewards.append(float(value))
    return steps, rewards


def learning_evidence(before_json: str, after_json: str, metrics_jsonl: str | None) -> dict[str, Any]:
    """{"grounding_gain": ..., "train_reward_slope": ...} of one run (module docstring)."""
    out: dict[str, Any] = {"grounding_gain": grounding_gain(before_json, after_json)}
    if metrics_jsonl and os.path.exists(metrics_jsonl):
        out["train_reward_slope"] = reward_slope(*train_rewards(metrics_jsonl))
    return out
