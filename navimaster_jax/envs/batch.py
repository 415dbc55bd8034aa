"""`EnvBatch`: G environments stepped together on one task, the unit of an online GRPO group.

All G copies are reset to the same task and seed, so their first observations (and state keys) are
identical; they then diverge with the sampled actions. A turn steps only the live episodes (`live`, a
(G,) bool mask): an ended episode is never stepped again and its action is ignored. After `max_turns`
turns every episode still running ends (its info says truncated). The batch records, per episode, the
state key of every turn's state before the action (`state_keys`, for GiGPO's anchor states; map them to
ints with `online_advantages.state_ids_from_keys`) and `turn_mask()`, the (G, max_turns) mask of the
turns taken (the advantages' mask).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.actions import Action
from navimaster_jax.envs.protocol import Env, EnvObservation, ExpertAdvice

__all__ = ["BatchStep", "EnvBatch"]


class BatchStep(NamedTuple):
    """One turn of an `EnvBatch`.

    Attributes:
      observations: (G) the latest observation of each episode (unchanged for one not stepped).
      infos: (G) the step info of each stepped episode, None for the others.
      stepped: (G,) bool, which episodes acted at this turn (live before it).
      done: (G,) bool, which episodes ended at this turn.
      live: (G,) bool, which episodes are still running after it.
    """

    observations: list[EnvObservation]
    infos: list[dict[str, Any] | None]
    stepped: np.ndarray
    done: np.ndarray
    live: np.ndarray


class EnvBatch:
    """G environments of one domain on one task (see the module docstring).

    Args:
      envs: G distinct environments of one domain.
      max_turns: the turn limit of the group (each env's own `max_steps` may end an episode earlier).
    """

    def __init__(self, envs: Sequence[Env], max_turns: int):
        envs = list(envs)
        if not envs:
            raise ValueError("EnvBatch.envs is empty (need G >= 1 environments)")
        if len({id(e) for e in envs}) != len(envs):
            raise ValueError("EnvBatch.envs holds one environment twice; each copy needs its own")
        bad = [i for i, e in enumerate(envs) if not isinstance(e, Env)]
        if bad:
            raise ValueError(f"EnvBatch.envs[{bad[0]}] ({type(envs[bad[0]]).__name__}) is not an Env")
        domains = {e.domain for e in envs}
        if len(domains) != 1:
            raise ValueError(f"EnvBatch.envs mixes domains {sorted(d.name for d in domains)}")
        if isinstance(max_turns, bool) or not isinstance(max_turns, int) or max_turns < 1:
            raise ValueError(f"EnvBatch.max_turns must be an integer >= 1, got {max_turns!r}")
        self.envs, self.max_turns, self.domain = envs, max_turns, envs[0].domain
        self.turn = 0
        self.live = np.zeros(len(envs), bool)
        self.observations: list[EnvObservation] = []
        self.state_keys: list[list[Hashable]] = [[] for _ in envs]
        self._mask = np.zeros((len(envs), max_turns), bool)

    @classmethod
    def of(cls, make_env: Callable[[], Env], group_size: int, max_turns: int) -> EnvBatch:
        """`group_size` environments from `make_env()`."""
        if isinstance(group_size, bool) or not isinstance(group_size, int) or group_size < 1:
            raise ValueError(f"EnvBatch.group_size must be an integer >= 1, got {group_size!r}")
        return cls([make_env() for _ in range(group_size)], max_turns)

    @property
    def group_size(self) -> int:
        return len(self.envs)

    def reset(self, task: Any, seed: int) -> list[EnvObservation]:
        """Resets every copy to `task` in the world of `seed`; returns the G (identical) first observations."""
        self.observations = [e.reset(task, seed) for e in self.envs]
        self.turn = 0
        self.live = np.ones(len(self.envs), bool)
        self.state_keys = [[] for _ in self.envs]
        self._mask[:] = False
        return list(self.observations)

    def expert_actions(self) -> list[ExpertAdvice | None]:
        """Each live episode's expert advice from its current state; None for ended episodes."""
        return [e.expert_action() if on else None for e, on in zip(self.envs, self.live)]

    def step(self, actions: Sequence[Action | None], thoughts: Sequence[str] | None = None) -> BatchStep:
        """Steps the live episodes with their actions (entries of ended episodes are ignored).

        Args:
          actions: (G) one parsed action (or None: unparsable) per episode.
          thoughts: (G) the responses' thoughts for the history, or None (all "").

        Returns:
          BatchStep(observations, infos, stepped, done, live).

        Raises:
          ValueError: `actions` / `thoughts` do not have G entries.
          RuntimeError: no episode is live (reset first, or the group is over).
        """
        g = len(self.envs)
        thoughts = [""] * g if thoughts is None else list(thoughts)
        actions = list(actions)
        if len(actions) != g or len(thoughts) != g:
            raise ValueError(
                f"EnvBatch.step: actions and thoughts need G={g} entries, got {len(actions)} and {len(thoughts)}"
            )
        if not self.live.any():
            raise RuntimeError("EnvBatch.step: no live episode (call reset(task, seed) first)")
        stepped = self.live.copy()
        infos: list[dict[str, Any] | None] = [None] * g
        t = self.turn
        for i in np.flatnonzero(stepped):
            env = self.envs[i]
            self.state_keys[i].append(env.state_key())
            obs, done, info = env.step(actions[i], thoughts[i])
            self.observations[i], infos[i] = obs, info
            self._mask[i, t] = True
            self.live[i] = not done
        self.turn += 1
        if self.turn >= self.max_turns:
            for i in np.flatnonzero(self.live):
                infos[i]["truncated"] = True
            self.live[:] = False
        return BatchStep(list(self.observations), infos, stepped, stepped & ~self.live, self.live.copy())

    def turn_mask(self) -> np.ndarray:
        """(G, max_turns) bool: True where episode g acted at turn t."""
        return self._mask.copy()
