"""The sweep report: tables (CSV, Markdown) and plots (PNG) rebuilt from the sweep directories alone.

`build_report(root, out_dir)` reads every ROOT/<sweep>/<variant>/seed_<k>/results.json (finished runs
only) and each run's metrics.jsonl, and writes into out_dir (default ROOT/report):

  <sweep>.csv                      every metric: mean, std, min, max and n over seeds, one row per variant
  <sweep>.md, report.md            the headline metrics as "mean ± std (n)"; report.md holds every sweep
  <sweep>_reward_curves.png        reward/total vs optimizer step per variant (mean over seeds, min–max band),
                                   like the paper's Fig. 4(d)
  <sweep>_vs_<field>.png           headline metrics vs the swept field when its values are numbers or
                                   GUI:embodied ratios (x = GUI share), e.g. vs theta_d, vs mix_ratio;
  <sweep>_metrics.png              otherwise the metrics per variant (categorical x)
  claims.md                        the paper's claims judged on these sweeps by paired differences with a
                                   95 % CI and MDE (sweeps/claims.py, stats.py), also at the top of report.md
  breakdowns.md                    the claims' pairs on the per-domain held-out metrics (sweeps/breakdowns.py)
  summary.json                     the headline numbers and every claim's verdict (sweeps/summary.py)

Spread: std is the sample standard deviation over seeds (ddof = 1; 0 for one seed); min–max is in the CSV.
Metric names: "eval/<suite>/<protocol>/<metric>" from the evaluator, "heldout/<metric>" from the stand-in
pipeline's greedy held-out evaluation, "train/<metric>" from the last metrics.jsonl row.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

from navimaster_jax.workflows.sweeps.runner import RESULTS
from navimaster_jax.workflows.sweeps.runs import family_dirs

HEADLINE_SUFFIXES = ("/SR", "/GR", "/SPL", "/SR_habitat", "heldout/mean_reward", "train/reward/total")
_SKIP_KEYS = {"n", "alignment", "timing_s", "seconds", "skipped", "agent", "protocols", "suites", "counts"}


def flatten_results(results: Mapping[str, Any]) -> dict[str, float]:
    """The numeric metrics of one run's results.json under "train/…", "eval/…", "heldout/…" names."""
    out: dict[str, float] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, Mapping):
            for k, v in node.items():
                if k not in _SKIP_KEYS:
                    walk(f"{prefix}/{k}", v)
        elif isinstance(node, bool):
            return
        elif isinstance(node, int | float) and math.isfinite(node):
            out[prefix] = float(node)

    walk("train", {k: v for k, v in (results.get("train") or {}).items() if k != "logged_steps"})
    walk("eval", results.get("eval") or {})
    walk("heldout", results.get("heldout") or {})
    return out


def _variant_order(sweep_dir: str) -> tuple[list[str], dict[str, dict[str, Any]]]:
    names = sorted(
        d
        for d in os.listdir(sweep_dir)
        if not d.startswith(("_", ".")) and os.path.isdir(os.path.join(sweep_dir, d)) and d != "report"
    )
    overrides: dict[str, dict[str, Any]] = {}
    meta = os.path.join(sweep_dir, "sweep.json")
    if os.path.isfile(meta):
        with open(meta) as f:
            listed = json.load(f).get("variants", [])
        overrides = {v["name"]: v.get("overrides", {}) for v in listed}
        names = [v["name"] for v in listed if v["name"] in names] + [n for n in names if n not in overrides]
    return names, overrides


def collect_results(root: str) -> dict[str, list[dict[str, Any]]]:
    """Every finished run under root, by sweep: [{"variant", "seed", "overrides", "metrics", "workdir",
    "results" (the raw results.json), "reused_from"}]."""
    if not os.path.isdir(root):
        raise FileNotFoundError(f"--root: sweep root not found: {root}")
    sweeps: dict[str, list[dict[str, Any]]] = {}
    for sweep in family_dirs(root):
        sweep_dir = os.path.join(root, sweep)
        names, overrides = _variant_order(sweep_dir)
        rows = []
        for name in names:
            vdir = os.path.join(sweep_dir, name)
            seeds = sorted(
                (d for d in os.listdir(vdir) if d.startswith("seed_") and d[5:].isdigit()),
                key=lambda d: int(d[5:]),
            )
            for sd in seeds:
                path = os.path.join(vdir, sd, RESULTS)
                if not os.path.isfile(path):
                    continue
                with open(path) as f:
                    res = json.load(f)
                rows.append(
                    {
                        "variant": name,
                        "seed": int(sd[5:]),
                        "workdir": os.path.join(vdir, sd),
                        "overrides": res.get("overrides", overrides.get(name, {})),
                        "metrics": flatten_results(res),
                        "results": res,
                        "reused_from": res.get("reused_from"),
                    }
                )
        if rows:
            sweeps[sweep] = rows
    return sweeps


