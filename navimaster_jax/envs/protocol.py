"""One environment protocol over the GUI and embodied simulators, for online multi-turn rollouts.

An `Env` is reset to a task in a world drawn from a seed and stepped with one `Action` per turn:

  * `reset(task, seed) -> EnvObservation`; `step(action, thought="") -> EnvStep(observation, done, info)`;
  * `state_key()`: an exact, hashable key of the current state (GiGPO's anchor states compare them);
  * `expert_action() -> ExpertAdvice`: the expert's next action from the CURRENT state (the online reward
    target), or an explicit dead end when the expert's script has no move from here.

Wasted turns: an unparsable answer (`None`), an action of the other domain, or a point off the image
(`INVALID_UNPARSED`, `INVALID_WRONG_DOMAIN`, `INVALID_OFF_IMAGE`), or an action the simulator refuses
(`INVALID_REFUSED`, e.g. a moveto onto a pixel without depth) costs the turn: the turn counter advances,
the state does not change, `info["invalid"]` names the reason, and nothing raises. Only accepted actions
enter the history the prompt shows. Stepping (or asking the expert) after `done` is a caller error and
raises RuntimeError.

Adapters: `GuiEnv` (here, over `envs.gui.GuiSimulator` and its `ExpertSolver`) and
`data.online_envs.ObjectNavEnv` (over `envs.embodied.ProceduralSimulator`; it lives in data/ because its
expert is Algorithm 1, `data.visual_target`, which envs/ may not import). Both share `EnvBase`'s
bookkeeping. `envs.batch.EnvBatch` steps G copies of one task together.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Hashable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from navimaster_jax.actions import EMBODIED_ACTIONS, GUI_ACTIONS, Action, Domain
from navimaster_jax.data.trajectory import Sample
from navimaster_jax.envs.gui.expert import ExpertSolver
from navimaster_jax.envs.gui.simulator import GuiSimulator
from navimaster_jax.envs.gui.tasks import Task

__all__ = [
    "INVALID_OFF_IMAGE",
    "INVALID_REFUSED",
    "INVALID_UNPARSED",
    "INVALID_WRONG_DOMAIN",
    "Env",
    "EnvBase",
    "EnvObservation",
    "EnvStep",
    "ExpertAdvice",
    "GuiEnv",
    "invalid_reason",
]

INVALID_UNPARSED = "unparsed"
INVALID_WRONG_DOMAIN = "wrong_domain"
INVALID_OFF_IMAGE = "off_image"
INVALID_REFUSED = "refused"
_DOMAIN_ACTIONS = {Domain.GUI: GUI_ACTIONS, Domain.EMBODIED: EMBODIED_ACTIONS}


class EnvObservation(NamedTuple):
    """What the policy is shown at one turn.

    Attributes:
      image: o_t, uint8 (H, W, 3) (read-only for the GUI; copy to modify).
      instruction: the user instruction I.
      domain: Domain.GUI or Domain.EMBODIED.
      task: the prompt template, "gui" or "navigation" (as `Sample.task`).
      history: the accepted (thought, action) pairs so far, oldest first (`Sample.history`).
      turn: turns taken so far, wasted ones included.
      depth: h_t, float32 (H, W) metres (embodied), or None (GUI).
    """

    image: np.ndarray
    instruction: str
    domain: Domain
    task: str
    history: tuple[tuple[str, Action], ...]
    turn: int
    depth: np.ndarray | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the image."""
        return int(self.image.shape[1]), int(self.image.shape[0])

    def to_sample(
        self,
        action: Action,
        *,
        source: str,
        episode_id: str,
        target_box: tuple[float, float, float, float] | None = None,
    ) -> Sample:
        """The prompt-ready `Sample` of this turn (`data.prompts.policy_prompt` builds its prompt).

        Args:
          action: the sample's target action (online: the expert's advice; the prompt never shows it).
          source, episode_id: where the sample comes from (record keys).
          target_box: the target element's box, where known (the GUI expert's).

        Returns:
          The Sample with step_index = the turn.
        """
        return Sample(
            self.instruction, list(self.history), self.image, action, self.domain, self.task, source,
            episode_id, self.turn, depth=self.depth, target_box=target_box,
        )  # fmt: skip


class ExpertAdvice(NamedTuple):
    """The expert's next action from the current state.

    Attributes:
      action: the action, or None at a dead end (the expert has no move from this state).
      target_box: the target element's box (x0, y0, x1, y1) in pixels, where the expert knows it (GUI).
      instruction: the expert's low-level step instruction ("" when it has none).
      dead_end: why there is no action (None when there is one).
    """

    action: Action | None
    target_box: tuple[float, float, float, float] | None = None
    instruction: str = ""
    dead_end: str | None = None


class EnvStep(NamedTuple):
    """What `Env.step` returns (unpacks as (observation, done, info)).

    Attributes:
      observation: the observation after the turn.
      done: the episode ended (terminal state or turn budget).
      info: turn (turns taken), invalid (a reason or None), invalid_detail, success, truncated, plus the
        adapter's own keys.
    """

    observation: EnvObservation
    done: bool
    info: dict[str, Any]


