"""Rollout phase of GRPO: samples → prompts → G responses per prompt → parse → reward → advantages.

Coordinates. Each prompt is built by `data.prompts.policy_prompt`: the model sees the observation after
smart_resize and the history is rendered in that frame; its answers are parsed and mapped BACK to the
original frame (`actions.in_original_frame`) before the reward, because the ground truth and θd live in
original pixels (DESIGN.md "One coordinate frame"). Generation is `models.policy.Policy.generate`, the
same driver the evaluators use; only the params (`state=`) and the mesh placement are the trainer's.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from absl import logging

from navimaster_jax.actions import PARSERS, ParsedResponse, ParseStatus, in_original_frame
from navimaster_jax.advantages import compute_advantages, group_reward_std, informative_groups
from navimaster_jax.data import prompts
from navimaster_jax.data.samples import Sample, load_image
from navimaster_jax.models.policy import Generations, Policy
from navimaster_jax.models.sampling import PrefillInputs, prepare_prompts
from navimaster_jax.models.tokenizer import EncodedPrompt
from navimaster_jax.objective import advantage_config_for
from navimaster_jax.rewards import RewardInputs, RewardTarget, encode_batch, reward_metrics, score_rollouts
from navimaster_jax.train import local_rows
from navimaster_jax.train.config import TrainConfig


class RolloutBatch(NamedTuple):
    """One rollout step: B prompts × G responses with their rewards, everything host-side.

    samples: the B samples. generations: the policy's Generations (tokens / logprobs / mask (B, G, T),
    the prompts it saw, texts). parsed: ParsedResponse [B][G] in the ORIGINAL frame. reward_inputs:
    RewardInputs. rewards: (B, G) float32. components: name → (B, G). advantages: (B, G) float32.
    metrics: host floats (rewards, parse statuses, lengths). timings: seconds per phase.
    """

    samples: list[Sample]
    generations: Generations
    parsed: list[list[ParsedResponse]]
    reward_inputs: RewardInputs
    rewards: np.ndarray
    components: dict[str, np.ndarray]
    advantages: np.ndarray
    metrics: dict[str, float]
    timings: dict[str, float]


def parse_metrics(parsed: Sequence[Sequence[ParsedResponse]]) -> dict[str, float]:
    """Fraction of responses per ParseStatus (`parse/ok`, `parse/no_tags`, …)."""
    flat = [p.status for group in parsed for p in group]
    n = max(len(flat), 1)
    return {f"parse/{s.name.lower()}": sum(1 for x in flat if x == s) / n for s in ParseStatus}


class RolloutEngine:
    """Generates and scores rollouts for the GRPO loop.

    Args:
      policy: the Policy whose sampler decodes (its params are passed per call).
      config: the run config.
    """

    def __init__(self, policy: Policy, config: TrainConfig, mesh: Any = None):
        self.policy, self.config = policy, config
        self.parse = PARSERS[config.rollout.parser]
        # Several processes: each builds only the prompts of its own rows (train/local_rows.py), in every
        # round of dynamic sampling and again for the rows it owns of the batch select() assembles.
        self.local_rows = mesh is not None and jax.process_count() > 1
        self.mesh = mesh

    def run(self, params: Any, samples: Sequence[Sample], seed: int) -> RolloutBatch:
        """Samples G responses per prompt with `params`, rewards and advantages.

        Args:
          params: sampler-dtype params (nnx.State of the policy graph).
          samples: the B samples of this rollout step.
          seed: sampling seed (the loop derives it from config.seed and the rollout step).

        Returns:
          RolloutBatch.
        """
        rc = self.config.rollout
        encoder = self.policy.encoder
        t0 = time.perf_counter()
        kw = dict(
            state=params,
            group_size=rc.group_size,
            max_new_tokens=rc.max_new_tokens,
            temperature=rc.temperature,
            top_p=rc.top_p,
            seed=seed,
            chunk_prompts=rc.micro_batch_prompts,
        )
        if self.local_rows:
            gen = local_rows.generate(self.policy, samples, self.mesh, **kw)
            cmaps = [c[0] for c in gen.coords]  # coordinate_map(h, w) of every sample, as policy_prompt's
        else:
            style = encoder.prompt_style
            built = [prompts.policy_prompt(load_image(s), encoder.image_processor, style) for s in samples]
            local_rows.log_sample_ids(samples, range(len(samples)))
            gen = self.policy.generate(prompts=[encoder.encode(messages) for messages, _ in built], **kw)
            cmaps = [cmap for _, cmap in built]
        t1 = time.perf_counter()
        parsed = [
            [in_original_frame(self.parse(t), cmap.scale_xy) for t in group]
            for group, cmap in zip(gen.texts, cmaps)
        ]
        targets = [RewardTarget.of(s) for s in samples]
        inputs_r = encode_batch(parsed, targets, batch_size=len(samples), group_size=rc.group_size)
        total, comps = score_rollouts(
            inputs_r, self.config.reward, texts=gen.texts, targets=targets, scales=[c.scale_xy for c in cmaps]
        )
        rewards = np.asarray(total, np.float32)
        comps = {k: np.asarray(v) for k, v in comps.items()}
        live = live_rollouts(inputs_r)
        finite = bool(np.isfinite(rewards[live]).all())
        adv = self._advantages(rewards, inputs_r, gen.mask) if finite else np.full_like(rewards, np.nan)
        t2 = time.perf_counter()
        metrics = reward_metrics(total, comps, inputs_r) if finite else {"reward/total": float("nan")}
        metrics.update(parse_metrics(parsed))
        lengths = gen.mask.sum(-1)  # (B, G)
        n_tok = max(int(gen.mask.sum()), 1)
        nan = float("nan")
        metrics.update({
            "response/length_mean": float(lengths.mean()),
            "response/length_max": float(lengths.max()),
            "response/truncated_fraction": float((gen.mask[..., -1] > 0).mean()),
            "entropy/sampled": float(-(gen.logprobs * gen.mask).sum() / n_tok),
            **(advantage_metrics(adv, live) if finite else dict.fromkeys(_ADVANTAGE_METRICS, nan)),
            "prompt/length_mean": float(gen.inputs.n_valid.mean()),
            "perf/rollout_tokens_per_s": float(gen.mask.sum() / max(t1 - t0, 1e-9)),
        })  # fmt: skip
        timings = {"rollout_s": t1 - t0, "reward_s": t2 - t1}
        return RolloutBatch(list(samples), gen, parsed, inputs_r, rewards, comps, adv, metrics, timings)

    def _advantages(self, rewards: np.ndarray, inputs_r: RewardInputs, mask: np.ndarray) -> np.ndarray:
        acfg = advantage_config_for(self.config.objective, self.config.advantage)  # dr_grpo: R − mean R
        live = live_rollouts(inputs_r)
        adv = compute_advantages(rewards, live, inputs_r.domain, acfg, lengths=mask.sum(-1))
        return np.asarray(adv, np.float32)

    def select(
        self, rounds: Sequence[RolloutBatch], picks: Sequence[tuple[int, int]], kept: int
    ) -> RolloutBatch:
        """One batch of groups taken from several rollout rounds (dynamic sampling).

        The prompts are batched again (padded to the bucket of the longest picked one; with several processes
        each process encodes again the picked samples of the rows it owns, as a round does) and the advantages
        recomputed over the new batch ("task" mode normalises per domain of the batch; "group" mode gives
        the rounds' own values). Metrics other than advantage/* are the first round's, all its groups:
        what the policy did on fresh prompts, comparable with a run without dynamic sampling.

        Args:
          rounds: the rounds' RolloutBatch, all finite.
          picks: (round, prompt) of each group of the new batch, in order.
          kept: the first `kept` picks are trained on; the others are fillers (an exhausted batch): their
            response masks and log-probs are zeroed and their rollouts invalid, so they add nothing to
            the loss or its normalisers and their advantages are 0.

        Returns:
          RolloutBatch of len(picks) prompts.
        """
        encoder, patch_dim = self.policy.encoder, self.policy.encoder.image_processor.config.patch_dim
        gens = [ro.generations for ro in rounds]
        picked = [rounds[j].samples[i] for j, i in picks]
        if self.local_rows:  # each process builds again the picked prompts of the rows it owns
            inputs = local_rows.LocalPrompts.build(
                picked, encoder, self.policy.config, self.mesh, kind="selected"
            )
            coords = tuple(gens[j].coords[i] for j, i in picks)
        else:  # the host batch of the rounds' prompts, copied
            encoded = [_encoded_prompt(gens[j].inputs, gens[j].coords, i, patch_dim) for j, i in picks]
            batch = encoder.batch(encoded)
            inputs, coords = prepare_prompts(batch, self.policy.config), batch.coords
            local_rows.log_sample_ids(picked, range(len(picked)), "selected")

        def stack(arrays: Sequence[np.ndarray]) -> np.ndarray:
            return np.stack([np.asarray(arrays[j])[i] for j, i in picks])

        tokens = stack([g.tokens for g in gens])  # (B, G, T)
        logprobs, mask = stack([g.logprobs for g in gens]), stack([g.mask for g in gens])
        fill = np.arange(len(picks)) >= kept  # (B,)
        logprobs[fill], mask[fill] = 0.0, 0
        steps = max(gens[j].steps for j in {j for j, _ in picks})
        gen = Generations([gens[j].texts[i] for j, i in picks], tokens, logprobs, mask, inputs, coords, steps)
        fields = {f: stack([getattr(ro.reward_inputs, f) for ro in rounds]) for f in RewardInputs._fields}
        fields["valid"][fill], fields["prompt_valid"][fill] = False, False
        inputs_r = RewardInputs(**fields)
        rewards = stack([ro.rewards for ro in rounds])
        comps = {k: stack([ro.components[k] for ro in rounds]) for k in rounds[0].components}
        adv = self._advantages(rewards, inputs_r, mask)
        metrics = {**rounds[0].metrics, **advantage_metrics(adv, live_rollouts(inputs_r))}
        timings = {k: sum(ro.timings[k] for ro in rounds) for k in rounds[0].timings}
        return RolloutBatch(
            picked,
            gen,
            [rounds[j].parsed[i] for j, i in picks],
            inputs_r,
            rewards,
            comps,
            adv,
            metrics,
            timings,
        )


_ADVANTAGE_METRICS = ("advantage/mean", "advantage/std", "advantage/abs_max", "advantage/zero_fraction")


def live_rollouts(inputs_r: RewardInputs) -> np.ndarray:
    """(B, G) bool: the real rollouts of real prompts."""
    return np.asarray(inputs_r.valid, bool) & np.asarray(inputs_r.prompt_valid, bool)[:, None]


def advantage_metrics(adv: np.ndarray, live: np.ndarray) -> dict[str, float]:
    """advantage/{mean, std, abs_max, zero_fraction} over the live rollouts (NaN when there is none)."""
    a = adv[live]
    if not a.size:
        return dict.fromkeys(_ADVANTAGE_METRICS, float("nan"))
    values = (a.mean(), a.std(), np.abs(a).max(), (a == 0).mean())
    return {k: float(v) for k, v in zip(_ADVANTAGE_METRICS, values)}


def _encoded_prompt(inputs: PrefillInputs, coords: Sequence[Any], row: int, patch_dim: int) -> EncodedPrompt:
    """Prompt `row` of a batch's PrefillInputs as the EncodedPrompt it was batched from (exact copies)."""
    ids = inputs.input_ids[row][inputs.attention_mask[row] == 1]
    img = np.concatenate([[0], np.cumsum(inputs.images_per_prompt)]).astype(int)
    grid = inputs.grid_thw[img[row] : img[row + 1]]
    if inputs.pixel_values is None or not len(grid):
        return EncodedPrompt(ids, np.zeros((0, patch_dim), np.float32), grid, tuple(coords[row]))
    patches = np.concatenate([[0], np.cumsum(inputs.grid_thw.prod(axis=1))]).astype(int)
    pv = inputs.pixel_values[patches[img[row]] : patches[img[row + 1]]]
    return EncodedPrompt(ids, pv, grid, tuple(coords[row]))


class DynamicSamplingExhausted(RuntimeError):
    """Dynamic sampling found too few informative groups in max_tries rounds (on_exhausted = "error")."""


def rollout_seed(rng: jax.Array, rollout_step: int, round_index: int = 0) -> int:
    """The sampler seed of a rollout step: drawn from fold_in(state.rng, step), so it is a pure function
    of (config.seed, step) and a resumed run draws the same rollouts. Dynamic sampling's further rounds
    fold in their index too (round 0 is the step's own seed)."""
    key = jax.random.fold_in(jnp.asarray(rng), rollout_step)
    if round_index:
        key = jax.random.fold_in(key, round_index)
    return int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))


