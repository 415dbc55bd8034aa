"""The claims' statistics (sweeps/stats.py, claims.py, summary.py): t quantiles against tables, the paired
CI and MDE by hand, the seeds-needed planner, the verdict rules, and summary.json from a fake sweep root."""

from __future__ import annotations

import json
import math
import os

import pytest

from navimaster_jax.workflows.sweeps import build_report, stats
from navimaster_jax.workflows.sweeps.claims import Claim, claims_markdown, evaluate_claims, sample_values

# ---- the t distribution ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "p, df, table",
    [
        (0.975, 1, 12.706),  # two-sided 95 % critical values, any t table
        (0.975, 2, 4.303),
        (0.975, 4, 2.776),
        (0.975, 9, 2.262),
        (0.975, 30, 2.042),
        (0.8, 1, 1.376),  # one-sided 80 %: the power quantile of the MDE
        (0.8, 4, 0.941),
        (0.8, 9, 0.883),
        (0.995, 5, 4.032),
        (0.975, None, 1.960),  # df None: the normal
        (0.8, None, 0.842),
    ],
)
def test_t_quantile_matches_the_tables(p, df, table):
    assert stats.t_quantile(p, df) == pytest.approx(table, abs=5e-4)
    assert stats.t_quantile(1 - p, df) == pytest.approx(-table, abs=5e-4)  # symmetry
    assert stats.t_cdf(stats.t_quantile(p, df), df) == pytest.approx(p, abs=1e-10)


@pytest.mark.slow
def test_t_quantile_agrees_with_scipy_where_installed():
    sp = pytest.importorskip("scipy.stats")  # a test oracle only: the package does not depend on scipy
    for df in (1, 2, 3, 7.5, 40, 1000):
        for p in (0.6, 0.8, 0.9, 0.975, 0.999):
            assert stats.t_quantile(p, df) == pytest.approx(sp.t.ppf(p, df), rel=1e-8)
    assert stats.normal_quantile(0.975) == pytest.approx(sp.norm.ppf(0.975), rel=1e-9)
    with pytest.raises(ValueError):
        stats.t_quantile(1.0, 3)


# ---- paired CI and MDE by hand ---------------------------------------------------------------------------


def test_paired_ci_and_mde_by_hand():
    # d = [0.1, 0.3, 0.2, 0.4, 0.0]: mean 0.2; deviations −0.1, 0.1, 0, 0.2, −0.2 → Σ² = 0.10;
    # sd = √(0.10/4) = 0.15811; se = 0.15811/√5 = 0.070711; t_{0.975,4} = 2.77645, t_{0.8,4} = 0.94096
    # CI = 0.2 ± 2.77645·0.070711 = 0.2 ± 0.19632 = [0.00368, 0.39632]
    # MDE = (2.77645 + 0.94096)·0.070711 = 3.71741·0.070711 = 0.26286
    est = stats.estimate([0.1, 0.3, 0.2, 0.4, 0.0])
    assert (est.n, est.df) == (5, 4)
    assert est.mean == pytest.approx(0.2)
    assert est.sd == pytest.approx(0.15811, abs=1e-5) and est.se == pytest.approx(0.070711, abs=1e-6)
    assert (est.ci_low, est.ci_high) == (pytest.approx(0.00368, abs=1e-5), pytest.approx(0.39632, abs=1e-5))
    assert est.mde == pytest.approx(0.26286, abs=1e-5)
    # Two seeds, d = [0.01, 0.03]: mean 0.02, sd = √(2·0.01²) = 0.014142, se = 0.01, df 1:
    # CI = 0.02 ± 12.7062·0.01; MDE = (12.7062 + 1.3764)·0.01 = 0.14083
    two = stats.estimate([0.01, 0.03])
    assert two.ci_low == pytest.approx(0.02 - 0.127062, abs=1e-6) and two.mde == pytest.approx(
        0.14083, abs=1e-5
    )
    # One seed: the difference, no spread, no CI.
    one = stats.estimate([0.05])
    assert one.mean == 0.05 and one.n == 1 and math.isnan(one.ci_low) and math.isnan(one.mde)
    # Normal approximation (df None): (1.95996 + 0.84162)·0.01 = 0.028016
    assert stats.detectable_effect(0.01, None) == pytest.approx(0.028016, abs=1e-6)
    with pytest.raises(ValueError):
        stats.estimate([])


