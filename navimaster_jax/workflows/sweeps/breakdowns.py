"""Where a claim's difference lies: the claims' paired comparison on the per-domain held-out metrics.

A claim is judged on one headline metric (claims.py). When it reads "no effect detected" or "underpowered",
a reader's next question is whether the variants differ somewhere narrower: on GUI but not on embodied
steps, on affordance targets (next to depth edges, where the depth gate acts), on distance rather than on
success. `breakdown_rows` answers it for every (sweep, winner, loser) pair named by a claim whose runs
exist, with the same `claims.compare` (paired by seed, 95 % t-interval; one seed: over its samples where
the metric has per-sample records). Eight metrics per pair at α = 0.05 give about 0.4 intervals per pair
that exclude 0 by chance, so these rows locate a difference; they do not make a claim (breakdowns.md says
so at its top).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from navimaster_jax.workflows.sweeps.claims import CLAIMS, Claim, compare

# (label, metric); Δ is winner − loser, so a negative mean distance favours the winner.
BREAKDOWN_METRICS: tuple[tuple[str, str], ...] = (
    ("grounding success, GUI", "heldout/grounding_success_rate/gui"),
    ("grounding success, navigation", "heldout/grounding_success_rate/navigation"),
    ("grounding success, affordance", "heldout/grounding_success_rate/affordance"),
    ("mean reward, GUI", "heldout/mean_reward/gui"),
    ("mean reward, embodied", "heldout/mean_reward/embodied"),
    ("mean distance, px (lower is better)", "heldout/mean_distance"),
    ("step success", "heldout/step_success_rate"),
    ("action-type accuracy", "heldout/type_accuracy"),
)


def claim_pairs(claims: Sequence[Claim] = CLAIMS) -> list[tuple[str, str, str]]:
    """The distinct (sweep, winner, loser) pairs of the claims, in the claims' order."""
    seen: dict[tuple[str, str, str], None] = {}
    for c in claims:
        for loser in c.losers:
            seen.setdefault((c.sweep, c.winner, loser), None)
    return list(seen)


def breakdown_rows(
    sweeps: Mapping[str, Sequence[Mapping[str, Any]]],
    claims: Sequence[Claim] = CLAIMS,
    metrics: Sequence[tuple[str, str]] = BREAKDOWN_METRICS,
) -> list[dict[str, Any]]:
    """One row per (pair, metric) where both variants have runs with the metric.

    Args:
      sweeps: {sweep: rows} as report.collect_results gives them.
      claims: whose pairs to break down.
      metrics: (label, metric name) pairs.

    Returns:
      Rows {"sweep", "winner", "loser", "label", "metric", "delta", "ci_low", "ci_high", "n_seeds",
      "ci_basis", "excludes_zero"}; delta and the CI are NaN where the pair shares no seed.
    """
    out = []
    for sweep, winner, loser in claim_pairs(claims):
        rows = sweeps.get(sweep, ())
        a = [r for r in rows if r["variant"] == winner]
        b = [r for r in rows if r["variant"] == loser]
        if not a or not b:
            continue
        for label, metric in metrics:
            cmp = compare(a, b, metric)
            if cmp is None:
                continue
            est = cmp["estimate"]
            nan = float("nan")
            lo, hi = (est.ci_low, est.ci_high) if est is not None else (nan, nan)
            out.append(
                {
                    "sweep": sweep,
                    "winner": winner,
                    "loser": loser,
                    "label": label,
                    "metric": metric,
                    "delta": est.mean if est is not None else nan,
                    "ci_low": lo,
                    "ci_high": hi,
                    "n_seeds": cmp["n_seeds"],
                    "ci_basis": cmp["ci_basis"],
                    "excludes_zero": bool(lo > 0 or hi < 0),
                }
            )
    return out


def _ci(r: Mapping[str, Any]) -> str:
    if math.isnan(r["ci_low"]):
        return "–"
    return f"[{r['ci_low']:+.4f}, {r['ci_high']:+.4f}]"


def breakdowns_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """breakdowns.md: one table per pair; "" when there is no row."""
    if not rows:
        return ""
    lines = [
        "## Where the differences lie (per-domain breakdowns of the claims' pairs)",
        "",
        "Δ = winner − loser, paired by seed with a 95 % t-interval (claims.py's rule); * marks an interval "
        "that excludes 0. Eight metrics per pair at α = 0.05 give ≈ 0.4 such intervals per pair by chance "
        "alone: these rows say where to look, the claims table says what holds. "
        "navimaster_jax/workflows/sweeps/breakdowns.py.",
        "",
    ]
    pair = None
    for r in rows:
        if (r["sweep"], r["winner"], r["loser"]) != pair:
            pair = (r["sweep"], r["winner"], r["loser"])
            lines += [
                "",
                f"### {r['sweep']}: {r['winner']} − {r['loser']}",
                "",
                "| metric | n | Δ | 95 % CI | CI basis |",
                "| --- | --- | --- | --- | --- |",
            ]
        delta = "–" if math.isnan(r["delta"]) else f"{r['delta']:+.4f}" + (" *" if r["excludes_zero"] else "")
        lines.append(f"| {r['label']} | {r['n_seeds']} | {delta} | {_ci(r)} | {r['ci_basis']} |")
    return "\n".join(lines) + "\n"