def sample_dynamic(
    engine: RolloutEngine,
    cfg: TrainConfig,
    params: Any,
    next_samples: Callable[[], list[Sample]],
    rng: Any,
    r: int,
    step: int,
) -> tuple[RolloutBatch, dict[str, float]]:
    """Dynamic sampling (loop.py): rounds of B prompts until B informative groups (or max_tries rounds);
    `next_samples` draws the schedule's next B prompts, `rng` / `r` seed each round (rollout_seed), `step`
    names the optimizer step in the exhaustion warning.

    Returns:
      (the batch, the dynamic/* counts); on a non-finite round, that round as it is, so the caller's
      non-finite check skips the step.
    """
    ds, target = cfg.rollout.dynamic_sampling, cfg.rollout.prompts_per_rollout
    rounds: list[RolloutBatch] = []
    kept: list[tuple[int, int]] = []  # (round, prompt) of the informative groups, in sampling order
    dropped: list[tuple[int, int]] = []
    flat = samples = 0
    for k in range(ds.max_tries):
        ro = engine.run(params, next_samples(), rollout_seed(rng, r, k))
        rounds.append(ro)
        live = live_rollouts(ro.reward_inputs)  # (B, G)
        samples += int(np.asarray(ro.reward_inputs.valid, bool).sum())
        if not (np.isfinite(ro.rewards[live]).all() and np.isfinite(ro.advantages[live]).all()):
            return ro, {"perf/rollout_samples": float(samples), "dynamic/tries": float(k + 1)}
        ddof = cfg.advantage.std_ddof
        ok = informative_groups(ro.rewards, live, min_std=ds.min_std, max_std=ds.max_std, ddof=ddof)
        flat += int((group_reward_std(ro.rewards, live, ddof) == 0).sum())
        kept += [(k, int(i)) for i in np.flatnonzero(ok)]
        dropped += [(k, int(i)) for i in np.flatnonzero(~ok)]
        if len(kept) >= target:
            break
    n = min(len(kept), target)
    sampled = len(rounds) * target
    counts = {
        "perf/rollout_samples": float(samples),  # responses generated and scored, every round
        "dynamic/tries": float(len(rounds)),
        "dynamic/groups_sampled": float(sampled),
        "dynamic/groups_informative": float(len(kept)),
        "dynamic/groups_kept": float(n),
        "dynamic/groups_dropped_zero_std": float(flat),
        "dynamic/groups_dropped_band": float(sampled - len(kept) - flat),
        "dynamic/groups_surplus": float(len(kept) - n),
        "dynamic/groups_missing": float(target - n),
        "dynamic/exhausted": float(n < target),
    }
    if n < target:
        action = {
            "train": f"training on the {n} collected" if n else "no group to train on: updates skipped",
            "skip": "updates skipped",
            "error": "stopping",
        }[ds.on_exhausted]
        msg = (
            f"step {step} (rollout {r}): dynamic sampling exhausted after {len(rounds)} "
            f"tries (config.rollout.dynamic_sampling.max_tries={ds.max_tries}): {n} of {target} groups "
            f"informative ({sampled} sampled, {flat} zero-variance, {sampled - len(kept) - flat} outside "
            f"the std band); {action}"
        )
        logging.warning("%s", msg)
        if ds.on_exhausted == "error":
            raise DynamicSamplingExhausted(msg)
    # Fillers (an exhausted batch only): dropped groups, masked out by select().
    return engine.select(rounds, kept[:n] + dropped[: target - n], n), counts
