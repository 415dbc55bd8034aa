"""Online multi-turn GRPO (issue #16): its config block, the group record, the reward and the group metrics.

Each turn t of episode g is scored like an offline sample: the policy's parsed answer (mapped back to the
original frame) against the expert's advice at the state the policy actually reached
(`envs.protocol.Env.expert_action`), by the same `rewards.encode_batch` + `rewards.compute_rewards` as
offline training (GUI: the expert's target box; embodied: the depth map of the observation the policy saw).
With k_gt that kernel total (λ1·R_F + λ2·R_T + λ3·R_G, in [0, RewardConfig.max_reward]) the step reward is

  r_gt = step_weight · k_gt − step_penalty + success_reward · [t is g's last turn and g succeeded]

and these are the choices where the offline reward says nothing:

  * dead end (the expert has no action from the reached state, `ExpertAdvice.dead_end`): there is no target
    to score against, so k_gt = `dead_end_reward` (default 0). The turn stays in the episode (mask 1): the
    policy acted and the environment stepped, so its answer is trained with the advantage of its episode /
    turn / anchor group like any other turn.
  * wasted turn (unparsable, other domain, point off the image, refused by the simulator): scored by the
    kernel like any answer (unparsable: 0; a click off the image keeps format and type credit, no grounding,
    as offline). It also costs the turn: the state is unchanged and the budget shrinks (and, with a
    step_penalty, it pays it).
  * truncated episode (the turn budget spent: `EnvBatch.max_turns` or the environment's `max_steps`): a
    failure. No success reward, its step rewards stand, nothing is bootstrapped (GRPO has no critic).
  * the turns a successful episode did not need (`success_credit="absorbing"`, the default): the goal is an
    absorbing state that earns the best reward a turn can, r_max = step_weight · max(RewardConfig.max_reward,
    dead_end_reward) − step_penalty, on each of its T − L remaining turns (`turn_advantages`). Without it a
    return summing step rewards grows with the episode's length, so the episode and gigpo modes would
    favour an episode that puts the goal off (keeps earning partial step rewards instead of stopping) over
    one that succeeds at once. With it, succeeding now is never worth less than any continuation of the
    same turns (tests/test_online_advantages.py checks this by hypothesis). In the step mode an episode still
    going at turn t is compared with those already at the goal. Those turns have no tokens and get no
    advantage themselves.

The module holds what the trainer's config schema and the engine (`train.online`) share without importing
the rollout machinery (train/config.py can import `OnlineConfig` from here without a cycle): the config
block (with the task-drawing blocks `OnlineGuiConfig` and the embodied simulator's `EmbodiedConfig`), the
group record `OnlineRollout`, `score_turns` (the kernel over a group's turns), `step_rewards` (the formula
above), `turn_advantages` (with the absorbing-goal credit) and `group_metrics`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from navimaster_jax import schema
from navimaster_jax.actions import Domain, ParsedResponse
from navimaster_jax.data.collect_config import EmbodiedConfig
from navimaster_jax.data.trajectory import Sample
from navimaster_jax.envs.gui.layout import RESOLUTIONS, Geometry
from navimaster_jax.envs.gui.tasks import KINDS
from navimaster_jax.envs.protocol import (
    INVALID_OFF_IMAGE,
    INVALID_REFUSED,
    INVALID_UNPARSED,
    INVALID_WRONG_DOMAIN,
)
from navimaster_jax.online_advantages import OnlineAdvantageConfig, compute_online_advantages
from navimaster_jax.rewards import (
    RewardConfig,
    RewardInputs,
    RewardTarget,
    compute_rewards,
    encode_batch,
    reward_metrics,
)

if TYPE_CHECKING:  # models.tokenizer imports transformers: kept out of the config schema's imports
    from navimaster_jax.models.tokenizer import EncodedPrompt

__all__ = [
    "INVALID_REASONS",
    "OnlineConfig",
    "OnlineGuiConfig",
    "OnlineRollout",
    "group_metrics",
    "score_turns",
    "step_rewards",
    "turn_advantages",
]
SUCCESS_CREDIT = ("absorbing", "none")

INVALID_REASONS = (INVALID_UNPARSED, INVALID_WRONG_DOMAIN, INVALID_OFF_IMAGE, INVALID_REFUSED)


def _fraction(name: str, value: Any) -> None:
    if not (schema.is_finite_number(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class OnlineGuiConfig:
    """The GUI simulator's online tasks (`config.online.gui`): one phone and one task per group.

    Attributes:
      resolutions: phone resolutions drawn from, one per group: (width, height) pairs or names of
        envs/gui/layout.RESOLUTIONS ("1080x2400").
      scale: screenshot shrink factor in (0, 1] (the policy's pixels live in the scaled frame).
      kinds: task kinds drawn from (envs/gui/tasks.KINDS); None = all.
      p_start_in_app: probability that a task's phone starts inside some other app (envs.gui.sample_task).
      use_open_app: the expert reaches an app with open_app instead of home + icon clicks.
    """

    resolutions: tuple[Any, ...] = ((1080, 2400),)
    scale: float = 0.2
    kinds: tuple[str, ...] | None = None
    p_start_in_app: float = 0.3
    use_open_app: bool = False

    def __post_init__(self):
        if not self.resolutions:
            raise ValueError("OnlineGuiConfig.resolutions must name at least one phone resolution")
        pairs = []
        for i, r in enumerate(self.resolutions):
            if isinstance(r, str) and r in RESOLUTIONS:
                r = RESOLUTIONS[r]
            ok = isinstance(r, list | tuple) and len(r) == 2
            if not (ok and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in r)):
                raise ValueError(
                    f"OnlineGuiConfig.resolutions[{i}] must be (width, height) in pixels or one of "
                    f"{sorted(RESOLUTIONS)}, got {r!r}"
                )
            pairs.append((int(r[0]), int(r[1])))
        object.__setattr__(self, "resolutions", tuple(pairs))
        if not (schema.is_finite_number(self.scale) and 0.0 < self.scale <= 1.0):
            raise ValueError(f"OnlineGuiConfig.scale must be in (0, 1], got {self.scale!r}")
        if self.kinds is not None and not self.kinds:
            raise ValueError("OnlineGuiConfig.kinds must be None (all kinds) or name at least one kind")
        for i, r in enumerate(pairs):
            try:
                Geometry.create(r, self.scale)
            except ValueError as e:
                raise ValueError(f"OnlineGuiConfig.resolutions[{i}] at scale={self.scale}: {e}") from None
        for i, kind in enumerate(self.kinds or ()):
            if kind not in KINDS:
                raise ValueError(f"OnlineGuiConfig.kinds[{i}] must be one of {list(KINDS)}, got {kind!r}")
        _fraction("OnlineGuiConfig.p_start_in_app", self.p_start_in_app)
        if not isinstance(self.use_open_app, bool):
            raise ValueError(f"OnlineGuiConfig.use_open_app must be a bool, got {self.use_open_app!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class OnlineConfig:
    """Online multi-turn GRPO in the simulators (`config.online`; module docstring for the reward).

    Attributes:
      enabled: the trainer runs online groups instead of offline samples (read by the training loop, not
        by the engine; off by default, so a sweep's fingerprint leaves the block out while it is off).
      group_size: G, episodes per task: one `envs.batch.EnvBatch` of G copies reset to one task and seed (≥ 2).
      max_turns: T, turns per episode at most, wasted ones included: the width of the (G, T) arrays (≥ 1).
      advantage: step rewards → per-turn advantages (online_advantages.OnlineAdvantageConfig: mode
        "episode" | "step" | "gigpo", γ = gamma, ω = omega, ε, std_ddof, scale).
      success_reward: added to the reward of the last turn of an episode whose task succeeded (≥ 0).
      step_weight: the weight of the kernel's step reward k (≥ 0; 0 = the outcome reward only).
      step_penalty: subtracted from the reward of every turn taken, wasted ones included (≥ 0; 0 = off).
      dead_end_reward: k of a turn whose expert reports a dead end (no target to score against); the turn
        stays in the episode.
      success_credit: "absorbing" (a successful episode's untaken turns earn the best turn reward in the
        returns: putting the goal off never pays; module docstring) | "none" (returns sum the turns taken).
      groups_per_rollout: B, groups (tasks × G episodes) per rollout step, each trained on; one optimizer
        step per rollout step over all their turns (≥ 1).
      gui_fraction: the domain mix: ⌊B · gui_fraction + ½⌋ of every step's groups are GUI tasks, the others
        ObjectNav episodes (in [0, 1]; 1 = GUI only, 0 = embodied only).
      gui: the GUI simulator's tasks (OnlineGuiConfig: resolutions, scale, kinds).
      embodied: the embodied simulator and its ObjectNav episodes (data/collect_config.EmbodiedConfig:
        camera, scene, nav, episode, visual_target; episodes_per_scene consecutive embodied groups share a
        scene, max_attempts scenes are tried per episode).
      success_radius: metres from the nearest view point within which an embodied stop succeeds (> 0).
      filmstrip_every_steps: every N rollout steps the trainer writes a PNG strip of one sampled episode per
        domain (the frames the policy saw, left to right) to workdir/filmstrips/; None = never.
    """

    enabled: bool = False
    group_size: int = 5
    max_turns: int = 15
    advantage: OnlineAdvantageConfig = schema.block(OnlineAdvantageConfig)
    success_reward: float = 1.0
    step_weight: float = 1.0
    step_penalty: float = 0.0
    dead_end_reward: float = 0.0
    success_credit: str = "absorbing"
    groups_per_rollout: int = 4
    gui_fraction: float = 0.5
    gui: OnlineGuiConfig = schema.block(OnlineGuiConfig)
    embodied: EmbodiedConfig = schema.block(EmbodiedConfig)
    success_radius: float = 0.3
    filmstrip_every_steps: int | None = 10

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ValueError(f"OnlineConfig.enabled must be a bool, got {self.enabled!r}")
        for name, lo in (("group_size", 2), ("max_turns", 1), ("groups_per_rollout", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"OnlineConfig.{name} must be an integer ≥ {lo}, got {v!r}")
        n = self.filmstrip_every_steps
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"OnlineConfig.filmstrip_every_steps must be None or an integer ≥ 1, got {n!r}")
        if not isinstance(self.advantage, OnlineAdvantageConfig):
            raise ValueError(
                f"OnlineConfig.advantage must be an OnlineAdvantageConfig, got {type(self.advantage).__name__}"
            )
        for name in ("success_reward", "step_weight", "step_penalty"):
            v = getattr(self, name)
            if not (schema.is_finite_number(v) and v >= 0):
                raise ValueError(f"OnlineConfig.{name} must be a finite number ≥ 0, got {v!r}")
        if not schema.is_finite_number(self.dead_end_reward):
            raise ValueError(
                f"OnlineConfig.dead_end_reward must be a finite number, got {self.dead_end_reward!r}"
            )
        _fraction("OnlineConfig.gui_fraction", self.gui_fraction)
        if self.success_credit not in SUCCESS_CREDIT:
            raise ValueError(
                f"OnlineConfig.success_credit must be one of {SUCCESS_CREDIT}, got {self.success_credit!r}"
            )
        for name, cls in (("gui", OnlineGuiConfig), ("embodied", EmbodiedConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(
                    f"OnlineConfig.{name} must be an {cls.__name__}, got {type(getattr(self, name)).__name__}"
                )
        if not (schema.is_finite_number(self.success_radius) and self.success_radius > 0):
            raise ValueError(f"OnlineConfig.success_radius must be a number > 0, got {self.success_radius!r}")

    @property
    def gui_groups(self) -> int:
        """GUI groups per rollout step (the first ones; the rest are embodied)."""
        return int(self.groups_per_rollout * self.gui_fraction + 0.5)  # half up (round() rounds half even)


class OnlineRollout(NamedTuple):
    """G episodes of one task, packed into (G, T) arrays (T = OnlineConfig.max_turns; g = episode, t = turn).

    Attributes:
      domain: the group's Domain.
      seed: the seed the G copies were reset with.
      samples: [G][T] the turn's prompt-ready Sample (its action: the expert's advice; at a dead end a
        placeholder, wait / stop, that nothing scores), None where the turn was not taken.
      texts: [G][T] responses, "" where not taken.
      parsed: [G][T] ParsedResponse in the ORIGINAL frame, None where not taken.
      prompts: [G][T] the EncodedPrompt the sampler saw, None where not taken; None without a model.
      tokens, logprobs, response_mask: (G, T, L) response ids, untempered sampler log-probs and response
        mask (0 where not taken); None without a model.
      mask: (G, T) bool, the turns taken (a prefix of each row).
      state_ids: (G, T) int32 ids of the state each turn acted from (equal id = identical state, within
        the group), −1 where not taken.
      dead_end: (G, T) bool, turns whose expert reported a dead end.
      invalid: [G][T] why a turn was wasted (envs.protocol.INVALID_*) or None.
      kernel_rewards: (G, T) the reward kernel's total k (0 at dead ends and where not taken).
      components: name → (G, T), the kernel's components.
      rewards: (G, T) float32 step rewards r (online_rewards module docstring), 0 where not taken.
      advantages: (G, T) float32 per-turn advantages (config.advantage), 0 where not taken; NaN where a
        reward is not finite (so a trainer's non-finite check skips the step instead of crashing).
      reward_inputs: the kernel's RewardInputs of the G·T rows (row g·T + t, group size 1).
      success, truncated: (G,) bool, how each episode ended; lengths: (G,) int, turns taken.
      final_infos: [G] the info of each episode's last turn (embodied: distance_to_goal, path_length, …).
      timings: seconds per phase (module docstring), summed over the turns; turns: turns the group ran.
    """

    domain: Domain
    seed: int
    samples: list[list[Sample | None]]
    texts: list[list[str]]
    parsed: list[list[ParsedResponse | None]]
    prompts: list[list[EncodedPrompt | None]] | None
    tokens: np.ndarray | None
    logprobs: np.ndarray | None
    response_mask: np.ndarray | None
    mask: np.ndarray
    state_ids: np.ndarray
    dead_end: np.ndarray
    invalid: list[list[str | None]]
    kernel_rewards: np.ndarray
    components: dict[str, np.ndarray]
    rewards: np.ndarray
    advantages: np.ndarray
    reward_inputs: RewardInputs
    success: np.ndarray
    truncated: np.ndarray
    lengths: np.ndarray
    final_infos: list[dict[str, Any]]
    timings: dict[str, float]
    turns: int


def score_turns(
    samples: Sequence[Sample | None],
    parsed: Sequence[ParsedResponse | None],
    taken: np.ndarray,
    dead_end: np.ndarray,
    reward: RewardConfig,
) -> tuple[np.ndarray, dict[str, np.ndarray], RewardInputs]:
    """The reward kernel over R turn rows (one rollout each), in ONE call of fixed shape (R, 1).

    Args:
      samples: (R) each row's Sample (its action = the expert's advice), None where the turn was not taken.
      parsed: (R) each row's answer in the ORIGINAL frame, None where not taken.
      taken: (R,) bool, the turns taken.
      dead_end: (R,) bool, turns whose expert had no action (not scored).
      reward: the reward config (the offline trainer's `config.reward`).

    Returns:
      (total (R,) float32, components name → (R,), RewardInputs (R, 1)). In the inputs, `valid` marks the
      turns taken and `prompt_valid` those scored (taken, not a dead end); total and components are 0
      elsewhere (the kernel gives 0 to an unscored row).
    """
    taken, dead_end = np.asarray(taken, bool), np.asarray(dead_end, bool)
    n = len(samples)
    if not (len(parsed) == n == taken.shape[0] == dead_end.shape[0]):
        raise ValueError(
            f"score_turns: {len(samples)} samples, {len(parsed)} answers, {taken.shape[0]} taken and "
            f"{dead_end.shape[0]} dead-end flags; they must agree"
        )
    rows = np.flatnonzero(taken & ~dead_end)
    missing = [int(i) for i in rows if samples[i] is None or parsed[i] is None]
    if missing:
        raise ValueError(f"score_turns: row {missing[0]} is taken but has no sample or answer")
    compact = encode_batch(
        [[parsed[i]] for i in rows], [RewardTarget.of(samples[i]) for i in rows], batch_size=n, group_size=1
    )
    # Scored rows go to their own positions; every other row is encode_batch's padding (a copy to write).
    fields = {f: np.array(v) for f, v in encode_batch([], [], batch_size=n, group_size=1)._asdict().items()}
    for f, v in compact._asdict().items():
        fields[f][rows] = v[: len(rows)]
    fields["valid"][taken, 0] = True  # a dead end's answer is a real rollout, only unscored
    inputs = RewardInputs(**fields)
    total, comps = compute_rewards(inputs, reward)
    return np.asarray(total, np.float32)[:, 0], {k: np.asarray(v)[:, 0] for k, v in comps.items()}, inputs


def step_rewards(
    kernel: np.ndarray, mask: np.ndarray, dead_end: np.ndarray, success: np.ndarray, config: OnlineConfig
) -> np.ndarray:
    """r_gt (module docstring) from the kernel totals of one group.

    Args:
      kernel: (G, T) the kernel's totals k.
      mask: (G, T) bool, the turns taken (a prefix of each row).
      dead_end: (G, T) bool, turns whose expert had no action (k := dead_end_reward).
      success: (G,) bool, the episodes whose task succeeded.
      config: OnlineConfig.

    Returns:
      (G, T) float32, 0 where no turn was taken.
    """
    mask = np.asarray(mask, bool)
    k = np.where(
        np.asarray(dead_end, bool), np.float32(config.dead_end_reward), np.asarray(kernel, np.float32)
    )
    r = np.float32(config.step_weight) * k - np.float32(config.step_penalty)  # (G, T)
    lengths = mask.sum(-1)
    won = np.flatnonzero(np.asarray(success, bool) & (lengths > 0))
    r[won, lengths[won] - 1] += np.float32(config.success_reward)
    return np.where(mask, r, np.float32(0.0)).astype(np.float32)


def turn_advantages(
    rewards: np.ndarray,
    mask: np.ndarray,
    state_ids: np.ndarray,
    success: np.ndarray,
    config: OnlineConfig,
    max_reward: float,
) -> np.ndarray:
    """Per-turn advantages of one group, the absorbing-goal credit included (module docstring).

    Args:
      rewards: (G, T) step rewards (`step_rewards`), 0 where no turn was taken.
      mask: (G, T) bool, the turns taken (a prefix of each row).
      state_ids: (G, T) int state ids (gigpo).
      success: (G,) bool, the episodes whose task succeeded.
      config: OnlineConfig (its success_credit, step reward weights and advantage block).
      max_reward: the reward kernel's largest total (RewardConfig.max_reward).

    Returns:
      (G, T) float32, 0 at the turns not taken; all NaN when a reward of a turn taken is not finite (the
      trainer's non-finite guard then skips and counts the step).
    """
    mask = np.asarray(mask, bool)
    if not np.isfinite(np.asarray(rewards)[mask]).all():
        return np.full(mask.shape, np.nan, np.float32)
    credit = None
    if config.success_credit == "absorbing":
        best = np.float32(config.step_weight * max(max_reward, config.dead_end_reward) - config.step_penalty)
        lengths = mask.sum(-1)
        won = np.asarray(success, bool) & (lengths > 0)
        credit = won[:, None] & (np.arange(mask.shape[1])[None, :] >= lengths[:, None])  # (G, T)
        rewards = np.where(credit, best, rewards).astype(np.float32)
    adv = compute_online_advantages(rewards, mask, state_ids, config.advantage, credit)
    return np.asarray(adv, np.float32)


def group_metrics(rollouts: Sequence[OnlineRollout]) -> dict[str, float]:
    """Host floats over one or more groups (`train.online.rollout_metrics` adds `parse/*`).

    Keys: `online/*` (episodes, success overall and per domain, episode length, truncated fraction,
    return, wasted turns by reason, dead ends, the fraction of turns in an anchor group of ≥ 2, embodied
    distance_to_goal / path_length), `reward/*` (the kernel's view of the scored turns, as offline), and
    `time/online/<phase>` (seconds of all groups), `time/online/per_turn/<phase>` (per lockstep turn) and
    `time/online/env_share` ((reset + expert + env) / all phases).
    """
    if not rollouts:
        raise ValueError("group_metrics needs at least one group")
    out: dict[str, float] = {}
    succ = np.concatenate([ro.success for ro in rollouts])
    lengths = np.concatenate([ro.lengths for ro in rollouts])
    doms = np.concatenate([[int(ro.domain)] * len(ro.success) for ro in rollouts])
    out["online/episodes"] = float(len(succ))
    out["online/success"] = float(succ.mean())
    for d in Domain:
        if (doms == int(d)).any():
            out[f"online/success/{d.name.lower()}"] = float(succ[doms == int(d)].mean())
            out[f"online/episode_length/{d.name.lower()}"] = float(lengths[doms == int(d)].mean())
    turns = int(lengths.sum())
    out.update({
        "online/episode_length": float(lengths.mean()),
        "online/episode_length_max": float(lengths.max()),
        "online/truncated": float(np.concatenate([ro.truncated for ro in rollouts]).mean()),
        "online/turns": float(turns),
        "online/return": float(np.mean([r for ro in rollouts for r in ro.rewards.sum(-1)])),
        "online/dead_ends": float(sum(int(ro.dead_end.sum()) for ro in rollouts)),
    })  # fmt: skip
    reasons = [x for ro in rollouts for row in ro.invalid for x in row if x is not None]
    for reason in INVALID_REASONS:
        out[f"online/invalid/{reason}"] = float(reasons.count(reason))
    out["online/invalid_fraction"] = len(reasons) / max(turns, 1)
    anchors = sum(_anchored(ro.state_ids, ro.mask) for ro in rollouts)
    out["online/anchor_fraction"] = anchors / max(turns, 1)  # turns sharing their state with another (GiGPO)
    for key in ("distance_to_goal", "path_length"):
        vals = [f[key] for ro in rollouts for f in ro.final_infos if key in f and math.isfinite(f[key])]
        if vals:
            out[f"online/{key}"] = float(np.mean(vals))
    rows = lambda x: np.concatenate([np.asarray(x(ro)).reshape(-1, 1) for ro in rollouts])  # noqa: E731
    inputs = RewardInputs(
        *(np.concatenate([ro.reward_inputs[i] for ro in rollouts]) for i in range(len(RewardInputs._fields)))
    )
    comps = {k: rows(lambda ro, k=k: ro.components[k]) for k in rollouts[0].components}
    out.update(reward_metrics(rows(lambda ro: ro.kernel_rewards), comps, inputs))
    total = sum(sum(ro.timings.values()) for ro in rollouts)
    for phase in rollouts[0].timings:
        s = sum(ro.timings.get(phase, 0.0) for ro in rollouts)
        out[f"time/online/{phase}"] = s
        out[f"time/online/per_turn/{phase}"] = s / max(sum(ro.turns for ro in rollouts), 1)
    env = sum(ro.timings.get(k, 0.0) for ro in rollouts for k in ("reset_s", "expert_s", "env_s"))
    out["time/online/env_share"] = env / max(total, 1e-12)
    return out


def _anchored(state_ids: np.ndarray, mask: np.ndarray) -> int:
    """Turns taken whose state id occurs at least twice among the group's turns taken."""
    ids = state_ids[mask]
    _, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    return int((counts[inverse] >= 2).sum())
