"""Held-out evaluation: one greedy response per held-out sample, scored with the training reward.

Flow: ``generate_fn(samples) -> [Generation(text, scale_xy)]`` (the model answers in pixels of the image
it was shown; ``scale_xy`` = (sx, sy) with x_model = sx · x_orig) → parse → predicted points mapped back
to the ORIGINAL frame (DESIGN.md "one coordinate frame") → ``encode_batch`` against each sample's ground
truth, image size and depth → ``compute_rewards`` (the paper's dense reward by default) → metrics.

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
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from navimaster_jax.actions import (
    Action,
    ActionType,
    Domain,
    ParseStatus,
    RewardTarget,
    encode_batch,
    parse_response,
)
from navimaster_jax.data.samples import Sample
from navimaster_jax.rewards import RewardConfig, compute_rewards


class Generation(NamedTuple):
    """One model response and the scale of the frame it answered in."""

    text: str
    scale_xy: tuple[float, float] = (1.0, 1.0)  # x_model = sx · x_orig, y_model = sy · y_orig


GenerateFn = Callable[[Sequence[Sample]], list[Generation]]
_LOCATED = (ActionType.CLICK, ActionType.LONG_PRESS, ActionType.MOVETO)


def to_original_frame(action: Action, scale_xy: tuple[float, float]) -> Action:
    """A predicted action with its points divided by (sx, sy): model-input frame → original frame."""
    sx, sy = scale_xy

    def conv(p):
        return None if p is None else (p[0] / sx, p[1] / sy)

    if action.point is None and action.end_point is None:
        return action
    kw = dict(type=action.type, point=conv(action.point), end_point=conv(action.end_point), text=action.text)
    # Keep an explicit direction only when it disagrees with the swipe (to_dict's rule); else re-derive.
    if action.type is ActionType.SCROLL:
        kw["direction"] = action.direction
    return Action(**kw)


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


def score(samples: Sequence[Sample], generations: Sequence[Generation], reward: RewardConfig) -> list[ScoredSample]:
    """Scores one generation per sample.

    Args:
      samples: held-out samples (ground truth in original-frame pixels).
      generations: one per sample, same order.
      reward: the reward configuration (θd etc. in original-frame pixels).

    Returns:
      One ScoredSample per sample.
    """
    if len(samples) != len(generations):
        raise ValueError(f"{len(samples)} samples but {len(generations)} generations")
    if not samples:
        return []
    parsed = []
    for g in generations:
        p = parse_response(g.text)
        if p.action is not None:
            p = p._replace(action=to_original_frame(p.action, g.scale_xy))
        parsed.append([p])
    targets = [RewardTarget(s.action, (s.image.shape[1], s.image.shape[0]), s.domain, s.depth) for s in samples]
    inputs = encode_batch(parsed, targets, group_size=1)
    total, comp = compute_rewards(inputs, reward)
    total, comp = np.asarray(total)[:, 0], {k: np.asarray(v)[:, 0] for k, v in comp.items()}
    out = []
    for i, s in enumerate(samples):
        measured = comp["measured"][i] > 0
        out.append(ScoredSample(s.key, s.domain, generations[i].text, parsed[i][0].status, float(total[i]),
                                float(comp["format"][i]), float(comp["type"][i]), float(comp["grounding"][i]),
                                float(comp["distance"][i]) if measured else None, is_located(s.action)))
    return out


def summarize(records: Sequence[ScoredSample]) -> dict[str, float]:
    """Flat metrics (module docstring) overall and per domain present in the records."""
    out: dict[str, float] = {}
    groups = [("", list(records))] + [(f"/{d.name.lower()}", [r for r in records if r.domain == d]) for d in Domain]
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


def evaluate(samples: Sequence[Sample], generate_fn: GenerateFn, reward: RewardConfig,
             batch_size: int = 8) -> tuple[dict[str, float], list[ScoredSample]]:
    """Generates for every sample in batches and summarizes.

    Args:
      samples: held-out samples.
      generate_fn: samples → one Generation each (greedy decoding for the reported numbers).
      reward: reward configuration.
      batch_size: samples per generate_fn call.

    Returns:
      (metrics, per-sample records).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    # Chunks never mix image sizes or prompt templates, so a jitted generator sees few distinct shapes.
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(samples):
        groups.setdefault((s.image.shape, s.task), []).append(i)
    gens: list[Generation | None] = [None] * len(samples)
    for key in sorted(groups, key=repr):
        idx = groups[key]
        for j in range(0, len(idx), batch_size):
            part = idx[j:j + batch_size]
            got = generate_fn([samples[i] for i in part])
            if len(got) != len(part):
                raise ValueError(f"generate_fn returned {len(got)} generations for {len(part)} samples")
            for i, g in zip(part, got):
                gens[i] = g
    records = score(samples, gens, reward)
    return summarize(records), records


