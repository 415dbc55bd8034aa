"""The expert solver: a closed-loop scripted policy with privileged access to the screen's element boxes,
and `generate_expert_trajectories` which records it as `Trajectory(domain=GUI, source="gui_sim")`.

The expert looks at the current screen every step (not a precomputed plan), so it also recovers from
any starting app: it goes home (or uses open_app), swipes launcher pages, scrolls lists until the target
row is fully visible, and backs out of pages that are off its path. Every step records the target
element's box and a low-level step instruction (AndroidControl's AC-Low style).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence

import numpy as np

from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data.trajectory import Step, Trajectory
from navimaster_jax.envs.gui.apps.settings import PAGES, SWITCH_PAGE
from navimaster_jax.envs.gui.layout import Element
from navimaster_jax.envs.gui.simulator import GuiSimulator
from navimaster_jax.envs.gui.tasks import Task, sample_task
from navimaster_jax.envs.gui.world import SWITCH_NAMES


@dataclasses.dataclass
class Decision:
    """One expert step: the action, its target element (None for keys and waits), the step instruction."""

    action: Action
    element: Element | None
    instruction: str


def _pt(xy: tuple[float, float]) -> tuple[float, float]:
    # integer pixels, as a human annotator's tap would be logged
    return (float(round(xy[0])), float(round(xy[1])))


class ExpertSolver:
    """Scripted solver for the simulator's task kinds.

    Args:
      task: the task being solved.
      use_open_app: reach the app with open_app (AndroidControl style) instead of home + icon clicks.
    """

    def __init__(self, task: Task, use_open_app: bool = False):
        self.task = task
        self.use_open_app = use_open_app

    def next(self, sim: GuiSimulator) -> Decision:
        """The expert's action for the simulator's current screen."""
        t = self.task
        top = sim.top
        if sim.loading is not None:
            return Decision(Action(ActionType.WAIT), None, "Wait for the results to load")
        if sim.focus is not None:
            return Decision(Action(ActionType.NAVIGATE_BACK), None, "Close the keyboard")
        if top.app != t.app:
            if self.use_open_app:
                return Decision(Action(ActionType.OPEN_APP, text=t.app), None, f"Open the {t.app} app")
            if top.app != "home":
                return Decision(Action(ActionType.NAVIGATE_HOME), None, "Go to the home screen")
            return self._launch(sim)
        return getattr(self, f"_{t.kind}")(sim)

    # ---- generic moves -------------------------------------------------------------------------------

    def _reach(
        self,
        sim: GuiSimulator,
        element_id: str,
        instruction: str,
        kind: ActionType = ActionType.CLICK,
        text: str | None = None,
    ) -> Decision:
        """Acts on `element_id` if it is fully visible, else scrolls the list towards it."""
        scr = sim.screen
        e = scr.find(element_id)
        region = scr.scroll
        full = region.content.get(element_id) if region is not None else None
        if e is not None and (full is None or e.box[3] - e.box[1] >= 0.95 * (full[1] - full[0])):
            return Decision(Action(kind, point=_pt(e.center), text=text), e, instruction)
        if region is None or full is None:
            raise RuntimeError(
                f"expert: {element_id!r} is not on screen {scr.id} for task {self.task.instruction!r}"
            )
        x0, y0, x1, y1 = region.box
        target_mid = y0 + (full[0] + full[1]) / 2 - region.offset
        down = target_mid > (y0 + y1) / 2
        xm, a, b = (x0 + x1) / 2, y0 + 0.75 * (y1 - y0), y0 + 0.30 * (y1 - y0)
        start, end = ((xm, a), (xm, b)) if down else ((xm, b), (xm, a))  # finger up reveals content below
        label = element_id.rsplit(":", 1)[-1]
        area = Element(f"scroll:{region.key}", "scroll", region.box)
        return Decision(
            Action(ActionType.SCROLL, point=_pt(start), end_point=_pt(end), direction=Direction.DOWN if down else Direction.UP),
            area, f"Scroll {'down' if down else 'up'} to find {label}",
        )  # fmt: skip

    def _launch(self, sim: GuiSimulator) -> Decision:
        app = self.task.app
        page = sim.world.app_page(app)
        cur = int(sim.scroll_offset("home"))
        if page == -1 or page == cur:
            e = sim.screen.find(f"icon:{app}")
            return Decision(Action(ActionType.CLICK, point=_pt(e.center)), e, f"Open the {app} app")
        region = sim.screen.scroll
        x0, y0, x1, y1 = region.box
        ym = (y0 + y1) / 2
        nxt = page > cur  # a finger moving left turns to the next page: content direction RIGHT
        start, end = ((x0 + 0.8 * (x1 - x0), ym), (x0 + 0.2 * (x1 - x0), ym))
        if not nxt:
            start, end = end, start
        area = Element("scroll:home", "scroll", region.box)
        return Decision(
            Action(ActionType.SCROLL, point=_pt(start), end_point=_pt(end), direction=Direction.RIGHT if nxt else Direction.LEFT),
            area, f"Swipe {'left' if nxt else 'right'} to the {'next' if nxt else 'previous'} home screen page",
        )  # fmt: skip

    def _back(self, what: str = "") -> Decision:
        return Decision(Action(ActionType.NAVIGATE_BACK), None, f"Go back{' to ' + what if what else ''}")

    def _type(self, sim: GuiSimulator, field_key: str, text: str, instruction: str) -> Decision:
        e = sim.screen.find(f"field:{field_key}")
        return Decision(Action(ActionType.INPUT_TEXT, point=_pt(e.center), text=text), e, instruction)

    # ---- per task kind -------------------------------------------------------------------------------

    def _switch(self, sim: GuiSimulator) -> Decision:
        sw, on = self.task.params["switch"], self.task.params["on"]
        page = SWITCH_PAGE[sw]
        top = sim.top
        if top.page == "main":
            return self._reach(sim, f"row:{page}", f"Open {PAGES[page][0]}")
        if top.page == page:
            return self._reach(sim, f"switch:{sw}", f"Turn {'on' if on else 'off'} {SWITCH_NAMES[sw]}")
        return self._back()

    def _maps_query(self, sim: GuiSimulator) -> Decision | None:
        """Search for the task's query; None once its results are on screen."""
        q = self.task.params["query"]
        top = sim.top
        if top.page == "main":
            return self._type(sim, "maps/search", q, f"Search for {q}")
        if top.page == "results" and top.param == q:
            return None
        return (
            None
            if top.page in ("place", "directions") and top.param == self.task.params.get("place")
            else self._back()
        )

    def _maps_search(self, sim: GuiSimulator) -> Decision:
        d = self._maps_query(sim)
        if d is None:
            raise RuntimeError(
                f"expert: results for {self.task.params['query']!r} shown but the task is not done"
            )
        return d

    def _maps_place(self, sim: GuiSimulator, button: str, instruction: str) -> Decision:
        place = self.task.params["place"]
        d = self._maps_query(sim)
        if d is not None:
            return d
        top = sim.top
        if top.page == "results":
            return self._reach(sim, f"row:place:{place}", f"Open {place}")
        if top.page == "place":
            return self._reach(sim, f"btn:{button}", instruction)
        return self._back()

    def _maps_directions(self, sim: GuiSimulator) -> Decision:
        return self._maps_place(sim, "directions", "Tap Directions")

    def _maps_save(self, sim: GuiSimulator) -> Decision:
        return self._maps_place(sim, "save", "Tap Save")

    def _send_message(self, sim: GuiSimulator) -> Decision:
        p = self.task.params
        c, text = p["contact"], p["text"]
        top = sim.top
        if top.page == "main":
            if p.get("via_new_chat"):
                return self._reach(sim, "fab:start_chat", "Start a new chat")
            return self._reach(sim, f"row:contact:{c}", f"Open the conversation with {c}")
        if top.page == "new":
            return self._type(sim, "messages/to", c, f"Enter {c} as the recipient")
        if top.page == "thread" and top.param == c:
            key = f"messages/compose:{c}"
            if sim.field_text(key) != text:
                return self._type(sim, key, text, f"Type the message '{text}'")
            return self._reach(sim, "btn:send", "Send the message")
        return self._back()

    def _delete_conversation(self, sim: GuiSimulator) -> Decision:
        c = self.task.params["contact"]
        top = sim.top
        if top.page == "main":
            return self._reach(
                sim, f"row:contact:{c}", f"Long press the conversation with {c}", ActionType.LONG_PRESS
            )
        if top.page == "confirm_delete" and top.param == c:
            return self._reach(sim, "dialog:delete", "Confirm the deletion")
        return self._back()

    def _calculate(self, sim: GuiSimulator) -> Decision:
        w = sim.world
        want = self.task.params["expr"]
        cur = "" if w.calc_done else w.calc_expr
        if cur == want:
            key = "="
        elif want.startswith(cur):
            key = want[len(cur)]
        else:
            key = "C"
        name = {"=": "equals", "C": "clear", "x": "times", "+": "plus", "-": "minus"}.get(key, key)
        return self._reach(sim, f"key:{key}", f"Press {name}")

    def _open_file(self, sim: GuiSimulator) -> Decision:
        f = self.task.params["file"]
        if sim.top.page == "main":
            return self._reach(sim, f"row:file:{f}", f"Open {f}")
        return self._back()

    def _delete_file(self, sim: GuiSimulator) -> Decision:
        f = self.task.params["file"]
        top = sim.top
        if top.page == "main":
            return self._reach(sim, f"row:file:{f}", f"Long press {f} to select it", ActionType.LONG_PRESS)
        if top.page == "select" and top.param == f:
            return self._reach(sim, "btn:delete", "Tap Delete")
        if top.page == "confirm" and top.param == f:
            return self._reach(sim, "dialog:delete", "Confirm the deletion")
        return self._back()