@runtime_checkable
class Env(Protocol):
    """One episode at a time of one domain's simulator (see the module docstring)."""

    domain: Domain
    max_steps: int

    @property
    def done(self) -> bool: ...

    def reset(self, task: Any, seed: int) -> EnvObservation: ...

    def observe(self) -> EnvObservation: ...

    def step(self, action: Action | None, thought: str = "") -> EnvStep: ...

    def state_key(self) -> Hashable: ...

    def expert_action(self) -> ExpertAdvice: ...


def invalid_reason(action: Action | None, domain: Domain, size: tuple[int, int]) -> str | None:
    """Why `action` wastes a turn before the simulator sees it, or None when the simulator should run it.

    Args:
      action: the parsed action (None: the answer did not parse).
      domain: the environment's domain.
      size: (width, height) of the current image; every point must lie in [0, W) × [0, H).

    Returns:
      INVALID_UNPARSED, INVALID_WRONG_DOMAIN, INVALID_OFF_IMAGE or None.
    """
    if action is None:
        return INVALID_UNPARSED
    if action.type not in _DOMAIN_ACTIONS[domain]:
        return INVALID_WRONG_DOMAIN
    w, h = size
    for p in (action.point, action.end_point):
        if p is not None and not (0.0 <= p[0] < w and 0.0 <= p[1] < h):
            return INVALID_OFF_IMAGE
    return None


class EnvBase:
    """The adapters' shared bookkeeping: turn budget, history, wasted turns, the `Env` methods.

    A subclass sets `domain` and `prompt_task` and implements `_start(task, seed)` (validate the task and
    reset its simulator), `_frame() -> (image, depth)`, `_apply(action) -> (refusal or None, info)`,
    `_terminal()` (the state ends the episode), `_success()`, `state_key()` and `_expert()`, and may add
    `_final_info()` (keys for the info of the episode's last turn).

    Args:
      max_steps: turns per episode (wasted ones included); the episode ends when they are spent.
    """

    domain: Domain
    prompt_task: str

    def __init__(self, max_steps: int):
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"{type(self).__name__}.max_steps must be an integer >= 1, got {max_steps!r}")
        self.max_steps = max_steps
        self.instruction = ""
        self.turns = 0
        self._history: list[tuple[str, Action]] = []
        self._done = False
        self._started = False

    @property
    def done(self) -> bool:
        return self._done

    def reset(self, task: Any, seed: int) -> EnvObservation:
        """Starts `task` in the world of `seed` (see the adapter) and returns the first observation."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"{type(self).__name__}.reset: seed must be an int, got {seed!r}")
        self._start(task, int(seed))
        self.turns, self._history, self._done, self._started = 0, [], False, True
        return self.observe()

    def observe(self) -> EnvObservation:
        self._require_started()
        image, depth = self._frame()
        hist = tuple(self._history)
        return EnvObservation(image, self.instruction, self.domain, self.prompt_task, hist, self.turns, depth)

    def step(self, action: Action | None, thought: str = "") -> EnvStep:
        """One turn: runs `action`, or wastes the turn (module docstring); never raises for a bad action.

        Args:
          action: the parsed action in pixels of the current image, or None (unparsable answer).
          thought: the response's thought, kept with the action in the history.

        Returns:
          EnvStep(observation, done, info).
        """
        self._require_live("step")
        image, _ = self._frame()
        size = (int(image.shape[1]), int(image.shape[0]))
        reason, detail = invalid_reason(action, self.domain, size), None
        extra: dict[str, Any] = {}
        if reason is None:
            refusal, extra = self._apply(action)
            if refusal is not None:
                reason, detail = INVALID_REFUSED, refusal
        self.turns += 1
        if reason is None:
            self._history.append((thought, action))
        success = self._success()
        terminal = success or self._terminal()
        self._done = terminal or self.turns >= self.max_steps
        info = {"turn": self.turns, "invalid": reason, "invalid_detail": detail, "success": success,
                "truncated": self._done and not terminal, **extra}  # fmt: skip
        if self._done:
            info.update(self._final_info())
        return EnvStep(self.observe(), self._done, info)

    def expert_action(self) -> ExpertAdvice:
        """The expert's next action from the current state (a dead end is reported, never raised)."""
        self._require_live("expert_action")
        return self._expert()

    def state_key(self) -> Hashable:
        raise NotImplementedError

    def _require_started(self) -> None:
        if not self._started:
            raise RuntimeError(f"{type(self).__name__} used before reset(task, seed)")

    def _require_live(self, what: str) -> None:
        self._require_started()
        if self._done:
            raise RuntimeError(f"{type(self).__name__}.{what}: the episode is over (reset it first)")

    def _start(self, task: Any, seed: int) -> None:
        raise NotImplementedError

    def _frame(self) -> tuple[np.ndarray, np.ndarray | None]:
        raise NotImplementedError

    def _apply(self, action: Action) -> tuple[str | None, dict[str, Any]]:
        raise NotImplementedError

    def _terminal(self) -> bool:
        raise NotImplementedError

    def _success(self) -> bool:
        raise NotImplementedError

    def _expert(self) -> ExpertAdvice:
        raise NotImplementedError

    def _final_info(self) -> dict[str, Any]:
        return {}