def test_paired_keeps_only_shared_keys():
    diffs, keys = stats.paired({0: 0.5, 1: 0.7, 2: 0.1}, {1: 0.6, 2: 0.3, 3: 0.9})
    assert keys == [1, 2] and diffs == pytest.approx([0.1, -0.2])


def test_seeds_needed_by_hand():
    # sd 1, target MDE 1 (effect size 1): the paired-t table's n = 10 at 80 % power, α = 0.05.
    assert stats.n_needed(1.0, 1.0) == 10
    # sd 0.05, target 0.02: normal approximation n ≈ (2.8016·0.05/0.02)² = 49.1; with t quantiles 52,
    # because at n = 51 the MDE is (t_{0.975,50} + t_{0.8,50})·0.05/√51 = 0.020006 > 0.02.
    assert stats.n_needed(0.05, 0.02) == 52
    assert (
        stats.detectable_effect(0.05 / math.sqrt(51), 50)
        > 0.02
        >= stats.detectable_effect(0.05 / math.sqrt(52), 51)
    )
    assert stats.n_needed(0.0, 0.02) == 2  # no spread: the fewest pairs that have a CI
    # Per-seed sd 0.03 measured on 100 samples whose paired sd is 0.3: all of it is sample noise
    # (0.03² = 0.3²/100), so 400 samples give sd 0.3/20 = 0.015 per seed, and n_needed(0.015, 0.02) seeds.
    assert stats.seeds_needed(0.03, 0.02, sample_sd=0.3, n_samples=100, new_samples=400) == stats.n_needed(
        0.015, 0.02
    )
    assert stats.seeds_needed(0.03, 0.02) == stats.n_needed(0.03, 0.02)
    assert stats.n_needed(0.3, 0.02) > 1000  # held-out samples needed for sample noise 0.3 alone
    with pytest.raises(ValueError):
        stats.n_needed(0.1, 0.0)


# ---- verdicts -------------------------------------------------------------------------------------------


def _rows(variant, values, metric="heldout/mean_reward", seeds=None):
    seeds = range(len(values)) if seeds is None else seeds
    return [{"variant": variant, "seed": k, "metrics": {metric: v}} for k, v in zip(seeds, values)]


def _judge(diffs, metric="heldout/mean_reward", sweep="theta_d"):
    base = [0.5, 0.52, 0.48, 0.51, 0.49][: len(diffs)]
    rows = _rows("a", [b + d for b, d in zip(base, diffs)], metric) + _rows("b", base, metric)
    (row,) = evaluate_claims({sweep: rows}, (Claim("a beats b", sweep, "a", ("b",), metric),))
    return row


def test_verdict_rules_on_crafted_sweeps():
    sup = _judge([0.1, 0.3, 0.2, 0.4, 0.0])  # the hand case above: CI [0.0037, 0.3963]
    assert sup["verdict"] == "supported" and sup["n_seeds"] == 5 and sup["ci_basis"] == "seeds"
    assert sup["delta"] == pytest.approx(0.2) and sup["ci_low"] == pytest.approx(0.00368, abs=1e-5)
    assert sup["required_mde"] == 0.02 and sup["power_required"]
    assert _judge([-0.1, -0.3, -0.2, -0.4, 0.0])["verdict"] == "contradicted"
    # sd 0.00158, se 0.000707: MDE = 3.71741·0.000707 = 0.00263 ≤ 0.02 → a powered null
    null = _judge([0.001, -0.001, 0.002, -0.002, 0.0])
    assert null["verdict"] == "no effect detected (MDE=0.00263)"
    # sd 0.0791, se 0.0354: MDE 0.131 > 0.02
    assert _judge([0.05, -0.05, 0.1, -0.1, 0.0])["verdict"] == "underpowered (MDE=0.131)"
    # Grounding: the 3-point target; MDE 0.0263 ≤ 0.03 but > 0.02.
    g = _judge([0.01, -0.01, 0.02, -0.02, 0.0], metric="heldout/grounding_success_rate")
    assert g["required_mde"] == 0.03 and g["verdict"] == "no effect detected (MDE=0.0263)"
    # A data family: judged against the same target but not held to it.
    assert not _judge([0.05, -0.05, 0.1, -0.1, 0.0], sweep="data_ratio")["power_required"]
    assert _judge([0.05, -0.05], metric="train/reward/total_mean")["verdict"].startswith("inconclusive (MDE=")
    assert _judge([0.05])["verdict"] == "not judged (1 seed, no per-sample results)"


