"""The paper's ablation claims (and issue #15's literature claims), judged on finished sweeps by paired differences: claims.md of the report.

Each claim compares variants of one sweep (a "family") on a metric of the stand-in held-out evaluation
(scored with the sweep's BASE reward, runner.HELDOUT_PROTOCOL, so every variant is judged by the same rule).
A claim "A beats B" is judged on paired differences (sweeps/stats.py):

  per seed     d_k = metric_A(seed k) − metric_B(seed k) over the seeds both variants finished (a seed
               fixes the GRPO data order and sampling; every variant answers the same held-out samples);
               Δ = mean d_k, 95 % CI = Δ ± t_{0.975, n−1}·sd/√n, MDE = (t_{0.975, n−1} + t_{0.8, n−1})·se
  one seed     when both runs left per-sample held-out results (eval/heldout.json "records"), the same
               arithmetic over the held-out samples both answered, labelled "samples (1 seed)": it holds
               sample noise only, not seed noise; without them: no CI, "not judged"
  verdict      supported / contradicted when the CI excludes 0 on the claimed / opposite side; else
               "no effect detected (MDE=…)" if MDE ≤ REQUIRED_MDE[metric], "underpowered (MDE=…)" if not

REQUIRED_MDE holds issue 13's power targets per metric; the families in POWERED_FAMILIES must reach them,
the data families may not (their rows say "reference"). "best among" claims compare the claimed variant
with each other one. Seeds that only one variant finished are left out of the pairs and counted.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from navimaster_jax.workflows.sweeps import stats


class Claim(NamedTuple):
    """'winner beats each of losers on metric' (higher is better), in sweep `sweep`."""

    text: str
    sweep: str
    winner: str
    losers: tuple[str, ...]
    metric: str


MEAN_REWARD, GROUNDING = "heldout/mean_reward", "heldout/grounding_success_rate"
# Closed-loop metrics of the evaluator (percent, as eval/ reports them).
_CLOSED_LOOP = (
    ("ObjectNav SR", "eval/objectnav/SR"),
    ("ObjectNav SPL", "eval/objectnav/SPL"),
    ("GUI task success", "eval/gui_sim_loop/SR"),
)


def _on_both(text: str, sweep: str, winner: str, losers: tuple[str, ...]) -> tuple[Claim, Claim]:
    """The claim judged on held-out mean reward and on grounding success."""
    return Claim(text, sweep, winner, losers, MEAN_REWARD), Claim(
        f"{text} on grounding", sweep, winner, losers, GROUNDING
    )


CLAIMS: tuple[Claim, ...] = (
    Claim("dense beats sparse (Fig. 4c)", "reward_mode", "dense", ("sparse",), MEAN_REWARD),
    Claim("dense beats sparse on grounding (Fig. 4c)", "reward_mode", "dense", ("sparse",), GROUNDING),
    Claim(
        "dense rises faster than sparse (Fig. 4d; training reward, each under its own reward)",
        "reward_mode",
        "dense",
        ("sparse",),
        "train/reward/total_mean",
    ),
    *_on_both(
        "θd = 200 px is the best of 100-400 (Table 11)",
        "theta_d",
        "theta_d_200",
        ("theta_d_100", "theta_d_300", "theta_d_400"),
    ),
    *_on_both("a strict θh = 0.1 m hurts (Table 12)", "theta_h", "theta_h_1", ("theta_h_0.1",)),
    *_on_both("absolute beats relative threshold (Table 10)", "threshold", "absolute", ("relative",)),
    *_on_both(
        "the paper's λ = (0.1, 1, 1) is the best of its sweep (hyperparameters)",
        "lambdas",
        "lambda_0.1_1_1",
        ("lambda_1_1_1", "lambda_0.1_1_2", "lambda_0.1_2_1"),
    ),
    Claim(
        "mixed beats GUI-only on GUI (Table 8)", "domains", "mixed", ("wo_embodied",), MEAN_REWARD + "/gui"
    ),
    Claim(
        "mixed beats embodied-only on embodied (Table 8)",
        "domains",
        "mixed",
        ("wo_gui",),
        MEAN_REWARD + "/embodied",
    ),
    Claim(
        "5:5 is the best GUI:embodied ratio (Fig. 5a)",
        "data_ratio",
        "ratio_5_5",
        ("ratio_0_10", "ratio_1_9", "ratio_3_7"),
        MEAN_REWARD,
    ),
    # Issue #15's literature claims (not the paper's), judged by the same rule.
    *_on_both(
        "the paper's dense reward beats the public code's (release) reward",
        "paper_vs_release",
        "dense",
        ("release",),
    ),
    # The grounding-reward zoo (issue #15): each continuous box-aware reward's paper reports it beats a
    # binary hit reward; GTA1 reports the plain hit reward is enough ("no effect detected" would agree with
    # it). And the question no source asks: does NaviMaster's dense reward beat them all?
    *(
        claim
        for variant, source in (
            ("gaussian", "GUI-G², arXiv 2507.15846"),
            ("quadratic", "SE-GUI, arXiv 2505.12370"),
            ("chebyshev", "UI-AGILE, arXiv 2507.22025"),
        )
        for claim in _on_both(
            f"{variant} beats the binary hit reward ({source})", "reward_zoo", variant, ("hit",)
        )
    ),
    *_on_both(
        "the paper's dense reward beats the literature's box-aware rewards (issue #15)",
        "reward_zoo",
        "dense",
        ("gaussian", "quadratic", "chebyshev", "hit"),
    ),
    # The GRPO-family objectives (issue #15): each paper's claim that its objective beats GRPO.
    *(
        claim
        for variant, source in (
            ("dr_grpo", "Dr. GRPO, arXiv 2503.20783"),
            ("dapo", "DAPO, arXiv 2503.14476"),
            ("gspo", "GSPO, arXiv 2507.18071"),
            ("cispo", "CISPO, arXiv 2506.13585"),
        )
        for claim in _on_both(f"{variant} beats GRPO ({source})", "objective", variant, ("grpo",))
    ),
    # LoRA (rank 16, at the full run's learning rate and at 10×) against full fine-tuning: "no effect
    # detected" is the verdict that says LoRA matches at this scale.
    *_on_both("full fine-tuning beats LoRA (issue #15)", "lora_vs_full", "full", ("lora", "lora_lr10x")),
    *_on_both(
        "dynamic sampling beats plain GRPO at equal optimizer steps (DAPO §3.2)",
        "dynamic_sampling",
        "dynamic",
        ("grpo",),
    ),
    # Issue #16: online multi-turn training against the paper's offline GRPO, and GiGPO's step-level credit
    # (verl-agent) against episode- and step-level GRPO online, at equal sampled responses.
    *_on_both("online GiGPO beats offline GRPO (issue #16)", "online", "online_gigpo", ("offline",)),
    # Closed loop (configs/sweeps.py eval_online): the issue's own metrics, paired over seeds.
    *(
        Claim(f"{text} on {name} ({source})", "online", "online_gigpo", losers, m)
        for text, losers, source in (
            ("online GiGPO beats offline GRPO", ("offline",), "issue #16"),
            (
                "GiGPO beats episode- and step-level GRPO online",
                ("online_episode", "online_step"),
                "GiGPO, arXiv 2505.10978",
            ),
        )
        for name, m in _CLOSED_LOOP
    ),
    *_on_both(
        "GiGPO beats episode- and step-level GRPO online (GiGPO, arXiv 2505.10978)",
        "online",
        "online_gigpo",
        ("online_episode", "online_step"),
    ),
)

# Issue 13 §5: the largest MDE a family held to power may have, per metric (fractions: 0.03 = 3 points).
REQUIRED_MDE: dict[str, float] = {
    **{MEAN_REWARD + d: 0.02 for d in ("", "/gui", "/embodied")},
    **{GROUNDING + d: 0.03 for d in ("", "/gui", "/embodied")},
}
# The reward-design families: θd, θh, dense/sparse/stepped, absolute/relative, λ.
POWERED_FAMILIES = ("theta_d", "theta_h", "reward_mode", "threshold", "lambdas")

HELDOUT_RECORDS = os.path.join("eval", "heldout.json")  # a run's per-sample held-out answers, key "records"


def sample_values(records: Sequence[Mapping[str, Any]], metric: str) -> dict[str, float] | None:
    """Per held-out sample values of a "heldout/<name>[/gui|/embodied]" metric; None if it has none.

    A record is {"key", "domain", "reward", "type", "grounding", "located"} (eval.heldout_reward.ScoredSample
    as JSON); grounding success counts located samples with grounding > 0, as the metric does.
    """
    parts = metric.split("/")
    if parts[0] != "heldout" or len(parts) not in (2, 3):
        return None
    name, domain = parts[1], (parts[2] if len(parts) == 3 else None)
    if domain not in (None, "gui", "embodied"):
        return None
    value: Callable[[Mapping[str, Any]], float | None] = {
        "mean_reward": lambda r: float(r["reward"]),
        "grounding_success_rate": lambda r: float(r["grounding"] > 0) if r.get("located") else None,
        "step_success_rate": lambda r: float(r["type"] > 0 and r["grounding"] > 0),
    }.get(name)
    if value is None:
        return None
    out = {}
    for r in records:
        if domain is None or str(r.get("domain", "")).lower() == domain:
            v = value(r)
            if v is not None:
                out[json.dumps(r["key"])] = v
    return out


def load_records(row: Mapping[str, Any]) -> list[dict[str, Any]] | None:
    """A run's per-sample held-out records: row["records"] if given, else those in its (or its twin's)
    eval/heldout.json; None when the run left none."""
    if "records" in row:
        return row["records"]
    for workdir in (row.get("reused_from"), row.get("workdir")):  # a twin's answers are the run's answers
        path = os.path.join(workdir, HELDOUT_RECORDS) if workdir else ""
        if path and os.path.isfile(path):
            with open(path) as f:
                records = json.load(f).get("records")
            if isinstance(records, list):
                return records
    return None


def _side_stats(values: Sequence[float]) -> dict[str, float]:
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return {"mean": mean, "std": std, "n": n}


def compare(
    winner_rows: Sequence[Mapping[str, Any]], loser_rows: Sequence[Mapping[str, Any]], metric: str
) -> dict[str, Any] | None:
    """The paired difference winner − loser on metric (module docstring); None if a side lacks the metric.

    Returns:
      {"winner_stats", "loser_stats", "estimate": stats.PairedEstimate, "ci_basis": "seeds" |
      "samples (1 seed)" | "none", "n_seeds", "unpaired_seeds", "sample_sd", "n_samples"}; sample_sd
      (pooled within-seed sd of per-sample differences) and n_samples (mean pairs per seed) are None
      without per-sample records: a sweep planner's inputs (stats.seeds_needed).
    """
    a = {r["seed"]: r for r in winner_rows if metric in r["metrics"]}
    b = {r["seed"]: r for r in loser_rows if metric in r["metrics"]}
    if not a or not b:
        return None
    diffs, seeds = stats.paired(
        {k: r["metrics"][metric] for k, r in a.items()}, {k: r["metrics"][metric] for k, r in b.items()}
    )
    per_seed = []
    for k in seeds:
        ra, rb = load_records(a[k]), load_records(b[k])
        va = sample_values(ra, metric) if ra is not None else None
        vb = sample_values(rb, metric) if rb is not None else None
        if va and vb:
            d, _ = stats.paired(va, vb)
            if d:
                per_seed.append(d)
    sample_sd = n_samples = None
    usable = [d for d in per_seed if len(d) > 1]
    if usable:
        dof = sum(len(d) - 1 for d in usable)
        pooled = sum(sum((x - sum(d) / len(d)) ** 2 for x in d) for d in usable) / dof
        sample_sd, n_samples = math.sqrt(pooled), sum(len(d) for d in usable) / len(usable)
    if not diffs:
        est, basis = None, "none"
    elif len(diffs) == 1 and len(per_seed) == 1 and len(per_seed[0]) > 1:
        est, basis = stats.estimate(per_seed[0]), "samples (1 seed)"
    else:
        est, basis = stats.estimate(diffs), ("seeds" if len(diffs) > 1 else "none")
    return {
        "winner_stats": _side_stats([r["metrics"][metric] for r in a.values()]),
        "loser_stats": _side_stats([r["metrics"][metric] for r in b.values()]),
        "estimate": est,
        "ci_basis": basis,
        "n_seeds": len(diffs),
        "unpaired_seeds": len(set(a) ^ set(b)),
        "sample_sd": sample_sd,
        "n_samples": n_samples,
    }


def evaluate_claims(
    sweeps: Mapping[str, Sequence[Mapping[str, Any]]], claims: Sequence[Claim] = CLAIMS
) -> list[dict[str, Any]]:
    """One row per (claim, loser), judged on paired differences.

    Args:
      sweeps: {sweep: rows} as report.collect_results gives them ({"variant", "seed", "metrics", "workdir"},
        optionally "records" or "reused_from").
      claims: the claims.

    Returns:
      Rows {"claim", "sweep", "metric", "winner", "loser", "verdict", "delta", "ci_low", "ci_high", "se",
      "sd" (of the paired differences behind the CI), "mde", "n_seeds", "unpaired_seeds", "ci_basis",
      "required_mde", "power_required", "sample_sd", "n_samples", "winner_stats", "loser_stats"};
      a claim whose sweep, variant or metric is missing, or whose variants share no seed, gets verdict
      "missing" and NaN numbers.
    """
    nan = float("nan")
    out = []
    for c in claims:
        rows = sweeps.get(c.sweep, ())
        winner = [r for r in rows if r["variant"] == c.winner]
        for loser in c.losers:
            row = {
                "claim": c.text,
                "sweep": c.sweep,
                "metric": c.metric,
                "winner": c.winner,
                "loser": loser,
                "required_mde": REQUIRED_MDE.get(c.metric),
                "power_required": c.sweep in POWERED_FAMILIES,
            }
            cmp = compare(winner, [r for r in rows if r["variant"] == loser], c.metric)
            est = cmp and cmp.pop("estimate")
            if cmp is None or est is None:
                numbers = dict.fromkeys(("delta", "ci_low", "ci_high", "se", "sd", "mde"), nan)
                out.append({**row, **(cmp or {}), **numbers, "n_seeds": 0, "verdict": "missing"})
                continue
            out.append(
                {
                    **row,
                    **cmp,
                    "delta": est.mean,
                    "ci_low": est.ci_low,
                    "ci_high": est.ci_high,
                    "se": est.se,
                    "sd": est.sd,
                    "mde": est.mde,
                    "verdict": stats.verdict(est, row["required_mde"]),
                }
            )
    return out


def _fmt(s: Mapping[str, float]) -> str:
    return f"{s['mean']:.4f} ± {s['std']:.4f} (n={s['n']})"


def _num(x: float | None, spec: str = ".4f") -> str:
    return "–" if x is None or math.isnan(x) else format(x, spec)


def claims_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The claims table (claims.md): Δ, its 95 % CI and MDE, the required MDE and the verdict."""
    lines = [
        "## The paper's claims (and issue #15's) on the stand-in",
        "",
        "Δ = winner − loser (the paper's direction), paired by seed; 95 % CI = Δ ± t_{0.975, n−1}·se and "
        "MDE = (t_{0.975, n−1} + t_{0.8, n−1})·se (80 % power, α = 0.05 two-sided) over the n paired seeds. "
        'CI basis "samples (1 seed)": paired over the held-out samples of one seed (sample noise only). '
        'Supported / contradicted: the CI excludes 0; otherwise "no effect detected" if MDE ≤ the required '
        'MDE, "underpowered" if not. Required MDE: issue 13\'s target ("reference" for the families not held '
        "to it). navimaster_jax/workflows/sweeps/claims.py, stats.py.",
        "",
        "| claim | metric | winner | loser | n | Δ | 95 % CI | CI basis | MDE | required MDE | verdict |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        req = r["required_mde"]
        req_s = "–" if req is None else f"{req:g}" + ("" if r["power_required"] else " (reference)")
        if r["verdict"] == "missing":
            lines.append(
                f"| {r['claim']} | {r['metric']} | {r['winner']} | {r['loser']} | {r['n_seeds']} "
                f"| – | – | – | – | {req_s} | missing |"
            )
            continue
        n = f"{r['n_seeds']}" + (f" (+{r['unpaired_seeds']} unpaired)" if r["unpaired_seeds"] else "")
        ci = "–" if math.isnan(r["ci_low"]) else f"[{r['ci_low']:+.4f}, {r['ci_high']:+.4f}]"
        lines.append(
            f"| {r['claim']} | {r['metric']} | {r['winner']} {_fmt(r['winner_stats'])} | "
            f"{r['loser']} {_fmt(r['loser_stats'])} | {n} | {r['delta']:+.4f} | {ci} | {r['ci_basis']} | "
            f"{_num(r['mde'])} | {req_s} | {r['verdict']} |"
        )
    return "\n".join(lines) + "\n"