def _freeze(v: Any) -> Any:
    """A canonical immutable form: dicts → sorted item tuples, lists and tuples → tuples, NumPy scalars →
    Python ones (a contact name may be an np.str_ on one path to a state and a str on another)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return tuple(sorted((k, _freeze(x)) for k, x in v.items()))
    if isinstance(v, list | tuple):
        return tuple(_freeze(x) for x in v)
    return v


def _route(r) -> tuple[str, str, str]:
    return (r.app, r.page, r.param)


class GuiEnv(EnvBase):
    """`Env` over `GuiSimulator`: `reset(task: envs.gui.Task, seed)`, seed = the phone's world seed.

    The episode ends when the task succeeds (`GuiSimulator.task_success`) or after `max_steps` turns.
    `expert_action` runs `ExpertSolver.next` on the current screen; where its script has no move (it
    raises: a state its script does not cover, e.g. the task's file was deleted), the advice is a dead end
    with the error as the reason.

    `state_key()` is exact: ("gui", seed, back stack as (app, page, param) triples, the loading screen or
    None, the focused field or None, non-zero scroll offsets (key, offset rounded to 1e-3 px) sorted,
    non-empty text fields (key, text) sorted, world digest), where the world digest is the blake2b-96
    hex digest of the repr of the whole `WorldState` in canonical form (dicts sorted by key, lists as
    tuples; float reprs are exact), so switches, sent messages, saved places, deleted items and the
    calculator all count, and the key is the same in every process.

    Args:
      resolution, scale: the phone frame (GuiSimulator's).
      max_steps: turns per episode.
      use_open_app: the expert reaches the app with open_app instead of home + icon clicks.
    """

    domain = Domain.GUI
    prompt_task = "gui"

    def __init__(
        self,
        resolution: tuple[int, int] | str = (1080, 2400),
        scale: float = 0.2,
        *,
        max_steps: int = 30,
        use_open_app: bool = False,
    ):
        super().__init__(max_steps)
        self.resolution, self.scale, self.use_open_app = resolution, scale, use_open_app
        self._sim: GuiSimulator | None = None
        self._solver: ExpertSolver | None = None
        self.seed: int | None = None

    @property
    def simulator(self) -> GuiSimulator:
        self._require_started()
        return self._sim

    def _start(self, task: Any, seed: int) -> None:
        if not isinstance(task, Task):
            raise ValueError(
                f"GuiEnv.reset: task must be an envs.gui.Task, got {type(task).__name__} "
                "(an embodied episode goes to data.online_envs.ObjectNavEnv)"
            )
        if self._sim is None or self._sim.seed != seed:
            # the simulator's own budget is never the binding one: EnvBase counts wasted turns too
            self._sim = GuiSimulator(seed, self.resolution, self.scale, max_steps=10**9)
        self._sim.reset(task)
        self._solver = ExpertSolver(task, self.use_open_app)
        self.instruction, self.seed = task.instruction, seed

    def _frame(self) -> tuple[np.ndarray, None]:
        return self._sim.screenshot(), None

    def _apply(self, action: Action) -> tuple[None, dict[str, Any]]:
        out = self._sim.step(action)
        return None, {k: out.info[k] for k in ("screen_id", "hit", "ignored")}

    def _terminal(self) -> bool:
        return self._sim.task_success()

    def _success(self) -> bool:
        return self._sim.task_success()

    def state_key(self) -> Hashable:
        self._require_started()
        s = self._sim
        loading = None if s.loading is None else (*_route(s.loading[0]), s.loading[1])
        scroll = tuple(sorted((k, round(v, 3)) for k, v in s.scroll.items() if v != 0.0))
        fields = tuple(sorted((k, v) for k, v in s.fields.items() if v))
        world = repr(_freeze(dataclasses.asdict(s.world))).encode()
        digest = hashlib.blake2b(world, digest_size=12).hexdigest()
        return ("gui", s.seed, tuple(_route(r) for r in s.stack), loading, s.focus, scroll, fields, digest)

    def _expert(self) -> ExpertAdvice:
        try:
            d = self._solver.next(self._sim)
        except (RuntimeError, AttributeError) as e:  # AttributeError: an element the script expects is absent
            return ExpertAdvice(None, dead_end=f"{type(e).__name__}: {e} (screen {self._sim.screen_id})")
        box = None if d.element is None else tuple(float(v) for v in d.element.box)
        return ExpertAdvice(d.action, box, d.instruction)
