r"""Tables (CSV, Markdown) and plots (PNG) of every sweep under a root, from its run directories alone.

  python experiments/sweep_report.py --root=runs/sweeps [--out=runs/sweeps/report] \
      [--metrics=eval/gui_sim/navimaster/SR,heldout/mean_reward] [--base=runs/base/results.json] \
      [--sweeps=reward_zoo]   # one family's own report

Writes OUT/<sweep>.csv (mean, std, min, max, n over seeds of every metric), OUT/<sweep>.md and OUT/report.md
(headline metrics, mean ± sample std), OUT/<sweep>_reward_curves.png and OUT/<sweep>_vs_<field>.png or
OUT/<sweep>_metrics.png (navimaster_jax/workflows/sweeps/report.py), OUT/claims.md (every claim's paired Δ
with its 95 % CI, MDE and verdict: sweeps/claims.py, stats.py) and OUT/summary.json (sweeps/summary.py).
"""

import sys

from absl import app, flags

from navimaster_jax.workflows.sweeps import build_report

_ROOT = flags.DEFINE_string(
    "root", None, "Sweep root directory (as given to experiments/sweep.py).", required=True
)
_OUT = flags.DEFINE_string("out", None, "Output directory (default ROOT/report).")
_METRICS = flags.DEFINE_list(
    "metrics", [], "Headline metrics for Markdown and plots (default SR/GR/SPL/reward)."
)
_SWEEPS = flags.DEFINE_list(
    "sweeps",
    None,
    "Only these sweeps (a family's own report: its tables, plots, claims and gains); default every sweep.",
)
_BASE = flags.DEFINE_string(
    "base",
    None,
    "JSON with the base model's held-out grounding success per domain family (gui, navigation, affordance) "
    "for summary.json; absent or missing file: base_grounding is null there.",
)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    try:
        out = build_report(_ROOT.value, _OUT.value, _METRICS.value or None, _BASE.value, _SWEEPS.value)
    except (FileNotFoundError, ValueError) as e:
        sys.exit(f"error: {e}")
    for sweep, s in out["sweeps"].items():
        print(f"{sweep}: {len(s['variants'])} variants -> {s['csv']}, {s['md']}, {len(s['png'])} PNGs")
    print(f"claims: {out['claims_md']}\nsummary: {out['summary_json']}\nreport: {out['report_md']}")


if __name__ == "__main__":
    app.run(main)