def test_pairs_by_seed_and_counts_unpaired():
    metric = "heldout/mean_reward"
    # Seed means differ a lot between seeds but the paired differences are constant (+0.1): supported even
    # though the unpaired spread (0.2 per side) would call it noise. Seed 9 of a has no partner.
    rows = _rows("a", [0.3, 0.7, 0.5, 0.9], metric, seeds=[0, 1, 2, 9]) + _rows("b", [0.2, 0.6, 0.4], metric)
    rows[2]["metrics"][metric] = 0.51  # d = [0.1, 0.1, 0.11]
    (row, missing) = evaluate_claims({"s": rows}, (Claim("a beats b", "s", "a", ("b", "c"), metric),))
    assert row["n_seeds"] == 3 and row["unpaired_seeds"] == 1 and row["verdict"] == "supported"
    assert missing["verdict"] == "missing" and math.isnan(missing["delta"])
    md = claims_markdown([row, missing])
    assert "| n | Δ | 95 % CI | CI basis | MDE | required MDE | verdict |" in md
    assert "| 3 (+1 unpaired) | +0.1033 | [+0.0890, +0.1177] | seeds |" in md and "| missing |" in md


def _records(rewards, grounded, domain="gui"):
    return [
        {"key": ["src", "ep", i], "domain": domain, "reward": r, "type": 1.0, "grounding": g, "located": True}
        for i, (r, g) in enumerate(zip(rewards, grounded))
    ]


def test_one_seed_falls_back_to_a_labelled_per_sample_ci():
    metric = "heldout/mean_reward"
    ra, rb = [0.6, 0.8, 0.7, 0.9, 0.5], [0.5, 0.5, 0.5, 0.5, 0.5]  # per-sample d = [0.1, 0.3, 0.2, 0.4, 0.0]
    a = {"variant": "a", "seed": 0, "metrics": {metric: 0.7}, "records": _records(ra, [1, 1, 0, 1, 0])}
    b = {"variant": "b", "seed": 0, "metrics": {metric: 0.5}, "records": _records(rb, [0, 1, 0, 0, 0])}
    (row,) = evaluate_claims({"s": [a, b]}, (Claim("a beats b", "s", "a", ("b",), metric),))
    assert row["ci_basis"] == "samples (1 seed)" and row["n_seeds"] == 1
    assert row["ci_low"] == pytest.approx(0.00368, abs=1e-5) and row["verdict"] == "supported"
    assert row["sample_sd"] == pytest.approx(0.15811, abs=1e-5) and row["n_samples"] == 5
    assert sample_values(a["records"], "heldout/grounding_success_rate") == {
        json.dumps(["src", "ep", i]): float(g) for i, g in enumerate([1, 1, 0, 1, 0])
    }
    assert sample_values(a["records"], "heldout/mean_reward/embodied") == {}
    assert sample_values(a["records"], "train/reward/total_mean") is None


# ---- summary.json from a fake sweep root ----------------------------------------------------------------


def _write_run(root, sweep, variant, seed, heldout, overrides=None, extra=None, steps=None):
    wd = os.path.join(root, sweep, variant, f"seed_{seed}")
    os.makedirs(wd)
    res = {
        "variant": variant,
        "seed": seed,
        "overrides": overrides or {},
        "heldout": heldout,
        **(extra or {}),
    }
    with open(os.path.join(wd, "results.json"), "w") as f:
        json.dump(res, f)
    with open(os.path.join(wd, "metrics.jsonl"), "w") as f:
        for step, row in enumerate(steps or [{}], 1):
            f.write(json.dumps({"step": step, "reward/total": 0.1 * step, **row}) + "\n")