def _stats(values: Sequence[float]) -> dict[str, float]:
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return {"mean": mean, "std": std, "min": min(values), "max": max(values), "n": n}


def aggregate(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[str], dict[str, dict[str, dict]]]:
    """Per variant and metric: mean, std (ddof 1), min, max, n over seeds.

    Returns:
      (variants in order, metric names sorted, {variant: {metric: stats}}).
    """
    variants: list[str] = []
    values: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        if r["variant"] not in values:
            variants.append(r["variant"])
            values[r["variant"]] = {}
        for k, v in r["metrics"].items():
            values[r["variant"]].setdefault(k, []).append(v)
    metrics = sorted({k for per in values.values() for k in per})
    table = {v: {k: _stats(vals) for k, vals in per.items()} for v, per in values.items()}
    return variants, metrics, table


def headline(metrics: Sequence[str], wanted: Sequence[str] | None = None) -> list[str]:
    """The metrics shown in Markdown and plots: `wanted` if given, else SR/GR/SPL-like and reward ones."""
    if wanted:
        return [m for m in wanted if m in metrics]
    picked = [m for m in metrics if m.endswith(HEADLINE_SUFFIXES) and "/per_type/" not in m]
    return picked or list(metrics)


def write_csv(
    path: str, variants: Sequence[str], metrics: Sequence[str], table: Mapping[str, Mapping]
) -> None:
    """One row per variant, columns <metric>_{mean,std,min,max,n}."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant"] + [f"{m}_{s}" for m in metrics for s in ("mean", "std", "min", "max", "n")])
        for v in variants:
            row = [v]
            for m in metrics:
                st = table[v].get(m)
                row += (
                    ["", "", "", "", 0]
                    if st is None
                    else [f"{st[s]:.6g}" for s in ("mean", "std", "min", "max")] + [st["n"]]
                )
            w.writerow(row)


def markdown_table(
    sweep: str,
    variants: Sequence[str],
    metrics: Sequence[str],
    table: Mapping[str, Mapping],
    overrides: Mapping[str, Mapping[str, Any]],
) -> str:
    """The headline metrics as a Markdown table, "mean ± std (n)" per cell."""
    lines = [
        f"## {sweep}",
        "",
        "mean ± std over seeds (sample std, ddof = 1; 0 with one seed), n = seeds",
        "",
        "| variant | overrides | " + " | ".join(metrics) + " |",
        "|" + " --- |" * (len(metrics) + 2),
    ]
    for v in variants:
        ov = ", ".join(f"{k}={_short(x)}" for k, x in (overrides.get(v) or {}).items())
        cells = []
        for m in metrics:
            st = table[v].get(m)
            cells.append("-" if st is None else f"{st['mean']:.3g} ± {st['std']:.2g} ({st['n']})")
        lines.append(f"| {v} | {ov} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _short(x: Any) -> str:
    return (
        ",".join(f"{y:g}" if isinstance(y, float) else str(y) for y in x)
        if isinstance(x, list | tuple)
        else (f"{x:g}" if isinstance(x, float) else str(x))
    )


def axis_of(
    overrides: Mapping[str, Mapping[str, Any]], variants: Sequence[str]
) -> tuple[str, list[float]] | None:
    """The swept field and its numeric x per variant, when one field varies and every value is a number
    or a "GUI:embodied" ratio (x = GUI share); None otherwise (a categorical sweep)."""
    keys = {k for v in variants for k in (overrides.get(v) or {})}
    varying = [
        k for k in sorted(keys) if len({json.dumps(overrides.get(v, {}).get(k)) for v in variants}) > 1
    ]
    if len(varying) != 1:
        return None
    key, xs = varying[0], []
    for v in variants:
        x = (overrides.get(v) or {}).get(key)
        if isinstance(x, bool) or x is None:
            return None
        if isinstance(x, int | float):
            xs.append(float(x))
        elif isinstance(x, str) and x.count(":") == 1:
            try:
                gui, emb = (float(p) for p in x.split(":"))
            except ValueError:
                return None
            xs.append(gui / (gui + emb))
        else:
            return None
    if min(xs) < 0 or len(set(xs)) != len(xs):
        return None  # e.g. θh "off" = −1: no meaningful numeric axis
    return key, xs


SMOOTH = 5  # trailing moving-average window of the reward curves (steps)


def moving_average(values: Sequence[float], window: int) -> list[float]:
    """Trailing mean over the last `window` values (fewer at the start)."""
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def _reward_curves(rows: Sequence[Mapping[str, Any]], variants: Sequence[str], key: str = "reward/total"):
    from navimaster_jax.train.logger import read_metrics

    curves = {}
    for v in variants:
        per_step: dict[int, list[float]] = {}
        for r in rows:
            if r["variant"] != v:
                continue
            for m in read_metrics(r["workdir"]):
                if isinstance(m.get(key), int | float) and math.isfinite(m[key]):
                    per_step.setdefault(int(m["step"]), []).append(float(m[key]))
        if per_step:
            steps = sorted(per_step)
            curves[v] = (
                steps,
                [sum(per_step[s]) / len(per_step[s]) for s in steps],
                [min(per_step[s]) for s in steps],
                [max(per_step[s]) for s in steps],
            )
    return curves


def plot_sweep(
    out_dir: str,
    sweep: str,
    rows: Sequence[Mapping[str, Any]],
    variants: Sequence[str],
    metrics: Sequence[str],
    table: Mapping[str, Mapping],
    overrides: Mapping[str, Mapping],
) -> list[str]:
    """Writes the sweep's PNGs (Agg backend); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    curves = _reward_curves(rows, variants)
    if curves:
        fig, ax = plt.subplots(figsize=(6, 4))
        # Every variant of a seed draws the same prompts at each step, so the raw curves share the batch-to-
        # batch swings; the moving average shows the trend, the faint line the raw seed mean.
        for v, (steps, mean, lo, hi) in curves.items():
            (line,) = ax.plot(steps, moving_average(mean, SMOOTH), label=v)
            ax.plot(steps, mean, color=line.get_color(), alpha=0.25, linewidth=0.8)
            ax.fill_between(
                steps,
                moving_average(lo, SMOOTH),
                moving_average(hi, SMOOTH),
                color=line.get_color(),
                alpha=0.15,
            )
        ax.set(
            xlabel="optimizer step",
            ylabel=f"reward/total, {SMOOTH}-step moving average\n(mean over seeds, min–max band)",
            title=f"{sweep}: training reward curves (each under its own reward)",
        )
        ax.legend(fontsize=8)
        fig.tight_layout()
        paths.append(os.path.join(out_dir, f"{sweep}_reward_curves.png"))
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)

    shown = list(metrics)[:6]
    if shown:
        axis = axis_of(overrides, variants)
        xs = axis[1] if axis else list(range(len(variants)))
        cols = min(3, len(shown))
        rows_n = math.ceil(len(shown) / cols)
        fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.4 * rows_n), squeeze=False)
        for ax, m in zip(axes.flat, shown):
            pts = [(x, table[v][m]) for x, v in zip(xs, variants) if m in table[v]]
            order = sorted(range(len(pts)), key=lambda i: pts[i][0])
            ax.errorbar(
                [pts[i][0] for i in order],
                [pts[i][1]["mean"] for i in order],
                yerr=[pts[i][1]["std"] for i in order],
                marker="o",
                capsize=3,
            )
            ax.set_xticks(xs)
            ax.set_xticklabels(variants, rotation=30, ha="right", fontsize=7)
            ax.set_title(m, fontsize=8)
            if axis:
                ax.set_xlabel(axis[0] + (" (GUI share)" if axis[0].endswith("mix_ratio") else ""), fontsize=8)
        for ax in list(axes.flat)[len(shown) :]:
            ax.axis("off")
        field = axis[0] if axis else None
        fig.suptitle(
            f"{sweep}: metrics vs {field}" if field else f"{sweep}: metrics per variant (mean ± std)",
            fontsize=10,
        )
        fig.tight_layout()
        name = f"{sweep}_vs_{field.split('.')[-1]}.png" if field else f"{sweep}_metrics.png"
        paths.append(os.path.join(out_dir, name))
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    return paths