def solve(
    sim: GuiSimulator, task: Task, use_open_app: bool = False, max_steps: int = 40
) -> tuple[list[Step], np.ndarray]:
    """Runs the expert on `task` from `sim.reset(task)` until success.

    Args:
      sim: the simulator (it is reset).
      task: the task.
      use_open_app: see ExpertSolver.
      max_steps: failure bound (RuntimeError past it: a solver bug, never silently cut).

    Returns:
      (steps with before-images, targets and meta; the final screenshot after the last action).
    """
    obs = sim.reset(task)
    expert = ExpertSolver(task, use_open_app)
    steps: list[Step] = []
    while not sim.task_success():
        if len(steps) >= max_steps:
            raise RuntimeError(
                f"expert did not finish {task.instruction!r} (seed {sim.seed}) in {max_steps} steps"
            )
        d = expert.next(sim)
        before, app = sim.screen_id, sim.top.app
        out = sim.step(d.action)
        e = d.element
        meta = {
            "step": len(steps), "screen_id": before, "next_screen_id": out.info["screen_id"], "app": app,
            "step_instruction": d.instruction, "element_id": e.id if e else None,
            "element_label": (e.label or e.id.rsplit(":", 1)[-1]) if e else None, "element_kind": e.kind if e else None,
        }  # fmt: skip
        box = tuple(float(v) for v in e.box) if e is not None else None
        steps.append(Step(image=obs, action=d.action, target_box=box, meta=meta))
        obs = out.screenshot
    return steps, obs