@pytest.mark.slow
def test_summary_json_schema_from_a_fake_root(tmp_path):
    root = str(tmp_path / "sweeps")
    gains = [0.10, 0.14, 0.12]  # after − before per seed: mean 0.12, sd 0.02, se 0.011547, CI ± 4.3027·se
    for k, gain in enumerate(gains):
        held = {"mean_reward": 0.6 + 0.01 * k, "grounding_success_rate": 0.3 + gain, "n": 90, "n/gui": 40}
        before = {"heldout_before": {"grounding_success_rate": 0.3}}
        _write_run(root, "reward_mode", "dense", k, held, {"reward.variant": "dense"}, before)
        sparse = {**held, "mean_reward": held["mean_reward"] - 0.05}
        _write_run(root, "reward_mode", "sparse", k, sparse, {"reward.variant": "sparse"})
        gate = [
            {"reward/depth_gate_blocked/embodied": x, "reward/depth_gate_blocked_share/embodied": 2 * x}
            for x in (0.1, 0.2 + 0.1 * k)
        ]
        _write_run(root, "theta_h", "theta_h_1", k, held, {"reward.theta_h": 1.0}, steps=gate)
        _write_run(root, "theta_h", "theta_h_0.1", k, held, {"reward.theta_h": 0.1})
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"base_grounding": {"gui": 0.45, "navigation": 0.41, "affordance": 0.5}}))
    out = build_report(root, str(tmp_path / "out"), ["heldout/mean_reward"], base_grounding=str(base))
    summary = json.load(open(out["summary_json"]))
    assert out["summary_json"] == str(tmp_path / "out" / "summary.json")
    assert set(summary) == {
        "baseline_grounding_gain",
        "heldout_samples",
        "base_grounding",
        "depth_gate_blocked_rate",
        "depth_gate_blocked_share",
        "claims",
        "notes",
    }
    g = summary["baseline_grounding_gain"]
    assert set(g) == {"mean", "ci_low", "ci_high", "n_seeds"} and g["n_seeds"] == 3
    assert g["mean"] == pytest.approx(0.12) and g["ci_low"] == pytest.approx(
        0.12 - 4.3027 * 0.011547, abs=1e-4
    )
    assert summary["heldout_samples"] == {"gui": 40, "navigation": None, "affordance": None}
    assert "heldout_samples" in summary["notes"]
    assert summary["base_grounding"] == {"gui": 0.45, "navigation": 0.41, "affordance": 0.5}
    # per-run step means 0.15, 0.2, 0.25 → 0.2
    assert summary["depth_gate_blocked_rate"] == pytest.approx(0.2)
    assert summary["depth_gate_blocked_share"] == pytest.approx(0.4)
    keys = {"claim", "family", "metric", "delta", "ci_low", "ci_high", "mde", "n_seeds", "verdict"}
    assert all(keys <= set(c) for c in summary["claims"])
    by = {(c["claim"], c["loser"]): c for c in summary["claims"]}
    dense = by[("dense beats sparse (Fig. 4c)", "sparse")]
    assert dense["family"] == "reward_mode" and dense["n_seeds"] == 3 and dense["verdict"] == "supported"
    assert dense["delta"] == pytest.approx(0.05) and dense["mde"] == pytest.approx(0.0, abs=1e-9)
    theta_h = by[("a strict θh = 0.1 m hurts (Table 12)", "theta_h_0.1")]
    assert theta_h["delta"] == pytest.approx(0.0) and theta_h["verdict"].startswith("no effect detected")
    missing = by[("θd = 200 px is the best of 100-400 (Table 11)", "theta_d_100")]
    assert missing["verdict"] == "missing" and missing["delta"] is None and missing["n_seeds"] == 0
    claims_md = open(out["claims_md"]).read()
    assert (
        "95 % CI" in claims_md
        and "MDE" in claims_md
        and "## The paper's claims" in open(out["report_md"]).read()
    )


@pytest.mark.slow
def test_summary_nulls_carry_their_reasons(tmp_path):
    root = str(tmp_path / "sweeps")
    _write_run(root, "reward_mode", "dense", 0, {"mean_reward": 0.6})
    out = build_report(root, str(tmp_path / "out"), ["heldout/mean_reward"])
    summary = json.load(open(out["summary_json"]))
    for key in (
        "baseline_grounding_gain",
        "base_grounding",
        "depth_gate_blocked_rate",
        "depth_gate_blocked_share",
    ):
        assert summary[key] is None and summary["notes"][key]
    assert summary["heldout_samples"] == {"gui": None, "navigation": None, "affordance": None}


