"""Rollout phase of GRPO: samples → prompts → G responses per prompt → parse → reward → advantages.

Coordinates. The model sees each observation after smart_resize and answers in pixels of that image; the
history in the prompt is rescaled into the same frame (`build_messages(scale=…)`). Predicted points are
mapped BACK to the original frame (`CoordinateMap.to_original`) before the reward, because the ground truth
and θd live in original pixels (DESIGN.md "One coordinate frame").

Data. `load_pools` reads every dataset directory, turns trajectories into samples, truncates each history
to `data.max_prompt_length` tokens (dropping the fewest oldest steps, appendix E) and pools them by domain
for the DataMixer.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.actions import (
    Action,
    Domain,
    ParsedResponse,
    ParseStatus,
    RewardInputs,
    RewardTarget,
    encode_batch,
    parse_response,
)
from navimaster_jax.advantages import compute_advantages
from navimaster_jax.data import prompts
from navimaster_jax.data.dataset import read_dataset
from navimaster_jax.data.samples import Sample, samples_from_trajectory, truncate_history
from navimaster_jax.models.processor import CoordinateMap
from navimaster_jax.models.sampling import PrefillInputs, SampleOutput, Sampler, prepare_prompts
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.rewards import compute_rewards, reward_metrics
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.train.toy import toy_parse_response

POOL_NAMES = {Domain.GUI: "gui", Domain.EMBODIED: "embodied"}
#: config.rollout.parser → text parser. "toy_hash" is for plumbing runs with untrained stand-ins only.
PARSERS: dict[str, Callable[[str], ParsedResponse]] = {"answer": parse_response, "toy_hash": toy_parse_response}


class DataError(ValueError):
    """A dataset directory is missing, empty or yields no usable sample (the message names it)."""


def coordinate_map(encoder: PromptEncoder, image: np.ndarray) -> CoordinateMap:
    """The original ↔ model-frame map of one observation (no pixels processed)."""
    h, w = image.shape[:2]
    return CoordinateMap((h, w), encoder.image_processor.model_size(h, w))


def sample_messages(sample: Sample, cmap: CoordinateMap) -> list[dict[str, Any]]:
    """The chat messages of a sample (bare image marker), history coordinates in the model frame."""
    return prompts.build_messages(sample, scale=cmap.scale_xy)


def load_pools(config: TrainConfig, encoder: PromptEncoder) -> tuple[dict[str, list[Sample]], dict[str, int]]:
    """All samples of the configured dataset directories, history-truncated, pooled by domain.

    Args:
      config: the run config (data block).
      encoder: prompt encoder (its count_tokens measures prompts).

    Returns:
      ({"gui": [...], "embodied": [...]}, counts: trajectories, samples, rejected).

    Raises:
      DataError: no directory configured, a directory missing, or no sample fits.
    """
    if not config.data.dataset_dirs:
        raise DataError("config.data.dataset_dirs is empty: give one or more dataset directories")
    pools: dict[str, list[Sample]] = {"gui": [], "embodied": []}
    counts = {"trajectories": 0, "samples": 0, "rejected": 0}
    for root in config.data.dataset_dirs:
        if not os.path.isdir(root):
            raise DataError(f"config.data.dataset_dirs: dataset directory not found: {root}")
        for traj in read_dataset(root):
            counts["trajectories"] += 1
            for s in samples_from_trajectory(traj, instruction_mode=config.data.instruction_mode):
                cmap = coordinate_map(encoder, s.image)
                count = functools.partial(_count, encoder, (s.image.shape[0], s.image.shape[1]))
                fitted = truncate_history(s, count, config.data.max_prompt_length,
                                          build=functools.partial(sample_messages, cmap=cmap))
                if not isinstance(fitted, Sample):
                    counts["rejected"] += 1
                    continue
                pools[POOL_NAMES[Domain(fitted.domain)]].append(fitted)
                counts["samples"] += 1
    if counts["samples"] == 0:
        raise DataError(
            f"config.data.dataset_dirs={list(config.data.dataset_dirs)}: no usable sample "
            f"({counts['trajectories']} trajectories, {counts['rejected']} prompts over "
            f"data.max_prompt_length={config.data.max_prompt_length})"
        )
    return pools, counts


def _count(encoder: PromptEncoder, hw: tuple[int, int], messages: list[dict[str, Any]]) -> int:
    return encoder.count_tokens(messages, [hw])


def to_original_frame(parsed: ParsedResponse, cmap: CoordinateMap) -> ParsedResponse:
    """The parsed action with its points mapped from the model frame back to the original frame."""
    a = parsed.action
    if a is None or (a.point is None and a.end_point is None):
        return parsed
    point = None if a.point is None else tuple(float(v) for v in cmap.to_original(a.point))
    end = None if a.end_point is None else tuple(float(v) for v in cmap.to_original(a.end_point))
    return parsed._replace(action=dataclasses.replace(a, point=point, end_point=end))


def reward_target(sample: Sample) -> RewardTarget:
    """The ground truth of a sample in its original frame."""
    h, w = sample.image.shape[:2]
    return RewardTarget(action=sample.action, image_size=(w, h), domain=Domain(sample.domain), depth=sample.depth)


class Rollouts(NamedTuple):
    """One rollout batch of B prompts × G responses, everything host-side.

    samples: the B samples. inputs: the sampler's PrefillInputs. out: tokens / logprobs / mask (B, G, T).
    texts: decoded responses [B][G]. parsed: ParsedResponse [B][G] in the ORIGINAL frame.
    reward_inputs: RewardInputs. rewards: (B, G) float32. components: name → (B, G). advantages: (B, G).
    metrics: host floats (rewards, parse statuses, lengths). timings: seconds per phase.
    """

    samples: list[Sample]
    inputs: PrefillInputs
    out: SampleOutput
    texts: list[list[str]]
    parsed: list[list[ParsedResponse]]
    reward_inputs: RewardInputs
    rewards: np.ndarray
    components: dict[str, np.ndarray]
    advantages: np.ndarray
    metrics: dict[str, float]
    timings: dict[str, float]


def encode_prompts(encoder: PromptEncoder, samples: Sequence[Sample]) -> tuple[list[Any], list[CoordinateMap]]:
    """The samples' encoded prompts (images processed, image tokens expanded) and coordinate maps."""
    cmaps = [coordinate_map(encoder, s.image) for s in samples]
    encoded = [encoder.encode(sample_messages(s, c), [s.image]) for s, c in zip(samples, cmaps)]
    return encoded, cmaps


