"""The paper's ablation claims, judged on finished sweeps: claims.md of the reproduction report.

Each claim compares variants of one sweep on a metric of the stand-in held-out evaluation (scored with the
sweep's BASE reward, runner.HELDOUT_PROTOCOL, so every variant is judged by the same rule). A claim "A beats
B" is judged on the seed means and their spread:

  Δ = mean_A − mean_B (in the paper's direction), noise = √(s_A²/n_A + s_B²/n_B) (sample std, ddof 1)
  reproduced     Δ > 2·noise              (a two-standard-error margin)
  contradicted   Δ < −2·noise
  within noise   otherwise
  not judged     fewer than 2 seeds on either side (no spread to judge by)

"best among" claims compare the claimed variant with each other one. The spread is over GRPO seeds only
(configs/sweeps.py:report shares the data and the SFT warm start); every variant answers the same held-out
samples, so sample noise is common to all and not in the spread.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple


class Claim(NamedTuple):
    """'winner beats each of losers on metric' (higher is better), in sweep `sweep`."""

    text: str
    sweep: str
    winner: str
    losers: tuple[str, ...]
    metric: str


CLAIMS: tuple[Claim, ...] = (
    Claim("dense beats sparse (Fig. 4c)", "reward_mode", "dense", ("sparse",), "heldout/mean_reward"),
    Claim(
        "dense beats sparse on grounding (Fig. 4c)",
        "reward_mode",
        "dense",
        ("sparse",),
        "heldout/grounding_success_rate",
    ),
    Claim(
        "dense rises faster than sparse (Fig. 4d; training reward, each under its own reward)",
        "reward_mode",
        "dense",
        ("sparse",),
        "train/reward/total_mean",
    ),
    Claim(
        "θd = 200 px is the best of 100-400 (Table 11)",
        "theta_d",
        "theta_d_200",
        ("theta_d_100", "theta_d_300", "theta_d_400"),
        "heldout/mean_reward",
    ),
    Claim(
        "a strict θh = 0.1 m hurts (Table 12)",
        "theta_h",
        "theta_h_1",
        ("theta_h_0.1",),
        "heldout/mean_reward",
    ),
    Claim(
        "absolute beats relative threshold (Table 10)",
        "threshold",
        "absolute",
        ("relative",),
        "heldout/mean_reward",
    ),
    Claim(
        "mixed beats GUI-only on GUI (Table 8)",
        "domains",
        "mixed",
        ("wo_embodied",),
        "heldout/mean_reward/gui",
    ),
    Claim(
        "mixed beats embodied-only on embodied (Table 8)",
        "domains",
        "mixed",
        ("wo_gui",),
        "heldout/mean_reward/embodied",
    ),
    Claim(
        "5:5 is the best GUI:embodied ratio (Fig. 5a)",
        "data_ratio",
        "ratio_5_5",
        ("ratio_0_10", "ratio_1_9", "ratio_3_7"),
        "heldout/mean_reward",
    ),
)


def judge(a: Mapping[str, float], b: Mapping[str, float]) -> tuple[str, float, float]:
    """(verdict, Δ, noise) for stats dicts {"mean", "std", "n"} of the winner a and the loser b."""
    delta = a["mean"] - b["mean"]
    if a["n"] < 2 or b["n"] < 2:
        return "not judged (1 seed)", delta, float("nan")
    noise = math.sqrt(a["std"] ** 2 / a["n"] + b["std"] ** 2 / b["n"])
    if delta > 2 * noise:
        return "reproduced", delta, noise
    if delta < -2 * noise:
        return "contradicted", delta, noise
    return "within noise", delta, noise


def _fmt(s: Mapping[str, float]) -> str:
    return f"{s['mean']:.4f} ± {s['std']:.4f} (n={s['n']})"


def evaluate_claims(
    tables: Mapping[str, Mapping[str, Mapping[str, Mapping[str, float]]]], claims: Sequence[Claim] = CLAIMS
) -> list[dict[str, Any]]:
    """One row per (claim, loser): {"claim", "sweep", "metric", "winner", "loser", stats, verdict, Δ, noise}.

    Args:
      tables: {sweep: {variant: {metric: stats}}} (report.aggregate's third value per sweep).
      claims: the claims.

    Returns:
      The rows; a claim whose sweep, variant or metric is missing gets verdict "missing".
    """
    rows = []
    for c in claims:
        table = tables.get(c.sweep, {})
        for loser in c.losers:
            a, b = table.get(c.winner, {}).get(c.metric), table.get(loser, {}).get(c.metric)
            row = {"claim": c.text, "sweep": c.sweep, "metric": c.metric, "winner": c.winner, "loser": loser}
            if a is None or b is None:
                rows.append({**row, "verdict": "missing", "delta": float("nan"), "noise": float("nan")})
                continue
            verdict, delta, noise = judge(a, b)
            rows.append(
                {
                    **row,
                    "winner_stats": dict(a),
                    "loser_stats": dict(b),
                    "verdict": verdict,
                    "delta": delta,
                    "noise": noise,
                }
            )
    return rows


def claims_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The claims table (claims.md)."""
    lines = [
        "## The paper's claims on the stand-in",
        "",
        "Δ = winner − loser (the paper's direction), noise = √(s²/n + s²/n) over seeds; reproduced if Δ > 2·noise, "
        "contradicted if Δ < −2·noise (navimaster_jax/workflows/sweeps/claims.py).",
        "",
        "| claim | metric | winner | loser | Δ | noise | verdict |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        if r["verdict"] == "missing":
            lines.append(f"| {r['claim']} | {r['metric']} | {r['winner']} | {r['loser']} | – | – | missing |")
            continue
        noise = "–" if math.isnan(r["noise"]) else f"{r['noise']:.4f}"
        lines.append(
            f"| {r['claim']} | {r['metric']} | {r['winner']} {_fmt(r['winner_stats'])} | "
            f"{r['loser']} {_fmt(r['loser_stats'])} | {r['delta']:+.4f} | {noise} | {r['verdict']} |"
        )
    return "\n".join(lines) + "\n"