def test_per_sample_records_are_read_from_the_run_or_its_twin(tmp_path):
    metric = "heldout/grounding_success_rate"
    rows = []
    for variant, grounded in (("a", [1, 1, 0, 1, 0]), ("b", [0, 1, 0, 0, 0])):  # d = [1, 0, 0, 1, 0]
        wd = tmp_path / variant
        (wd / "eval").mkdir(parents=True)
        (wd / "eval" / "heldout.json").write_text(json.dumps({"records": _records([0.5] * 5, grounded)}))
        rows.append(
            {"variant": variant, "seed": 0, "metrics": {metric: sum(grounded) / 5}, "workdir": str(wd)}
        )
    rows[1] = {**rows[1], "workdir": str(tmp_path / "elsewhere"), "reused_from": rows[1]["workdir"]}
    (row,) = evaluate_claims({"s": rows}, (Claim("a beats b", "s", "a", ("b",), metric),))
    # d mean 0.4, sd √(0.3) = 0.5477, se 0.2449, CI 0.4 ± 2.7764·0.2449 = [−0.280, 1.080]; MDE 0.911
    assert row["ci_basis"] == "samples (1 seed)" and row["delta"] == pytest.approx(0.4)
    assert row["ci_low"] == pytest.approx(-0.280, abs=1e-3) and row["verdict"] == "underpowered (MDE=0.911)"


def test_reward_slope_by_hand():
    from navimaster_jax.workflows.evidence import reward_slope

    # x = 0..3: x̄ = 1.5, Sxx = 5, ȳ = 4, slope = Σ(x−x̄)y / Sxx
    xs, ys = [0.0, 1.0, 2.0, 3.0], [2.0, 2.0, 4.0, 8.0]
    out = reward_slope(xs, ys)
    assert out["slope"] == pytest.approx(2.0)  # (−1.5·2 − 0.5·2 + 0.5·4 + 1.5·8) / 5 = 10 / 5
    # residuals: ŷ = ȳ + 2(x − 1.5) = (1, 3, 5, 7) → e = (1, −1, −1, 1), SSE = 4
    half = 4.302652729911275 * math.sqrt(4.0 / 2.0 / 5.0)  # t_{0.975, 2} · √(SSE/(n−2)/Sxx)
    assert (out["ci_low"], out["ci_high"]) == pytest.approx((2.0 - half, 2.0 + half))
    assert out["n"] == 4 and out["rising"] is False  # the interval reaches below 0
    flat = reward_slope([0.0, 1.0, 2.0, 3.0, 4.0], [1.0, 1.1, 1.2, 1.3, 1.4])
    assert flat["slope"] == pytest.approx(0.1) and flat["rising"] is True
    assert reward_slope([1.0, 1.0, 1.0], [0.0, 1.0, 2.0])["slope"] is None  # one x: no slope
    assert reward_slope([0.0, 1.0], [0.0, 1.0])["ci_low"] is None  # two points: no interval
    with pytest.raises(ValueError, match="3 steps but 2 rewards"):
        reward_slope([0.0, 1.0, 2.0], [0.0, 1.0])


def test_grounding_gain_pairs_located_samples(tmp_path):
    from navimaster_jax.workflows.evidence import grounding_gain, learning_evidence

    def rec(i, g, located=True):
        return {"key": ["src", f"ep{i}", 0], "grounding": g, "located": located}

    before = [rec(0, 0.0), rec(1, 0.5), rec(2, 0.0), rec(3, 0.0), rec(4, 0.9, located=False)]
    after = [rec(0, 0.3), rec(1, 0.0), rec(2, 0.2), rec(3, 0.0), rec(4, 0.0, located=False), rec(5, 1.0)]
    b, a = tmp_path / "before.json", tmp_path / "after.json"
    b.write_text(json.dumps({"records": before}))
    a.write_text(json.dumps({"records": after}))
    g = grounding_gain(str(b), str(a))
    # paired successes (R_G > 0) on keys 0..3: after − before = (1, −1, 1, 0) → mean 0.25, sd 0.957
    assert g["n"] == 4 and g["mean"] == pytest.approx(0.25)
    est = stats.estimate([1.0, -1.0, 1.0, 0.0])
    assert (g["ci_low"], g["ci_high"], g["mde"]) == pytest.approx((est.ci_low, est.ci_high, est.mde))
    m = tmp_path / "metrics.jsonl"
    m.write_text("".join(json.dumps({"step": s, "reward/total": 0.1 * s}) + "\n" for s in range(5)) + "\n")
    ev = learning_evidence(str(b), str(a), str(m))
    assert ev["train_reward_slope"]["slope"] == pytest.approx(0.1)
    assert "train_reward_slope" not in learning_evidence(str(b), str(a), str(tmp_path / "none.jsonl"))


