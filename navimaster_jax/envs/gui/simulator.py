"""`GuiSimulator`: a closed-loop phone that a policy drives with the unified GUI actions.

State is the world (app data), a navigation back stack of routes, per-list scroll offsets, text field
buffers and the focused field. After every action the current screen is rebuilt from that state and
drawn; screenshots are pure functions of the state, so a seed and an action sequence give byte-identical
frames.

Action semantics (the paper's GUI action space plus AndroidControl's open_app / wait):
  * click / long_press: hit-tested against the element boxes of the current screen (a dialog is modal,
    the keyboard swallows touches, the navigation bar's back/home keys work); a miss does nothing.
  * input_text: with a point, taps that field, replaces its text and presses enter (the paper's
    definition); without a point, types into the focused field and presses enter. Enter submits search
    fields and only commits others. A point that is not on a text field does nothing.
  * scroll: start/end points swipe the scroll region under the start point by the finger distance
    (content direction, see actions/space.py); a direction-only scroll moves the screen's region by half a
    page. On the launcher a horizontal swipe turns the page.
  * navigate_back hides the keyboard, else pops the back stack; navigate_home returns to launcher page 0;
    open_app(name) starts the named app at its main page; wait lets a loading screen finish.
  * Embodied actions are ignored and flagged `info["invalid"]`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.actions import Action, ActionType, Direction, direction_from_swipe
from navimaster_jax.envs.gui import tasks as tasks_lib
from navimaster_jax.envs.gui.apps import build_screen
from navimaster_jax.envs.gui.apps.common import keyboard_box
from navimaster_jax.envs.gui.layout import Element, Geometry, Route, Screen, inside
from navimaster_jax.envs.gui.render import render
from navimaster_jax.envs.gui.world import WorldState, make_world

HOME = Route("home", "main")


class StepOutput(NamedTuple):
    """What `GuiSimulator.step` returns.

    Attributes:
      screenshot: uint8 (H, W, 3) frame after the action.
      done: the task succeeded or the step budget ran out.
      info: screen_id, prev_screen_id, hit (element id or None), success, steps, ignored, invalid.
    """

    screenshot: np.ndarray
    done: bool
    info: dict[str, Any]


class GuiSimulator:
    """A procedural Android phone.

    Args:
      seed: draws the phone (launcher layout, switches, contacts, places, files).
      resolution: (width, height) in pixels or a key of layout.RESOLUTIONS (default 1080x2400).
      scale: shrink factor for CPU-sized screenshots (coordinates live in the scaled frame).
      max_steps: step budget after which `done` is True.
    """

    def __init__(
        self,
        seed: int,
        resolution: tuple[int, int] | str = (1080, 2400),
        scale: float = 1.0,
        max_steps: int = 30,
    ):
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.seed = int(seed)
        self.geometry = Geometry.create(resolution, scale)
        self.max_steps = max_steps
        self._initial_world = make_world(self.seed)
        self.task: tasks_lib.Task | None = None
        self.reset(None)

    # ---- state used by the app screens -------------------------------------------------------------

    def scroll_offset(self, key: str) -> float:
        return self.scroll.get(key, 0.0)

    def field_text(self, key: str) -> str:
        return self.fields.get(key, "")

    def push(self, route: Route) -> None:
        self.stack.append(route)
        self.focus = None

    def pop(self) -> None:
        if len(self.stack) > 1:
            self.stack.pop()
        self.focus = None

    def replace(self, route: Route) -> None:
        self.stack[-1] = route
        self.focus = None

    def back(self) -> None:
        """Android back: hide the keyboard first, then leave the page (nothing on the launcher)."""
        if self.loading is not None:
            self.loading = None
        elif self.focus is not None:
            self.focus = None
        else:
            self.pop()

    def go_home(self) -> None:
        self.stack = [HOME]
        self.scroll["home"] = 0.0
        self.focus = None
        self.loading = None

    def launch(self, app: str) -> bool:
        """Starts `app` at its main page; False when no such app is installed."""
        if self.world.app_page(app) is None:
            return False
        self.stack = [HOME, Route(app, "main")]
        self.focus = None
        self.loading = None
        return True

    def start_loading(self, route: Route, text: str) -> None:
        """Shows a loading screen for one step, then `route` (pushed)."""
        self.loading = (route, text)
        self.focus = None

    # ---- public API ----------------------------------------------------------------------------------

    def reset(self, task: tasks_lib.Task | None = None) -> np.ndarray:
        """Restores the seed's phone, applies the task's setup and returns the first screenshot."""
        self.world: WorldState = self._initial_world.copy()
        self.stack: list[Route] = [HOME]
        self.scroll: dict[str, float] = {}
        self.fields: dict[str, str] = {}
        self.focus: str | None = None
        self.loading: tuple[Route, str] | None = None
        self.steps = 0
        self.task = task
        if task is not None:
            tasks_lib.apply_setup(task, self)
        self._refresh()
        return self.screenshot()

    @property
    def top(self) -> Route:
        return self.stack[-1]

    @property
    def screen(self) -> Screen:
        return self._screen

    @property
    def screen_id(self) -> str:
        return self._screen.id

    def screenshot(self) -> np.ndarray:
        """The current frame, uint8 (H, W, 3) (read-only; copy it to modify)."""
        if self._frame is None:
            frame = render(self._screen, self.geometry, self.world.switches)
            frame.setflags(write=False)
            self._frame = frame
        return self._frame

    def task_success(self) -> bool:
        """Whether the current state satisfies the task given to `reset` (False without a task)."""
        return self.task is not None and tasks_lib.is_success(self.task, self)

    def step(self, action: Action) -> StepOutput:
        """Applies one action; see the module docstring for the semantics.

        Args:
          action: an Action in pixels of the current screenshot.

        Returns:
          StepOutput(screenshot, done, info).
        """
        prev = self._screen.id
        info: dict[str, Any] = {"prev_screen_id": prev, "hit": None, "ignored": False, "invalid": False}
        t = action.type
        was_loading = self.loading is not None
        if t == ActionType.NAVIGATE_HOME:
            self.go_home()
        elif t == ActionType.NAVIGATE_BACK:
            self.back()
        elif was_loading:
            info["ignored"] = True  # the loading screen takes no input; it finishes below
        elif t in (ActionType.CLICK, ActionType.LONG_PRESS):
            info["hit"] = self._touch(action, long=t == ActionType.LONG_PRESS)
        elif t == ActionType.INPUT_TEXT:
            info["hit"] = self._type(action)
        elif t == ActionType.SCROLL:
            info["hit"] = self._scroll(action)
        elif t == ActionType.OPEN_APP:
            info["ignored"] = not self.launch(self._app_name(action.text or ""))
        elif t == ActionType.WAIT:
            pass
        else:
            info["invalid"] = True  # an embodied action on a phone: nothing happens
        if was_loading and self.loading is not None:
            route, _ = self.loading  # the load finishes during whatever step follows it
            self.loading = None
            self.push(route)
        self.steps += 1
        self._refresh()
        success = self.task_success()
        info.update(screen_id=self._screen.id, success=success, steps=self.steps)
        return StepOutput(self.screenshot(), success or self.steps >= self.max_steps, info)

    # ---- internals -----------------------------------------------------------------------------------

    def _refresh(self) -> None:
        if self.loading is not None:
            self._screen = self._loading_screen()
        else:
            self._screen = build_screen(self, self.top)
            if self.focus is not None and self._screen.keyboard_box is None:
                self._screen.keyboard_box = keyboard_box(self)
        self._frame = None

    def _loading_screen(self) -> Screen:
        g = self.geometry
        _, text = self.loading
        cy = g.height / 2
        els = [
            Element(
                "panel:loading",
                "panel",
                (0.0, g.content_top, float(g.width), g.content_bottom),
                color=(255, 255, 255),
            ),
            Element(
                "text:loading",
                "text",
                (g.width * 0.3, cy - g.dp(16), g.width * 0.9, cy + g.dp(16)),
                label=text,
                value=16,
            ),
        ]
        return Screen(f"{self.top.app}/loading", self.top.app, text, els)

    def _app_name(self, name: str) -> str:
        """Case-insensitive match of an open_app name against the installed apps."""
        wanted = name.strip().lower()
        for app in [*self.world.dock, *(a for page in self.world.home_pages for a in page)]:
            if app.lower() == wanted:
                return app
        return name

    def _touch(self, action: Action, long: bool) -> str | None:
        if action.point is None:
            return None
        x, y = action.point
        g = self.geometry
        if inside(g.nav_bar, x, y):
            third = int(3 * x / g.width)
            if not long and third == 0:
                self.back()
                return "nav:back"
            if not long and third == 1:
                self.go_home()
                return "nav:home"
            return None
        e = self._screen.hit(x, y)
        if e is None:
            return None
        if long:
            if e.on_long_press is not None:
                e.on_long_press(self)
        elif e.kind == "text_field":
            self.focus = e.id.removeprefix("field:")
        elif e.on_click is not None:
            e.on_click(self)
        return e.id

    def _type(self, action: Action) -> str | None:
        text = action.text or ""
        if action.point is not None:
            e = self._screen.hit(*action.point)
            if e is None or e.kind != "text_field":
                return e.id if e is not None else None
        else:
            if self.focus is None:
                return None
            e = self._screen.find(f"field:{self.focus}")
            if e is None:
                return None
        key = e.id.removeprefix("field:")
        self.fields[key] = text
        self.focus = None  # enter hides the keyboard
        if e.on_submit is not None:
            e.on_submit(self, text)
        return e.id

    def _scroll(self, action: Action) -> str | None:
        region = self._screen.scroll
        if region is None:
            return None
        x0, y0, x1, y1 = region.box
        if action.point is not None and action.end_point is not None:
            if not inside(region.box, *action.point):
                return None
            dx = action.end_point[0] - action.point[0]
            dy = action.end_point[1] - action.point[1]
            direction = direction_from_swipe(action.point, action.end_point)
            if max(abs(dx), abs(dy)) < self.geometry.dp(8):
                return None  # a tap-length swipe scrolls nothing
        else:
            direction = action.direction
            dx = {Direction.RIGHT: -(x1 - x0) / 2, Direction.LEFT: (x1 - x0) / 2}.get(direction, 0.0)
            dy = {Direction.DOWN: -(y1 - y0) / 2, Direction.UP: (y1 - y0) / 2}.get(direction, 0.0)
        if region.axis == "y" and direction in (Direction.UP, Direction.DOWN):
            self.scroll[region.key] = float(np.clip(region.offset - dy, 0.0, region.max_offset))
        elif (
            region.axis == "x"
            and direction in (Direction.LEFT, Direction.RIGHT)
            and abs(dx) >= 0.1 * self.geometry.width
        ):
            step = 1.0 if direction == Direction.RIGHT else -1.0
            self.scroll[region.key] = float(np.clip(region.offset + step, 0.0, region.max_offset))
        else:
            return None
        return f"scroll:{region.key}"
