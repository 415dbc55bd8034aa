"""Held-out reward metrics: one answer per held-out sample from any Agent, scored with the training reward.

Flow: ``agent.act(queries) -> [Response(text, scale_xy)]`` (eval/agents.py; the model answers in pixels of
the image it was shown) → parse → points mapped back to the ORIGINAL frame (``actions.in_original_frame``,
DESIGN.md "one coordinate frame") → ``encode_batch`` against each sample's ground truth, image size and
depth → ``compute_rewards`` (the paper's dense reward by default) → metrics.

Metrics (overall and per domain, ``<name>`` and ``<name>/gui``, ``<name>/embodied``):

* ``mean_reward``: mean R = λ1·R_F + λ2·R_T + λ3·R_G;
* ``format_rate`` / ``parse_failure_rate``: share of responses that parse (ParseStatus.OK) / do not;
* ``type_accuracy``: share with the ground-truth action type (R_T = 1);
* ``grounding_success_rate``: over samples whose ground truth is located (click, long_press, moveto,
  input_text with a point, scroll with start/end), the share with R_G > 0, i.e. the right type, inside
  the image, d < θd and the depth gate passed;
* ``step_success_rate``: over all samples, the right type and R_G > 0 (argument-free types earn R_G = 1
  on a type match, so this is the step accuracy);
* ``mean_distance``: mean pixel distance (original frame) where a distance was measured;
* ``n``: samples evaluated; ``parse/<status>``: counts of each failure status.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from navimaster_jax.actions import Action, ActionType, Domain, ParseStatus, in_original_frame, parse_response
from navimaster_jax.data.samples import Sample
from navimaster_jax.eval.agents import Agent, Query, Response
from navimaster_jax.eval.predictions import collect_responses
from navimaster_jax.rewards import RewardConfig, RewardTarget, encode_batch, score_rollouts

__all__ = ["SAMPLED_ROWS", "ScoredSample", "evaluate_heldout", "is_located", "score", "summarize", "table"]

_LOCATED = (ActionType.CLICK, ActionType.LONG_PRESS, ActionType.MOVETO)


def is_located(action: Action) -> bool:
    """Whether the ground truth names a location that grounding is measured against."""
    if action.type in _LOCATED:
        return True
    if action.type is ActionType.INPUT_TEXT:
        return action.point is not None
    return action.type is ActionType.SCROLL and action.point is not None


class ScoredSample(NamedTuple):
    """Per-sample evaluation record."""

    key: tuple[str, str, int]
    domain: Domain
    text: str
    status: ParseStatus
    reward: float
    format: float
    type: float
    grounding: float
    distance: float | None  # pixels, original frame, when measured
    located: bool


def score(
    samples: Sequence[Sample], responses: Sequence[Response], reward: RewardConfig
) -> list[ScoredSample]:
    """Scores one response per sample.

    Args:
      samples: held-out samples (ground truth in original-frame pixels).
      responses: one per sample, same order.
      reward: the reward configuration (θd etc. in original-frame pixels).

    Returns:
      One ScoredSample per sample.
    """
    if len(samples) != len(responses):
        raise ValueError(f"{len(samples)} samples but {len(responses)} responses")
    if not samples:
        return []
    parsed = [[in_original_frame(parse_response(r.text), r.scale_xy)] for r in responses]
    targets = [RewardTarget.of(s) for s in samples]
    inputs = encode_batch(parsed, targets, group_size=1)
    total, comp = score_rollouts(
        inputs,
        reward,
        texts=[[r.text] for r in responses],
        targets=targets,
        scales=[r.scale_xy for r in responses],
    )
    total, comp = np.asarray(total)[:, 0], {k: np.asarray(v)[:, 0] for k, v in comp.items()}
    out = []
    for i, s in enumerate(samples):
        measured = comp["measured"][i] > 0
        out.append(
            ScoredSample(
                s.key,
                s.domain,
                responses[i].text,
                parsed[i][0].status,
                float(total[i]),
                float(comp["format"][i]),
                float(comp["type"][i]),
                float(comp["grounding"][i]),
                float(comp["distance"][i]) if measured else None,
                is_located(s.action),
            )
        )
    return out


def summarize(records: Sequence[ScoredSample]) -> dict[str, float]:
    """Flat metrics (module docstring) overall and per domain present in the records."""
    out: dict[str, float] = {}
    groups = [("", list(records))] + [
        (f"/{d.name.lower()}", [r for r in records if r.domain == d]) for d in Domain
    ]
    for suffix, rs in groups:
        if not rs and suffix:
            continue
        n = len(rs)
        out[f"n{suffix}"] = n
        if not n:
            continue
        ok = [r.status == ParseStatus.OK for r in rs]
        out[f"mean_reward{suffix}"] = float(np.mean([r.reward for r in rs]))
        out[f"format_rate{suffix}"] = float(np.mean(ok))
        out[f"parse_failure_rate{suffix}"] = 1.0 - out[f"format_rate{suffix}"]
        out[f"type_accuracy{suffix}"] = float(np.mean([r.type for r in rs]))
        out[f"step_success_rate{suffix}"] = float(np.mean([r.type > 0 and r.grounding > 0 for r in rs]))
        located = [r for r in rs if r.located]
        if located:
            out[f"grounding_success_rate{suffix}"] = float(np.mean([r.grounding > 0 for r in located]))
        dists = [r.distance for r in rs if r.distance is not None]
        if dists:
            out[f"mean_distance{suffix}"] = float(np.mean(dists))
    for status, count in Counter(r.status for r in records if r.status != ParseStatus.OK).items():
        out[f"parse/{status.name.lower()}"] = count
    return out


def evaluate_heldout(
    samples: Sequence[Sample], agent: Agent, reward: RewardConfig, *, repeats: int = 1, progress: bool = False
) -> tuple[dict[str, float], list[ScoredSample]]:
    """Asks `agent` for every sample (`repeats` answers each) and summarizes.

    All queries go to the agent in one call, so a PolicyAgent groups them by image shape and prompt kind
    into fixed-size sampler batches itself.

    Args:
      samples: held-out samples.
      agent: any Agent (a PolicyAgent greedy for the reported numbers, sampling for `sampled/…`).
      reward: reward configuration.
      repeats: answers per sample (sampled decoding: k draws, each scored).
      progress: show a progress bar.

    Returns:
      (metrics, per-sample records, `repeats` consecutive records per sample).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    queries = [Query(f"{i}/{r}", s) for i, s in enumerate(samples) for r in range(repeats)]
    answers = collect_responses(
        queries, agent, batch_size=max(len(queries), 1), progress=progress, desc="held-out"
    )
    repeated = [s for s in samples for _ in range(repeats)]
    records = score(repeated, [answers[q.record_id] for q in queries], reward)
    return summarize(records), records