def _write_records(path: str, rows: list[tuple[str, str, float, bool]]) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    records = [
        {"key": ["src", k, 0], "domain": "gui" if task == "gui" else "embodied", "task": task, "reward": 1.0,
         "type": 1.0, "grounding": g, "located": located}
        for k, task, g, located in rows
    ]  # fmt: skip
    with open(path, "w") as f:
        json.dump({"records": records}, f)


def test_gains_pair_each_run_with_its_start_model(tmp_path):
    from navimaster_jax.workflows.sweeps.gains import gains_markdown, run_gains
    from navimaster_jax.workflows.sweeps.report import collect_results

    root = str(tmp_path)
    keys = [("a", "gui"), ("b", "gui"), ("c", "affordance"), ("d", "affordance"), ("e", "navigation")]
    before = [0.0, 0.5, 0.0, 0.0, 0.2]  # success = grounding > 0: 0, 1, 0, 0, 1
    after = [0.3, 0.4, 0.1, 0.0, 0.0]  # 1, 1, 1, 0, 0
    _write_records(
        f"{root}/_prep/p1/eval/heldout_before.json", [(k, t, g, True) for (k, t), g in zip(keys, before)]
    )
    _write_records(
        f"{root}/_prep/p2/eval/heldout_before.json", [("z", "gui", 1.0, True)]
    )  # another held-out set
    wd = f"{root}/sw/v1/seed_0"
    _write_records(f"{wd}/eval/heldout.json", [(k, t, g, True) for (k, t), g in zip(keys, after)])
    with open(f"{wd}/results.json", "w") as f:
        json.dump({"variant": "v1", "overrides": {}}, f)
    with open(f"{wd}/metrics.jsonl", "w") as f:
        f.writelines(
            json.dumps({"step": s, "reward/total": 0.5 + 0.1 * s + 0.01 * (-1) ** s}) + "\n"
            for s in range(1, 6)
        )
    rows = run_gains(root, collect_results(root))
    assert len(rows) == 1
    g = rows[0]["gain"]
    assert g["all"]["n"] == 5 and g["all"]["mean"] == pytest.approx((1 + 0 + 1 + 0 - 1) / 5)
    assert g["gui"]["mean"] == pytest.approx(0.5) and g["gui"]["n"] == 2
    assert g["affordance"]["mean"] == pytest.approx(0.5) and g["navigation"]["mean"] == pytest.approx(-1.0)
    # diffs 1, 0, 1, 0, -1: mean 0.2, sd sqrt(0.7), se sqrt(0.14); t(0.975, 4) = 2.776
    assert g["all"]["ci_low"] == pytest.approx(0.2 - 2.776445 * math.sqrt(0.14), abs=1e-5)
    assert rows[0]["slope"]["slope"] == pytest.approx(0.1, abs=0.01) and rows[0]["slope"]["rising"]
    md = gains_markdown(rows)
    assert "| sw | v1 | 0 | 5 | +0.200 (" in md
    assert gains_markdown([]) == ""


def test_the_online_claims_are_judged_closed_loop_too():
    """The shipped online claims include the issue's closed-loop metrics (the family's evaluator writes them
    as eval/<suite>/<metric>, in percent): paired over seeds like any metric."""
    from navimaster_jax.workflows.sweeps.claims import CLAIMS

    metric = "eval/objectnav/SR"
    ours = [c for c in CLAIMS if c.sweep == "online" and c.metric == metric]
    assert {c.losers for c in ours} == {("offline",), ("online_episode", "online_step")}
    assert {c.metric for c in CLAIMS if c.sweep == "online"} >= {
        "eval/objectnav/SPL", "eval/gui_sim_loop/SR", "heldout/mean_reward"
    }  # fmt: skip
    rows = _rows("online_gigpo", [20.0, 15.0, 25.0], metric) + _rows("offline", [10.0, 10.0, 12.5], metric)
    (row,) = evaluate_claims({"online": rows}, [c for c in ours if c.losers == ("offline",)])
    assert row["delta"] == pytest.approx(27.5 / 3) and row["n_seeds"] == 3 and row["ci_basis"] == "seeds"