def parse_metrics(parsed: Sequence[Sequence[ParsedResponse]]) -> dict[str, float]:
    """Fraction of responses per ParseStatus (`parse/ok`, `parse/no_tags`, …)."""
    flat = [p.status for group in parsed for p in group]
    n = max(len(flat), 1)
    return {f"parse/{s.name.lower()}": sum(1 for x in flat if x == s) / n for s in ParseStatus}


class RolloutEngine:
    """Generates and scores rollouts for the GRPO loop.

    Args:
      sampler: a models.sampling.Sampler for the policy graph.
      encoder: the prompt encoder.
      config: the run config.
    """

    def __init__(self, sampler: Sampler, encoder: PromptEncoder, config: TrainConfig):
        self.sampler, self.encoder, self.config = sampler, encoder, config
        self.parse = PARSERS[config.rollout.parser]

    def run(self, params: Any, samples: Sequence[Sample], seed: int) -> Rollouts:
        """Samples G responses per prompt with `params`, rewards and advantages.

        Args:
          params: sampler-dtype params (nnx.State of the policy graph).
          samples: the B samples of this rollout step.
          seed: sampling seed (the loop derives it from config.seed and the rollout step).

        Returns:
          Rollouts.
        """
        rc = self.config.rollout
        t0 = time.perf_counter()
        encoded, cmaps = encode_prompts(self.encoder, samples)
        batch = self.encoder.batch(encoded)
        length = batch.input_ids.shape[1]
        inputs = prepare_prompts(batch, self.sampler.config)
        chunk = rc.micro_batch_prompts or len(samples)
        outs = []
        for i in range(0, len(samples), chunk):
            # Sampler calls over chunks of prompts (same padded length L) bound the KV cache; each chunk
            # draws from its own seed so the result does not depend on chunk order.
            sub = inputs if chunk >= len(samples) else prepare_prompts(
                self.encoder.batch(encoded[i : i + chunk], length), self.sampler.config)
            outs.append(self.sampler.generate(params, sub, group_size=rc.group_size,
                                              max_new_tokens=rc.max_new_tokens, temperature=rc.temperature,
                                              top_p=rc.top_p, seed=seed + i))
        out = outs[0] if len(outs) == 1 else SampleOutput(
            tokens=np.concatenate([o.tokens for o in outs]), logprobs=np.concatenate([o.logprobs for o in outs]),
            mask=np.concatenate([o.mask for o in outs]), steps=max(o.steps for o in outs))
        texts = [[self._decode(out.tokens[b, g], out.mask[b, g]) for g in range(rc.group_size)]
                 for b in range(len(samples))]
        t1 = time.perf_counter()
        parsed = [[to_original_frame(self.parse(t), c) for t in group] for group, c in zip(texts, cmaps)]
        targets = [reward_target(s) for s in samples]
        inputs_r = encode_batch(parsed, targets, batch_size=len(samples), group_size=rc.group_size)
        total, comps = compute_rewards(inputs_r, self.config.reward)
        rewards = np.asarray(total, np.float32)
        comps = {k: np.asarray(v) for k, v in comps.items()}
        live = np.asarray(inputs_r.valid, bool) & np.asarray(inputs_r.prompt_valid, bool)[:, None]
        finite = bool(np.isfinite(rewards[live]).all())
        if finite:
            adv = np.asarray(compute_advantages(rewards, live, inputs_r.domain, self.config.advantage), np.float32)
        else:
            adv = np.full_like(rewards, np.nan)
        t2 = time.perf_counter()
        metrics = reward_metrics(total, comps, inputs_r) if finite else {"reward/total": float("nan")}
        metrics.update(parse_metrics(parsed))
        lengths = out.mask.sum(-1)  # (B, G)
        n_tok = max(int(out.mask.sum()), 1)
        metrics.update({
            "response/length_mean": float(lengths.mean()),
            "response/length_max": float(lengths.max()),
            "response/truncated_fraction": float((out.mask[..., -1] > 0).mean()),
            "entropy/sampled": float(-(out.logprobs * out.mask).sum() / n_tok),
            "advantage/mean": float(adv[live].mean()) if finite else float("nan"),
            "advantage/std": float(adv[live].std()) if finite else float("nan"),
            "advantage/abs_max": float(np.abs(adv[live]).max()) if finite else float("nan"),
            "advantage/zero_fraction": float((adv[live] == 0).mean()) if finite else float("nan"),
            "prompt/length_mean": float(inputs.n_valid.mean()),
        })
        timings = {"rollout_s": t1 - t0, "reward_s": t2 - t1}
        metrics["perf/rollout_tokens_per_s"] = float(out.mask.sum() / max(t1 - t0, 1e-9))
        return Rollouts(list(samples), inputs, out, texts, parsed, inputs_r, rewards, comps, adv, metrics, timings)

    def _decode(self, tokens: np.ndarray, mask: np.ndarray) -> str:
        return self.encoder.decode(tokens[mask > 0])


def action_text(action: Action | None) -> str:
    """A compact rendering of an action for the text logs."""
    return "None" if action is None else action.to_json()