def build_report(
    root: str,
    out_dir: str | None = None,
    metrics: Sequence[str] | None = None,
    base_grounding: str | None = None,
    only: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Tables and plots of every sweep under root (or of the `only` ones, with their claims alone).

    Args:
      root: the sweep root (as given to experiments/sweep.py).
      out_dir: where to write (default root/report).
      metrics: headline metric names for Markdown and plots (default: SR/GR/SPL and reward metrics).
      base_grounding: a JSON file with the base model's held-out grounding per domain family, for
        summary.json (summary.build_summary); None: null there.
      only: sweep names to report (a family's own report: its tables, plots, claims and gains only);
        None = every sweep under root.

    Returns:
      {"out_dir", "sweeps": {sweep: {"variants", "csv", "md", "png": [...]}}, "claims", "claims_md",
      "breakdowns_md" and "gains_md" (when there is something to write), "summary_json", "report_md"}.

    Raises:
      FileNotFoundError: root missing; ValueError: no finished run under root, or an `only` name without
        finished runs there.
    """
    sweeps = collect_results(root)
    if not sweeps:
        raise ValueError(f"--root={root}: no finished run (no <sweep>/<variant>/seed_<k>/{RESULTS})")
    if only is not None:
        unknown = [n for n in only if n not in sweeps]
        if unknown or not only:
            raise ValueError(
                f"--sweeps={','.join(only)}: no finished runs for {unknown}; root has {sorted(sweeps)}"
            )
        sweeps = {n: sweeps[n] for n in only}
    out_dir = out_dir or os.path.join(root, "report")
    os.makedirs(out_dir, exist_ok=True)
    summary: dict[str, Any] = {"out_dir": out_dir, "sweeps": {}}
    md_all = ["# Sweep report", "", f"root: `{os.path.abspath(root)}`", ""]
    for sweep, rows in sweeps.items():
        variants, names, table = aggregate(rows)
        overrides = {r["variant"]: r["overrides"] for r in rows}
        shown = headline(names, metrics)
        csv_path, md_path = os.path.join(out_dir, f"{sweep}.csv"), os.path.join(out_dir, f"{sweep}.md")
        write_csv(csv_path, variants, names, table)
        md = markdown_table(sweep, variants, shown, table, overrides)
        with open(md_path, "w") as f:
            f.write(md)
        pngs = plot_sweep(out_dir, sweep, rows, variants, shown, table, overrides)
        md_all += [md] + [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in pngs] + [""]
        summary["sweeps"][sweep] = {"variants": variants, "csv": csv_path, "md": md_path, "png": pngs}
    from navimaster_jax.workflows.sweeps.claims import CLAIMS, claims_markdown, evaluate_claims
    from navimaster_jax.workflows.sweeps.summary import build_summary, write_summary

    claims = CLAIMS if only is None else tuple(c for c in CLAIMS if c.sweep in sweeps)
    summary["claims"] = evaluate_claims(sweeps, claims)
    claims_md = claims_markdown(summary["claims"])
    summary["claims_md"] = os.path.join(out_dir, "claims.md")
    with open(summary["claims_md"], "w") as f:
        f.write(claims_md)
    md_all[4:4] = [claims_md]
    from navimaster_jax.workflows.sweeps.breakdowns import breakdown_rows, breakdowns_markdown

    breakdowns_md = breakdowns_markdown(breakdown_rows(sweeps, claims))
    if breakdowns_md:
        summary["breakdowns_md"] = os.path.join(out_dir, "breakdowns.md")
        with open(summary["breakdowns_md"], "w") as f:
            f.write(breakdowns_md)
    from navimaster_jax.workflows.sweeps.gains import gains_markdown, run_gains

    gains_md = gains_markdown(run_gains(root, sweeps))
    if gains_md:
        summary["gains_md"] = os.path.join(out_dir, "gains.md")
        with open(summary["gains_md"], "w") as f:
            f.write(gains_md)
        md_all[5:5] = [gains_md]
    if breakdowns_md:  # after the claims and the gains: the detail behind the claims' verdicts
        md_all.insert(6 if gains_md else 5, breakdowns_md)
    summary["summary_json"] = os.path.join(out_dir, "summary.json")
    write_summary(summary["summary_json"], build_summary(sweeps, summary["claims"], base_grounding))
    summary["report_md"] = os.path.join(out_dir, "report.md")
    with open(summary["report_md"], "w") as f:
        f.write("\n".join(md_all))
    return summary