def test_every_claim_names_a_shipped_family_and_its_variants():
    """A claim whose sweep or variant name is misspelt would read "missing" forever: each must match a
    `sweep_<name>` family of configs/sweeps.py and the variant names that family adds."""
    import importlib.util

    from navimaster_jax.workflows.sweeps.claims import CLAIMS

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = importlib.util.spec_from_file_location("sweeps_cfg", os.path.join(root, "configs", "sweeps.py"))
    sweeps = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweeps)
    families: dict[str, set[str]] = {}
    for c in CLAIMS:
        if c.sweep not in families:
            fn = getattr(sweeps, f"sweep_{c.sweep}", None)
            assert fn is not None, f"claim {c.text!r}: no family sweep_{c.sweep} in configs/sweeps.py"
            names: set[str] = set()
            fn(lambda name, _names=names, **_: _names.add(name))
            families[c.sweep] = names
        missing = {c.winner, *c.losers} - families[c.sweep]
        assert not missing, f"claim {c.text!r}: {sorted(missing)} not variants of {c.sweep}"
    assert {"reward_zoo", "objective"} <= set(families)


def test_breakdowns_pair_the_claims_variants_on_each_domain_metric():
    """Hand case: a − b on GUI grounding = 0.1, 0.3, 0.2, 0.4, 0.0 over 5 seeds (the verdict test's case:
    mean 0.2, CI [0.0037, 0.3963], so it excludes 0); on affordance a − b = ±0.01 alternating (CI spans 0);
    a metric neither side has gives no row, a pair without runs no table."""
    from navimaster_jax.workflows.sweeps.breakdowns import breakdown_rows, breakdowns_markdown, claim_pairs

    gui, aff = "heldout/grounding_success_rate/gui", "heldout/grounding_success_rate/affordance"
    base = [0.5, 0.52, 0.48, 0.51, 0.49]
    rows = []
    for k, (b, d) in enumerate(zip(base, [0.1, 0.3, 0.2, 0.4, 0.0])):
        e = 0.01 if k % 2 else -0.01
        rows.append({"variant": "a", "seed": k, "metrics": {gui: b + d, aff: 0.3 + e}})
        rows.append({"variant": "b", "seed": k, "metrics": {gui: b, aff: 0.3}})
    claims = (
        Claim("a beats b", "fam", "a", ("b", "c"), "heldout/mean_reward"),
        Claim("a beats b on grounding", "fam", "a", ("b",), "heldout/grounding_success_rate"),
    )
    assert claim_pairs(claims) == [("fam", "a", "b"), ("fam", "a", "c")]
    out = breakdown_rows({"fam": rows}, claims)
    assert [r["metric"] for r in out] == [gui, aff]  # no "c" runs, no other metrics
    g, a = out
    assert g["delta"] == pytest.approx(0.2) and g["ci_low"] == pytest.approx(0.00368, abs=1e-5)
    assert g["excludes_zero"] and g["n_seeds"] == 5 and g["ci_basis"] == "seeds"
    assert a["delta"] == pytest.approx(-0.002) and a["ci_low"] < 0 < a["ci_high"] and not a["excludes_zero"]
    md = breakdowns_markdown(out)
    assert "### fam: a − b" in md and "| grounding success, GUI | 5 | +0.2000 * |" in md
    assert "| grounding success, affordance | 5 | -0.0020 | [" in md
    assert breakdowns_markdown([]) == ""


def test_a_family_report_holds_that_family_and_its_claims_only(tmp_path):
    root = str(tmp_path / "sweeps")
    for k in range(2):
        held = {"mean_reward": 0.6 + 0.01 * k, "grounding_success_rate": 0.3, "n": 90}
        _write_run(root, "reward_mode", "dense", k, held, {"reward.variant": "dense"})
        _write_run(root, "theta_h", "theta_h_1", k, held, {"reward.theta_h": 1.0})
        _write_run(root, "theta_h", "theta_h_0.1", k, held, {"reward.theta_h": 0.1})
    out = build_report(root, str(tmp_path / "out"), ["heldout/mean_reward"], only=["theta_h"])
    assert list(out["sweeps"]) == ["theta_h"]
    assert {r["sweep"] for r in out["claims"]} == {"theta_h"} and len(out["claims"]) == 2
    assert "reward_mode" not in open(out["report_md"]).read()
    assert not os.path.exists(tmp_path / "out" / "reward_mode.csv")
    with pytest.raises(
        ValueError, match=r"no finished runs for \['theta_d'\]; root has \['reward_mode', 'theta_h'\]"
    ):
        build_report(root, str(tmp_path / "out2"), only=["theta_h", "theta_d"])
