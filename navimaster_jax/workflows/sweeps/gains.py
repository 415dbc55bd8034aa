"""Every sweep run's change over the model it started from (report.md "Gains over the start model").

A run of a preparation that evaluated its start model (runner.heldout_start: ROOT/_prep/<fp>/eval/
heldout_before.json) is paired with it sample by sample (evidence.grounding_gain): held-out grounding
success after − before, overall and per task family (gui, navigation, affordance), each with its 95 %
interval over the held-out samples of that one run (sample noise only, not seed noise), and the training
reward's least-squares slope with its interval (evidence.reward_slope). The start model's evaluation is the
one whose records hold exactly the run's held-out samples.
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

from navimaster_jax.workflows.evidence import grounding_gain, reward_slope, train_rewards
from navimaster_jax.workflows.sweeps.claims import HELDOUT_RECORDS

FAMILIES = ("gui", "navigation", "affordance")


def _keys(path: str) -> frozenset[str]:
    with open(path) as f:
        return frozenset(json.dumps(r["key"]) for r in json.load(f).get("records") or [])


def run_gains(root: str, sweeps: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """[{sweep, variant, seed, gain: {all, gui, navigation, affordance}, slope}] for the runs whose start
    model was evaluated on their held-out samples (module docstring); runs without one are left out."""
    starts = {
        p: _keys(p)
        for p in sorted(glob.glob(os.path.join(root, "_prep", "*", "eval", "heldout_before.json")))
    }
    out = []
    for sweep, rows in sweeps.items():
        for row in rows:
            workdir = row.get("reused_from") or row["workdir"]
            after = os.path.join(workdir, HELDOUT_RECORDS)
            if not os.path.isfile(after):
                continue
            keys = _keys(after)
            before = next((p for p, k in starts.items() if k == keys), None)
            if before is None:
                continue
            gain = {"all": grounding_gain(before, after)}
            gain.update({f: grounding_gain(before, after, task=f) for f in FAMILIES})
            metrics = os.path.join(workdir, "metrics.jsonl")
            slope = reward_slope(*train_rewards(metrics)) if os.path.isfile(metrics) else None
            out.append(
                {"sweep": sweep, "variant": row["variant"], "seed": row["seed"], "gain": gain, "slope": slope}
            )
    return out


def _ci(g: Mapping[str, Any] | None, spec: str = "+.3f") -> str:
    if not g or g.get("mean") is None:
        return "–"
    if g.get("ci_low") is None:
        return format(g["mean"], spec)
    return f"{g['mean']:{spec}} ({g['ci_low']:{spec}} … {g['ci_high']:{spec}})"


def gains_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The gains table; an empty string when no run has a start-model evaluation."""
    if not rows:
        return ""
    lines = [
        "## Gains over the start model",
        "",
        "Held-out grounding success after − before, paired over each run's own held-out samples (95 % CI over "
        "samples: sample noise, not seed noise), and the training reward's slope per step (95 % t-interval). "
        "navimaster_jax/workflows/sweeps/gains.py.",
        "",
        "| sweep | variant | seed | n | grounding gain | gui | navigation | affordance | reward slope / step |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        g, s = r["gain"], r["slope"] or {}
        slope = "–" if s.get("slope") is None else _ci({"mean": s["slope"], **s}, "+.1e")
        lines.append(
            f"| {r['sweep']} | {r['variant']} | {r['seed']} | {g['all']['n']} | {_ci(g['all'])} | "
            f"{_ci(g['gui'])} | {_ci(g['navigation'])} | {_ci(g['affordance'])} | {slope} |"
        )
    return "\n".join(lines) + "\n"