SAMPLED_ROWS = tuple(f"sampled/{m}" for m in ("mean_reward", "mean_reward/gui", "mean_reward/embodied", "format_rate",
                                               "step_success_rate", "grounding_success_rate"))


def table(before: dict[str, float], after: dict[str, float], names: Sequence[str] | None = None,
          extra: dict[str, dict[str, float]] | None = None) -> str:
    """A plain-text before/after table of the shared metric names (optionally more columns first)."""
    cols = {**(extra or {}), "before": before, "after": after}
    keys = names or [k for k in before if k in after and not k.startswith(("n", "parse/", "sampled/"))]
    if names is None:  # sampled responses (train/pipeline.py): the headline rows only
        keys += [k for k in SAMPLED_ROWS if k in before and k in after]
    head = f"{'metric':<34}" + "".join(f"{c:>12}" for c in cols)
    lines = [head, "-" * len(head)]
    for k in keys:
        vals = "".join(f"{cols[c][k]:>12.4f}" if k in cols[c] else f"{'-':>12}" for c in cols)
        lines.append(f"{k:<34}{vals}")
    return "\n".join(lines)


_SAMPLERS: dict = {}


def sampler_generate_fn(model, config, encoder, *, max_new_tokens: int, batch_size: int,
                        prompt_length: int | None = None, temperature: float | None = None,
                        seed: int = 0) -> GenerateFn:
    """A greedy (or sampling) GenerateFn over the KV-cache sampler (models/sampling.py).

    Every call is padded to ``batch_size`` prompts (the last one repeated) and, when given, to
    ``prompt_length`` tokens, so one jitted prefill/decode serves every chunk of a shape group.

    Args:
      model: the QwenVL.
      config: its ModelConfig.
      encoder: its PromptEncoder.
      max_new_tokens: response budget.
      batch_size: B of every call.
      prompt_length: fixed padded prompt length, or None for the encoder's bucket.
      temperature: None = greedy; otherwise sample at this temperature, call k with seed + k (the same
        sequence of calls gives the same responses).

    Returns:
      GenerateFn.
    """
    from flax import nnx

    from navimaster_jax.models.sampling import Sampler, prepare_prompts
    from navimaster_jax.train.sft import sample_messages

    graphdef, state = nnx.split(model)
    # One Sampler per model config: its jitted prefill/decode compile once and serve every checkpoint of
    # that architecture (before / after evaluations differ only in the state passed in).
    key = (config, tuple(encoder.eos_token_ids), encoder.pad_token_id, str(model.dtype))
    if key not in _SAMPLERS:
        _SAMPLERS[key] = Sampler(graphdef, config, encoder.eos_token_ids, encoder.pad_token_id)
    sampler = _SAMPLERS[key]
    calls = [0]

    def generate(samples: Sequence[Sample]) -> list[Generation]:
        built = [sample_messages(s, encoder) for s in samples]
        encoded = [encoder.encode(m) for m, _ in built]
        encoded += [encoded[-1]] * (batch_size - len(encoded))
        batch = encoder.batch(encoded, prompt_length)
        greedy = temperature is None
        out = sampler.generate(state, prepare_prompts(batch, config), group_size=1, max_new_tokens=max_new_tokens,
                               greedy=greedy, temperature=1.0 if greedy else float(temperature),
                               seed=seed + calls[0])
        calls[0] += 1
        texts = [encoder.decode(out.tokens[b, 0][out.mask[b, 0] > 0]) for b in range(len(samples))]
        return [Generation(t, cmap.scale_xy) for t, (_, cmap) in zip(texts, built)]

    generate.sampler = sampler  # for trace counts in tests
    return generate