def headroom(
    greedy: Sequence[ScoredSample], sampled: Sequence[ScoredSample], k: int
) -> dict[str, dict[str, float]]:
    """How much grounding GRPO could find by sampling: per task family (the sample key's source) and "all",
    over the located samples, greedy success, mean sampled success, pass@k (any of the k sampled answers
    succeeds), the share of greedy failures with a sampled hit, and the share of samples whose k sampled
    rewards are all equal (a GRPO group with zero advantage).

    Args:
      greedy: one record per sample (evaluate_heldout with a greedy agent).
      sampled: k consecutive records per sample, the samples in the same order (repeats=k).
      k: answers per sample in `sampled`.
    """
    if k < 1 or len(sampled) != k * len(greedy):
        raise ValueError(f"sampled holds {len(sampled)} records, expected k={k} × {len(greedy)} samples")
    rows: dict[str, list[tuple[float, float, float, bool]]] = {}
    for i, g in enumerate(greedy):
        group = sampled[i * k : (i + 1) * k]
        if any(tuple(r.key) != tuple(g.key) for r in group):
            raise ValueError(f"sampled records {i * k}..{(i + 1) * k - 1} are not sample {g.key}'s answers")
        if not g.located:
            continue
        hits = [float(r.located and r.grounding > 0) for r in group]
        equal = len({r.reward for r in group}) == 1
        rows.setdefault(str(g.key[0]), []).append(
            (float(g.grounding > 0), float(np.mean(hits)), max(hits), equal)
        )
    out = {}
    for name, vals in [*sorted(rows.items()), ("all", [v for vs in rows.values() for v in vs])]:
        if not vals:
            continue
        a = np.array([v[:3] for v in vals], float)
        failed = a[:, 0] == 0
        out[name] = {
            "n": float(len(a)),
            "greedy": float(a[:, 0].mean()),
            "sampled": float(a[:, 1].mean()),
            f"pass@{k}": float(a[:, 2].mean()),
            "greedy_fail_with_sampled_hit": float(a[failed, 2].mean()) if failed.any() else 0.0,
            "equal_reward_groups": float(np.mean([v[3] for v in vals])),
        }
    return out


SAMPLED_ROWS = tuple(
    f"sampled/{m}"
    for m in (
        "mean_reward",
        "mean_reward/gui",
        "mean_reward/embodied",
        "format_rate",
        "step_success_rate",
        "grounding_success_rate",
    )
)


def table(
    before: dict[str, float],
    after: dict[str, float],
    names: Sequence[str] | None = None,
    extra: dict[str, dict[str, float]] | None = None,
) -> str:
    """A plain-text before/after table of the shared metric names (optionally more columns first)."""
    cols = {**(extra or {}), "before": before, "after": after}
    keys = names or [k for k in before if k in after and not k.startswith(("n", "parse/", "sampled/"))]
    if names is None:  # sampled responses (workflows/standin.py): the headline rows only
        keys += [k for k in SAMPLED_ROWS if k in before and k in after]
    head = f"{'metric':<34}" + "".join(f"{c:>12}" for c in cols)
    lines = [head, "-" * len(head)]
    for k in keys:
        vals = "".join(f"{cols[c][k]:>12.4f}" if k in cols[c] else f"{'-':>12}" for c in cols)
        lines.append(f"{k:<34}{vals}")
    return "\n".join(lines)