def generate_expert_trajectories(
    n: int,
    seed: int,
    resolutions: Sequence[tuple[int, int] | str] = ((1080, 2400),),
    scale: float = 1.0,
    kinds: Sequence[str] | None = None,
    p_open_app: float = 0.3,
    p_start_in_app: float = 0.3,
) -> Iterator[Trajectory]:
    """Yields `n` expert trajectories; episode k depends only on (seed, k).

    Args:
      n: number of episodes.
      seed: base seed.
      resolutions: phone resolutions to draw from (one per episode).
      scale: screenshot shrink factor (coordinates live in the scaled frame).
      kinds: task kinds to draw from (default all, tasks.KINDS).
      p_open_app: probability that the expert reaches the app via open_app.
      p_start_in_app: probability that an episode starts inside another app.

    Returns:
      Iterator of Trajectory(domain=GUI, source="gui_sim"); thoughts are "" (see data/thoughts.py).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    for k in range(n):
        rng = np.random.default_rng([seed, k])
        sim_seed = int(rng.integers(2**31 - 1))
        res = resolutions[int(rng.integers(len(resolutions)))]
        sim = GuiSimulator(sim_seed, res, scale)
        task = sample_task(rng, sim.world, tuple(kinds) if kinds else None, p_start_in_app)
        use_open_app = bool(rng.random() < p_open_app)
        steps, _ = solve(sim, task, use_open_app)
        g = sim.geometry
        meta = {
            "task": task.to_dict(),
            "sim_seed": sim_seed,
            "image_size": [g.width, g.height],
            "apps": [task.app],
            "use_open_app": use_open_app,
        }
        yield Trajectory(task.instruction, Domain.GUI, steps, "gui_sim", f"{seed}-{k}", meta)


def replay(traj: Trajectory) -> tuple[GuiSimulator, list[np.ndarray]]:
    """Rebuilds the simulator of a `gui_sim` trajectory and replays its actions.

    Args:
      traj: a trajectory from `generate_expert_trajectories` (its meta holds sim_seed, image_size, task).

    Returns:
      (the simulator after the last action, the screenshot after each step). The last frame is the
      "after" image of the final step, which the trajectory itself does not store.
    """
    try:
        w, h = traj.meta["image_size"]
        sim = GuiSimulator(int(traj.meta["sim_seed"]), (int(w), int(h)))
        task = Task.from_dict(traj.meta["task"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"trajectory {traj.episode_id!r} is not a gui_sim trajectory: meta lacks {e}"
        ) from None
    sim.reset(task)
    frames = [sim.step(s.action).screenshot for s in traj.steps]
    return sim, frames
