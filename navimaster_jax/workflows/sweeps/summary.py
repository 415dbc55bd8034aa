"""summary.json of the reproduction report (issue 13 §5): the headline numbers a reader checks first.

baseline_grounding_gain   {mean, ci_low, ci_high, n_seeds}: held-out grounding success after − before GRPO
                          (a fraction: 0.10 = 10 points) over the baseline's seeds, t-interval (stats.py)
heldout_samples           {gui, navigation, affordance}: held-out samples per domain family
base_grounding            {gui, navigation, affordance}: the base model's held-out grounding success
depth_gate_blocked_rate   the theta_h family's θh = 1 m runs and the baseline family's: mean share of grounded embodied rollouts
                          whose reward the depth gate blocked (metrics.jsonl GATE_KEY)
depth_gate_blocked_share  the same runs: of the embodied rollouts whose distance alone would earn grounding
                          credit, the share the gate blocked (metrics.jsonl SHARE_KEY)
claims                    claims.evaluate_claims' verdicts with Δ, CI and MDE
notes                     why each null is null (the runs do not hold that number yet)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

from navimaster_jax.workflows.sweeps import stats

# The shared baseline (θd = 200 px, θh = 1 m, λ = (0.1, 1, 1), dense, absolute, 5:5, mixed) under its name in
# each family; a seed's baseline is one training run that the other families reuse.
BASELINE_VARIANTS = (
    ("baseline", "baseline"),
    ("reward_mode", "dense"),
    ("theta_d", "theta_d_200"),
    ("threshold", "absolute"),
    ("theta_h", "theta_h_1"),
    ("lambdas", "lambda_0.1_1_1"),
    ("data_ratio", "ratio_5_5"),
    ("domains", "mixed"),
)
DOMAIN_FAMILIES = ("gui", "navigation", "affordance")
GATE_KEY = "reward/depth_gate_blocked/embodied"  # metrics.jsonl: share of grounded embodied rollouts gated
SHARE_KEY = "reward/depth_gate_blocked_share/embodied"  # …: share of the distance-credited ones gated


def _baseline_runs(sweeps: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[Mapping[str, Any]]:
    by_seed: dict[int, Mapping[str, Any]] = {}
    for sweep, variant in BASELINE_VARIANTS:
        for r in sweeps.get(sweep, ()):
            if r["variant"] == variant:
                by_seed.setdefault(r["seed"], r)
    return [by_seed[k] for k in sorted(by_seed)]


def _grounding_before_after(results: Mapping[str, Any]) -> tuple[float, float] | None:
    """(before, after) held-out grounding success of a run: the main job's before/after, or a sweep run's
    heldout_before/heldout."""
    for before, after in (("before", "after"), ("heldout_before", "heldout")):
        b = (results.get(before) or {}).get("grounding_success_rate")
        a = (results.get(after) or {}).get("grounding_success_rate")
        if isinstance(b, int | float) and isinstance(a, int | float):
            return float(b), float(a)
    return None


def _domains(obj: Any, prefix: str) -> dict[str, float | None] | None:
    """{gui, navigation, affordance} from keys "<d>" or "<prefix>/<d>" of obj or of its "heldout" block."""
    for node in (obj, (obj or {}).get("heldout") if isinstance(obj, Mapping) else None):
        if not isinstance(node, Mapping):
            continue
        got = {d: node.get(d, node.get(f"{prefix}/{d}")) for d in DOMAIN_FAMILIES}
        got = {d: (float(v) if isinstance(v, int | float) else None) for d, v in got.items()}
        if any(v is not None for v in got.values()):
            return got
    return None


def _finite(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def _grounding_gain(baseline: Sequence[Mapping[str, Any]], notes: dict[str, str]) -> dict[str, Any] | None:
    gains = []
    for r in baseline:
        pair = _grounding_before_after(r.get("results") or {})
        if pair is not None:
            gains.append(pair[1] - pair[0])
    if not gains:
        notes["baseline_grounding_gain"] = (
            "no baseline run holds a before/after held-out grounding success (results.json before/after or "
            "heldout_before/heldout .grounding_success_rate)"
        )
        return None
    est = stats.estimate(gains)  # n = 1: no CI (NaN → null)
    return {"mean": est.mean, "ci_low": est.ci_low, "ci_high": est.ci_high, "n_seeds": est.n}


def _heldout_samples(runs: Sequence[Mapping[str, Any]], notes: dict[str, str]) -> dict[str, float | None]:
    for r in runs:
        res = r.get("results") or {}
        got = _domains(res.get("heldout_samples"), "n") or _domains(res.get("heldout"), "n")
        if got is not None:
            break
    else:
        got = dict.fromkeys(DOMAIN_FAMILIES)
    if any(v is None for v in got.values()):
        notes["heldout_samples"] = (
            "the runs' results hold no heldout_samples / heldout n/<family> for the nulls"
        )
    return got


def _base_grounding(path: str | None, notes: dict[str, str]) -> dict[str, float | None] | None:
    if not path or not os.path.isfile(path):
        notes["base_grounding"] = f"base results not found: {path}" if path else "no base results given"
        return None
    with open(path) as f:
        obj = json.load(f)
    got = (
        _domains(obj.get("base_grounding", obj), "grounding_success_rate")
        if isinstance(obj, Mapping)
        else None
    )
    if got is None:
        notes["base_grounding"] = f"{path} holds no grounding success per domain family"
    return got


def _gate_rates(rows: Sequence[Mapping[str, Any]], notes: dict[str, str]) -> dict[str, float | None]:
    """depth_gate_blocked_rate (GATE_KEY) and depth_gate_blocked_share (SHARE_KEY): each the mean over the
    theta_h family's θh = 1 m runs of the run's per-step mean (each run's metrics.jsonl read once)."""
    from navimaster_jax.train.logger import read_metrics

    keys = {"depth_gate_blocked_rate": GATE_KEY, "depth_gate_blocked_share": SHARE_KEY}
    rates: dict[str, list[float]] = {name: [] for name in keys}
    for r in rows:
        baseline = r.get("variant") == "baseline"  # sweep_baseline: the baseline's θh = 1 m, no override
        if (r.get("overrides") or {}).get("reward.theta_h") != 1.0 and not baseline:
            continue
        steps = read_metrics(r["workdir"])
        for name, key in keys.items():
            logged = [m[key] for m in steps if isinstance(m.get(key), int | float)]
            if logged:
                rates[name].append(sum(logged) / len(logged))
            elif "train/" + key in r["metrics"]:
                rates[name].append(r["metrics"]["train/" + key])
    out: dict[str, float | None] = {}
    for name, key in keys.items():
        out[name] = sum(rates[name]) / len(rates[name]) if rates[name] else None
        if not rates[name]:
            notes[name] = f"no θh = 1 m run of the theta_h family logged {key}"
    return out


def build_summary(
    sweeps: Mapping[str, Sequence[Mapping[str, Any]]],
    claim_rows: Sequence[Mapping[str, Any]],
    base_grounding: str | None = None,
) -> dict[str, Any]:
    """summary.json of the reproduction (issue 13 §5); a value the runs do not hold yet is null, with the
    reason under "notes".

    Args:
      sweeps: {sweep: rows} (report.collect_results; rows carry "results", the raw results.json).
      claim_rows: evaluate_claims' rows.
      base_grounding: a JSON file with the base model's held-out grounding success per domain family
        ({"gui", "navigation", "affordance"}, or "grounding_success_rate/<family>" keys, top level or
        under "base_grounding" or "heldout"); None: not built yet.

    Returns:
      {"baseline_grounding_gain": {mean, ci_low, ci_high, n_seeds} (after − before, a fraction),
      "heldout_samples", "base_grounding": {gui, navigation, affordance}, "depth_gate_blocked_rate",
      "depth_gate_blocked_share",
      "claims": [{claim, family, metric, winner, loser, delta, ci_low, ci_high, mde, n_seeds, verdict,
      ci_basis, sd, sample_sd, n_samples, required_mde, power_required}], "notes"}, NaN written as null.
    """
    notes: dict[str, str] = {}
    baseline = _baseline_runs(sweeps)
    claims = [
        {
            "claim": r["claim"],
            "family": r["sweep"],
            "metric": r["metric"],
            "winner": r["winner"],
            "loser": r["loser"],
            **{k: r.get(k) for k in ("delta", "ci_low", "ci_high", "mde", "n_seeds", "verdict")},
            "ci_basis": r.get("ci_basis", "none"),
            # a sweep planner's pilot numbers (stats.seeds_needed): sd of the paired differences behind the
            # CI, the pooled per-sample paired sd and the samples per seed (null without per-sample records)
            "sd": r.get("sd"),
            "sample_sd": r.get("sample_sd"),
            "n_samples": r.get("n_samples"),
            "required_mde": r["required_mde"],
            "power_required": r["power_required"],
        }
        for r in claim_rows
    ]
    return _finite(
        {
            "baseline_grounding_gain": _grounding_gain(baseline, notes),
            "heldout_samples": _heldout_samples(baseline + [r for rs in sweeps.values() for r in rs], notes),
            "base_grounding": _base_grounding(base_grounding, notes),
            **_gate_rates([*sweeps.get("theta_h", ()), *sweeps.get("baseline", ())], notes),
            "claims": claims,
            "notes": notes,
        }
    )


def write_summary(path: str, summary: Mapping[str, Any]) -> None:
    """Writes summary.json (sorted keys, 2-space indent, no NaN)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(summary, f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")
    os.replace(path + ".tmp", path)
