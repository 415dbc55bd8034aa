"""The online rollout engine of multi-turn GRPO (issue #16): G episodes of one task in lockstep.

One group (`OnlineRolloutEngine.run`): an `envs.batch.EnvBatch` of G copies is reset to a task and seed,
then each turn, for every LIVE episode:

  observation ─ EnvObservation.to_sample (action = the expert's advice from the reached state) ─┐
  ONE policy call for all live episodes (`PolicyTurns`: data.prompts.policy_prompt → the prompt   │
    encoder → models.policy.Policy.generate, group size 1, padded to G prompts)                  │
  parse (actions.PARSERS) → actions.in_original_frame → EnvBatch.step ────────────────────────────┘
until every episode has ended (success, its own turn budget, or the group's T = max_turns).
`OnlineRolloutEngine.run_many` runs several groups (each its own EnvBatch) in the same lockstep, with ONE
policy call per turn for the live episodes of all of them (the trainer's path: online_loop.py). Then the reward
kernel scores every turn taken in one call (`online_rewards.score_turns`, the offline kernel), the step
rewards follow `online_rewards.step_rewards`, `online_rewards.turn_advantages` (absorbing-goal credit) makes
them per-turn advantages. An unparsable or invalid answer is a wasted turn (envs/protocol.py): counted, never
raised.

Everything is packed into fixed (G, T) arrays (`OnlineRollout`). For the GRPO update, each turn taken is one
"rollout row" (its own prompt, one response): `to_rollout_batch` lays the rows of one or more groups out as
a `train.rollout.RolloutBatch` of R prompts × 1 response, with the row's turn advantage, so the offline
update (`loop.make_update_batch`, `update.Updater`) trains on it unchanged.

Seeds: turn t of a group draws from `turn_seed(sampler_seed, t)`: a group is a pure function of (params, task,
seed, sampler_seed). Timings (`time/online/*`): reset, expert, prompt, sample, parse, env and reward.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from navimaster_jax.actions import (
    PARSERS,
    Action,
    ActionType,
    Domain,
    ParsedResponse,
    ParseStatus,
    in_original_frame,
)
from navimaster_jax.data.samples import Sample
from navimaster_jax.envs.batch import EnvBatch
from navimaster_jax.models.policy import Generations
from navimaster_jax.models.sampling import prepare_prompts
from navimaster_jax.online_advantages import state_ids_from_keys
from navimaster_jax.rewards import RewardConfig, RewardInputs
from navimaster_jax.train import local_rows
from navimaster_jax.train.online_rewards import (
    OnlineConfig,
    OnlineRollout,
    group_metrics,
    score_turns,
    step_rewards,
    turn_advantages,
)
from navimaster_jax.train.online_turns import PolicyTurns, ScriptedTurns, TurnOutput, TurnPolicy
from navimaster_jax.train.rollout import RolloutBatch, advantage_metrics, parse_metrics

__all__ = [
    "OnlineConfig",
    "OnlineRollout",
    "OnlineRolloutEngine",
    "PolicyTurns",
    "ScriptedTurns",
    "TurnOutput",
    "TurnPolicy",
    "rollout_metrics",
    "to_rollout_batch",
    "turn_seed",
]

#: The prompt's target at a dead end (never shown, never scored; a scripted expert answers it).
_PLACEHOLDER = {Domain.GUI: Action(ActionType.WAIT), Domain.EMBODIED: Action(ActionType.STOP)}
_PHASES = ("reset_s", "expert_s", "prompt_s", "sample_s", "parse_s", "env_s", "reward_s")


def turn_seed(sampler_seed: int, turn: int) -> int:
    """The sampler seed of turn `turn` of a group (a 31-bit int, independent across turns)."""
    return int(np.random.SeedSequence([int(sampler_seed), int(turn)]).generate_state(1)[0] >> 1)


class OnlineRolloutEngine:
    """Runs online groups (module docstring).

    Args:
      turns: the TurnPolicy (PolicyTurns for the model; ScriptedTurns for a scripted agent).
      config: OnlineConfig (G, T, the episode reward, the advantage mode).
      reward: the reward kernel's config (the trainer's `config.reward`: the same kernel as offline).
      parser: a name in actions.PARSERS (the trainer's `config.rollout.parser`) or a text → ParsedResponse.
    """

    def __init__(
        self,
        turns: TurnPolicy,
        config: OnlineConfig,
        reward: RewardConfig,
        *,
        parser: str | Callable[[str], ParsedResponse] = "answer",
    ):
        if not isinstance(config, OnlineConfig):
            raise ValueError(f"config must be an OnlineConfig, got {type(config).__name__}")
        if isinstance(parser, str) and parser not in PARSERS:
            raise ValueError(f"parser {parser!r} is not registered; known: {sorted(PARSERS)}")
        self.turns, self.config, self.reward = turns, config, reward
        self.parse = PARSERS[parser] if isinstance(parser, str) else parser

    def make_batch(self, make_env: Callable[[], Any]) -> EnvBatch:
        """An EnvBatch of config.group_size environments from `make_env()`, with config.max_turns."""
        return EnvBatch.of(make_env, self.config.group_size, self.config.max_turns)

    def run(
        self,
        envs: EnvBatch,
        task: Any,
        seed: int,
        *,
        sampler_seed: int = 0,
        state: Any = None,
        source: str = "online",
    ) -> OnlineRollout:
        """G episodes of `task` in the world of `seed`, in lockstep, one policy call per turn.

        Args:
          envs: an EnvBatch of config.group_size environments with max_turns = config.max_turns (reused
            across groups: environments keep their last world, see `make_batch`).
          task: the task (envs.gui.Task for GuiEnv, data.embodied_episodes.ObjectNavEpisode for ObjectNavEnv).
          seed: the world seed of the task.
          sampler_seed: the group's sampling seed (turn t uses turn_seed(sampler_seed, t)).
          state: params to sample with (PolicyTurns passes them to Policy.generate; None = the policy's).
          source: the samples' source name (their episode_id is "<seed>/<g>").

        Returns:
          OnlineRollout.

        Raises:
          ValueError: the EnvBatch's size or turn limit disagrees with the config, or the policy returned
            a wrong number of answers.
        """
        return self.run_many([(envs, task, seed, source)], sampler_seed=sampler_seed, state=state)[0]

    def run_many(
        self, groups: Sequence[tuple[EnvBatch, Any, int, str]], *, sampler_seed: int = 0, state: Any = None
    ) -> list[OnlineRollout]:
        """Several groups in lockstep: each turn, ONE policy call answers the live episodes of every group.

        Args:
          groups: (envs, task, seed, source) per group, as `run`'s arguments; each its own EnvBatch.
          sampler_seed: the call's sampling seed (turn t uses turn_seed(sampler_seed, t)); one group gives
            exactly `run`'s rollout.
          state: params to sample with.

        Returns:
          One OnlineRollout per group, in order. The policy call's prompt and sample seconds are shared
          out over the groups in proportion to their live episodes at that turn.
        """
        if len({id(g[0]) for g in groups}) != len(groups):
            raise ValueError("run_many: every group needs its own EnvBatch")
        runs = [_GroupRun(self, *g) for g in groups]
        while active := [r for r in runs if r.envs.live.any()]:
            t = active[0].envs.turn  # the groups started together and every live one steps each turn
            parts = [r.begin_turn() for r in active]
            batch = [s for part in parts for s in part]
            out = self.turns(batch, turn_seed(sampler_seed, t), state)
            if len(out.texts) != len(batch) or len(out.scale_xy) != len(batch):
                raise ValueError(
                    f"the turn policy answered {len(out.texts)} of {len(batch)} samples at turn {t}"
                )
            lo = 0
            for r, part in zip(active, parts):
                hi = lo + len(part)
                r.end_turn(out, slice(lo, hi), len(part) / len(batch))
                lo = hi
        return [r.finish() for r in runs]


class _GroupRun:
    """One group's episodes inside `OnlineRolloutEngine.run_many`: its records, turn by turn."""

    def __init__(self, engine: OnlineRolloutEngine, envs: EnvBatch, task: Any, seed: int, source: str):
        cfg = engine.config
        g_n, t_n = cfg.group_size, cfg.max_turns
        if envs.group_size != g_n or envs.max_turns != t_n:
            raise ValueError(
                f"EnvBatch of {envs.group_size} envs × {envs.max_turns} turns, but OnlineConfig.group_size="
                f"{g_n} and OnlineConfig.max_turns={t_n}"
            )
        self.engine, self.envs, self.seed, self.source = engine, envs, int(seed), source
        self.tm = dict.fromkeys(_PHASES, 0.0)
        t0 = time.perf_counter()
        envs.reset(task, seed)
        self.tm["reset_s"] = time.perf_counter() - t0
        self.samples: list[list[Any]] = [[None] * t_n for _ in range(g_n)]
        self.texts = [[""] * t_n for _ in range(g_n)]
        self.parsed: list[list[Any]] = [[None] * t_n for _ in range(g_n)]
        self.invalid: list[list[Any]] = [[None] * t_n for _ in range(g_n)]
        self.encoded: list[list[Any]] = [[None] * t_n for _ in range(g_n)]
        self.dead = np.zeros((g_n, t_n), bool)
        self.tokens = self.logprobs = self.rmask = None
        self.final: list[dict[str, Any]] = [{} for _ in range(g_n)]
        self.live = np.zeros(0, int)

    def begin_turn(self) -> list[Sample]:
        """The live episodes' prompt-ready samples of this turn (the expert's advice as their action)."""
        envs, t = self.envs, self.envs.turn
        self.live = np.flatnonzero(envs.live)
        t0 = time.perf_counter()
        advice = envs.expert_actions()
        self.tm["expert_s"] += time.perf_counter() - t0
        domain = envs.domain
        for g in self.live:
            a = advice[g]
            self.dead[g, t] = a.action is None
            self.samples[g][t] = envs.observations[g].to_sample(
                _PLACEHOLDER[domain] if a.action is None else a.action,
                source=self.source,
                episode_id=f"{self.seed}/{g}",
                target_box=a.target_box,
            )
        return [self.samples[g][t] for g in self.live]

    def end_turn(self, out: TurnOutput, rows: slice, share: float) -> None:
        """Records this group's answers (rows `rows` of the call's output) and steps its environments."""
        live, t, g_n, t_n = self.live, self.envs.turn, *self.dead.shape
        for k, v in (out.timings or {}).items():
            self.tm[k] = self.tm.get(k, 0.0) + share * v
        if t == 0 and out.tokens is not None:
            shape = (g_n, t_n, out.tokens.shape[-1])
            self.tokens, self.rmask = np.zeros(shape, np.int32), np.zeros(shape, np.int32)
            self.logprobs = np.zeros(shape, np.float32)
        if (out.tokens is None) != (self.tokens is None):
            raise ValueError(f"the turn policy returned tokens at some turns only (turn {t})")
        if self.tokens is not None:
            self.tokens[live, t], self.logprobs[live, t] = out.tokens[rows], out.logprobs[rows]
            self.rmask[live, t] = out.mask[rows]
            for g, e in zip(live, out.prompts[rows]):
                self.encoded[g][t] = e
        t0 = time.perf_counter()
        actions: list[Action | None] = [None] * g_n
        thoughts = [""] * g_n
        for g, text, scale in zip(live, out.texts[rows], out.scale_xy[rows]):
            p = in_original_frame(self.engine.parse(text), scale)
            self.texts[g][t], self.parsed[g][t] = text, p
            if p.status is ParseStatus.OK:
                actions[g], thoughts[g] = p.action, p.think or ""
        t1 = time.perf_counter()
        self.tm["parse_s"] += t1 - t0
        step = self.envs.step(actions, thoughts)
        self.tm["env_s"] += time.perf_counter() - t1
        for g in live:
            self.invalid[g][t] = step.infos[g]["invalid"]
            if step.done[g]:
                self.final[g] = step.infos[g]

    def finish(self) -> OnlineRollout:
        """Scores every turn taken in one kernel call; the step rewards and the advantages."""
        cfg, envs, (g_n, t_n) = self.engine.config, self.envs, self.dead.shape
        t0 = time.perf_counter()
        mask = envs.turn_mask()  # (G, T)
        state_ids = state_ids_from_keys(envs.state_keys, t_n)
        flat = lambda rows: [x for row in rows for x in row]  # noqa: E731  (G, T) lists → G·T rows
        kernel, comps, inputs = score_turns(
            flat(self.samples), flat(self.parsed), mask.reshape(-1), self.dead.reshape(-1), self.engine.reward
        )
        kernel, comps = kernel.reshape(g_n, t_n), {k: v.reshape(g_n, t_n) for k, v in comps.items()}
        success = np.array([bool(f.get("success", False)) for f in self.final])
        truncated = np.array([bool(f.get("truncated", False)) for f in self.final])
        rewards = step_rewards(kernel, mask, self.dead, success, cfg)
        adv = turn_advantages(rewards, mask, state_ids, success, cfg, self.engine.reward.max_reward)
        self.tm["reward_s"] += time.perf_counter() - t0
        return OnlineRollout(
            envs.domain, self.seed, self.samples, self.texts, self.parsed,
            self.encoded if self.tokens is not None else None, self.tokens, self.logprobs, self.rmask, mask,
            state_ids, self.dead, self.invalid, kernel, comps, rewards, adv, inputs, success, truncated,
            mask.sum(-1), self.final, self.tm, int(envs.turn),
        )  # fmt: skip


def rollout_metrics(rollouts: Sequence[OnlineRollout]) -> dict[str, float]:
    """`online_rewards.group_metrics` of the groups plus `parse/*` over their turns taken."""
    out = group_metrics(rollouts)
    out.update(parse_metrics([[p for row in ro.parsed for p in row if p is not None] for ro in rollouts]))
    return out


def to_rollout_batch(
    rollouts: Sequence[OnlineRollout],
    policy: Any,
    *,
    pad_rows_to: int | None = None,
    mesh: Any = None,
    encode: Callable[[Sample], Any] | None = None,
) -> RolloutBatch:
    """The turns taken of one or more groups as a RolloutBatch of R prompts × 1 response (one row per turn).

    Rows are ordered group, episode, turn. The prompts are batched again (`encoder.batch`, padded to the
    bucket of the longest; the same EncodedPrompts the sampler saw, so the update scores exactly the
    sampled tokens), `advantages[r, 0]` is the row's turn advantage and `rewards[r, 0]` its step reward.
    Filler rows (to `pad_rows_to`) copy row 0 with the response mask and log-probs zeroed and the rollout
    invalid, as `RolloutEngine.select`'s fillers: they add nothing to the loss or its normalisers.

    Args:
      rollouts: groups run with a model (PolicyTurns).
      policy: the Policy whose encoder and config batch the prompts.
      pad_rows_to: R is rounded up to a multiple of this (the trainer's micro-batch of rows, so every
        micro-batch has one shape); None = exactly the turns taken.
      mesh, encode: several processes (PolicyTurns with a mesh): the rows become `local_rows.LocalPrompts`
        on `mesh`, each process holding its own rows' prompts: the ones it encoded at the turn, the others
        encoded again by `encode(sample)` (PolicyTurns.encode: the same prompt, the same token budget).

    Returns:
      RolloutBatch; metrics = rollout_metrics + advantage/* + response/*; timings = the groups' summed.

    Raises:
      ValueError: no group, no turn taken, or a group without tokens (run by a scripted policy).
    """
    if not rollouts or any(ro.tokens is None for ro in rollouts):
        raise ValueError(
            "to_rollout_batch needs groups run with a model (PolicyTurns): no tokens to train on"
        )
    rows = [(k, int(g), int(t)) for k, ro in enumerate(rollouts) for g, t in zip(*np.nonzero(ro.mask))]
    if not rows:
        raise ValueError("to_rollout_batch: no turn was taken")
    if pad_rows_to is not None and pad_rows_to < 1:
        raise ValueError(f"pad_rows_to must be ≥ 1 or None, got {pad_rows_to!r}")
    n = len(rows)
    total = n if pad_rows_to is None else -(-n // pad_rows_to) * pad_rows_to
    picks = rows + [rows[0]] * (total - n)
    fill = np.arange(total) >= n  # (R,)
    samples = [rollouts[k].samples[g][t] for k, g, t in picks]
    encoded = [rollouts[k].prompts[g][t] for k, g, t in picks]
    if mesh is not None:
        if encode is None:
            raise ValueError("to_rollout_batch: a mesh needs encode= (PolicyTurns.encode)")
        inputs = local_rows.LocalPrompts.build(
            samples, policy.encoder, policy.config, mesh,
            encode=lambda i, s: encoded[i] if encoded[i] is not None else encode(s)[0], kind="update",
        )  # fmt: skip
        coords = local_rows.coords_of(samples, policy.encoder)
    else:
        batch = policy.encoder.batch(encoded)
        inputs, coords = prepare_prompts(batch, policy.config), batch.coords
        local_rows.log_sample_ids(samples, range(len(samples)), "update")

    def take(x: Callable[[OnlineRollout], np.ndarray]) -> np.ndarray:  # each group's (G, T, …) → (R, 1, …)
        return np.stack([np.asarray(x(rollouts[k]))[g, t] for k, g, t in picks])[:, None]

    tokens, mask = take(lambda r: r.tokens), take(lambda r: r.response_mask)
    logprobs = take(lambda r: r.logprobs)
    logprobs[fill], mask[fill] = 0.0, 0
    t_n = [ro.mask.shape[1] for ro in rollouts]
    fields = {
        f: np.stack([np.asarray(getattr(rollouts[k].reward_inputs, f))[g * t_n[k] + t] for k, g, t in picks])
        for f in RewardInputs._fields
    }
    fields["valid"][fill], fields["prompt_valid"][fill] = False, False
    rewards, adv = take(lambda r: r.rewards), take(lambda r: r.advantages)
    rewards[fill], adv[fill] = 0.0, 0.0
    steps = int(mask.sum(-1).max())
    texts = [[rollouts[k].texts[g][t]] for k, g, t in picks]
    gen = Generations(texts, tokens, logprobs, mask, inputs, coords, steps)
    lengths = mask[~fill, 0].sum(-1)
    metrics = rollout_metrics(rollouts)
    metrics.update(advantage_metrics(adv, ~fill[:, None]))
    metrics.update({"response/length_mean": float(lengths.mean()), "response/length_max": float(lengths.max()),
                    "online/rows": float(n), "online/filler_rows": float(total - n)})  # fmt: skip
    timings = {k: sum(ro.timings.get(k, 0.0) for ro in rollouts) for k in rollouts[0].timings}
    return RolloutBatch(
        samples,
        gen,
        [[rollouts[k].parsed[g][t]] for k, g, t in picks],
        RewardInputs(**fields),
        rewards,
        {c: take(lambda r, c=c: r.components[c]) for c in rollouts[0].components},
        adv,
        metrics,
        timings,
    )
