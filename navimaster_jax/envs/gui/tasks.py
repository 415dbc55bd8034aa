"""Tasks of the GUI simulator: what to do (instruction), how the phone starts (setup) and when it is done.

A `Task` is plain data (JSON-serialisable via `to_dict`), so a trajectory records the task it solves and
`GuiSimulator.reset(task)` rebuilds the exact starting state from it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from navimaster_jax.envs.gui.apps.calculator import evaluate_expression
from navimaster_jax.envs.gui.apps.settings import SWITCH_PAGE
from navimaster_jax.envs.gui.layout import Route
from navimaster_jax.envs.gui.world import DECOY_APPS, MAIN_APPS, SWITCH_NAMES, WorldState

KINDS = (
    "switch", "maps_search", "maps_directions", "maps_save", "send_message",
    "delete_conversation", "calculate", "open_file", "delete_file",
)  # fmt: skip
MESSAGES = (
    "hello",
    "I am on my way",
    "running late",
    "see you at 5",
    "thanks!",
    "call me back",
    "happy birthday",
)


@dataclasses.dataclass(frozen=True)
class Task:
    """One task.

    Attributes:
      kind: one of KINDS.
      instruction: the user instruction I.
      app: the app the task is solved in.
      params: kind-specific parameters (switch/on, query/place, contact/text, expr/result, file).
      setup: overrides applied at reset: {"switches": {...}, "calc_expr": str, "start_app": str,
        "start_page": [page, param]} (start_page: a page of start_app pushed over its main page).
    """

    kind: str
    instruction: str
    app: str
    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    setup: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Task.kind {self.kind!r} is not one of {KINDS}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Task:
        return cls(**d)


def apply_setup(task: Task, sim) -> None:
    """Applies `task.setup` to a freshly reset simulator."""
    w: WorldState = sim.world
    for name, on in task.setup.get("switches", {}).items():
        if name not in w.switches:
            raise ValueError(f"Task.setup.switches: unknown switch {name!r}")
        w.switches[name] = bool(on)
    w.calc_expr = str(task.setup.get("calc_expr", w.calc_expr))
    start = task.setup.get("start_app")
    if start and not sim.launch(start):
        raise ValueError(f"Task.setup.start_app: app {start!r} is not installed")
    page = task.setup.get("start_page")
    if page:
        if not start:
            raise ValueError("Task.setup.start_page needs Task.setup.start_app")
        sim.push(Route(start, str(page[0]), str(page[1])))


def is_success(task: Task, sim) -> bool:
    """Whether the simulator's state completes `task`."""
    w: WorldState = sim.world
    p = task.params
    top: Route = sim.top
    k = task.kind
    if k == "switch":
        return w.switches[p["switch"]] == p["on"]
    if k == "maps_search":
        return (
            sim.loading is None
            and top.app == "Maps"
            and top.page == "results"
            and p["query"].lower() in top.param.lower()
        )
    if k == "maps_directions":
        return top.app == "Maps" and top.page in ("directions", "navigate") and top.param == p["place"]
    if k == "maps_save":
        return p["place"] in w.saved_places
    if k == "send_message":
        want = " ".join(p["text"].split()).casefold()
        return any(c == p["contact"] and " ".join(t.split()).casefold() == want for c, t in w.sent)
    if k == "delete_conversation":
        return f"conversation:{p['contact']}" in w.deleted
    if k == "calculate":
        return w.calc_done and w.calc_expr == p["result"]
    if k == "open_file":
        return top.app == "Files" and top.page == "viewer" and top.param == p["file"]
    return p["file"] in w.deleted  # delete_file


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def sample_task(
    rng: np.random.Generator,
    world: WorldState,
    kinds: tuple[str, ...] | None = None,
    p_start_in_app: float = 0.3,
) -> Task:
    """Draws a task that `world` can host and that is not already done at the start.

    Args:
      rng: the random generator (the only randomness).
      world: the simulator's initial world (contacts, places and files come from it).
      kinds: restrict to these kinds (default: all of KINDS).
      p_start_in_app: probability that the phone starts inside some other app instead of the launcher.

    Returns:
      The Task.
    """
    kinds = tuple(kinds or KINDS)
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ValueError(f"unknown task kinds {bad}; choose from {KINDS}")
    kind = _pick(rng, kinds)
    setup: dict[str, Any] = {}
    if kind == "switch":
        sw = _pick(rng, ("wifi", "bluetooth", "airplane", "dark_theme", "location"))
        on = bool(rng.random() < 0.6)
        setup["switches"] = {sw: not on}
        if on and sw in ("wifi", "bluetooth"):
            setup["switches"]["airplane"] = False
        name = SWITCH_NAMES[sw]
        verb = "on" if on else "off"
        instr = _pick(
            rng,
            (
                f"Open Settings and turn {verb} {name}",
                f"Turn {verb} {name}",
                f"{'Enable' if on else 'Disable'} {name} in the Settings app",
            ),
        )
        task = Task(kind, instr, "Settings", {"switch": sw, "on": on}, setup)
    elif kind == "maps_search":
        q = _pick(rng, ("cafe", "restaurant", "pharmacy", "gas station", "museum", "park", "supermarket"))
        art = "an" if q[0] in "aeiou" else "a"
        instr = _pick(
            rng,
            (
                f"Search Maps for {art} {q}",
                f"Find {art} {q} nearby using Maps",
                f"Look up {q} locations in Google Maps",
            ),
        )
        task = Task(kind, instr, "Maps", {"query": q}, setup)
    elif kind in ("maps_directions", "maps_save"):
        place = world.places[int(rng.integers(len(world.places)))]
        by_kind = rng.random() < 0.4 and world.search_places(place.kind)[0].name == place.name
        query = place.kind if by_kind else place.name
        if kind == "maps_directions":
            instr = (
                f"Get directions to the best rated {place.kind} nearby in Maps"
                if by_kind
                else _pick(
                    rng, (f"Get directions to {place.name} using Maps", f"Show me the route to {place.name}")
                )
            )
        else:
            instr = (
                f"Save the best rated {place.kind} nearby in Maps"
                if by_kind
                else _pick(rng, (f"Save {place.name} to my places in Maps", f"Bookmark {place.name} in Maps"))
            )
        task = Task(kind, instr, "Maps", {"query": query, "place": place.name}, setup)
    elif kind == "send_message":
        contact = _pick(rng, world.contacts)
        text = _pick(rng, MESSAGES)
        instr = _pick(
            rng,
            (
                f"Send '{text}' to {contact}",
                f"Text {contact} saying '{text}'",
                f"Message {contact} in Messages: {text}",
            ),
        )
        task = Task(
            kind,
            instr,
            "Messages",
            {"contact": contact, "text": text, "via_new_chat": bool(rng.random() < 0.25)},
            setup,
        )
    elif kind == "delete_conversation":
        contact = _pick(rng, world.contacts)
        task = Task(
            kind,
            f"Delete my conversation with {contact} in Messages",
            "Messages",
            {"contact": contact},
            setup,
        )
    elif kind == "calculate":
        a, b = int(rng.integers(2, 100)), int(rng.integers(2, 100))
        op = _pick(rng, ("+", "-", "x"))
        expr = f"{a}{op}{b}"
        if rng.random() < 0.4:
            setup["calc_expr"] = str(int(rng.integers(1, 1000)))  # a leftover number to clear first
        spoken = {"+": "plus", "-": "minus", "x": "times"}[op]
        instr = _pick(
            rng,
            (
                f"Use the Calculator to compute {a} {op.replace('x', '*')} {b}",
                f"What is {a} {spoken} {b}? Use the Calculator",
            ),
        )
        task = Task(kind, instr, "Calculator", {"expr": expr, "result": evaluate_expression(expr)}, setup)
    else:
        f = world.files[int(rng.integers(len(world.files)))].name
        if kind == "open_file":
            instr = _pick(rng, (f"Open {f} in Files", f"Open the file {f}"))
        else:
            instr = _pick(rng, (f"Delete {f} from Files", f"Remove the file {f} from my phone"))
        task = Task(kind, instr, "Files", {"file": f}, setup)
    if rng.random() < p_start_in_app:
        page = _wrong_page(rng, task, world) if rng.random() < 0.5 else None
        if page is not None:
            # inside the right app but on a page off the path: the expert has to back out
            task.setup.update(start_app=task.app, start_page=list(page))
        else:
            others = [a for a in (*MAIN_APPS, *DECOY_APPS) if a != task.app]
            task.setup["start_app"] = _pick(rng, others)
    return task


def _wrong_page(rng: np.random.Generator, task: Task, world: WorldState) -> tuple[str, str] | None:
    """A sub-page of the task's app that is not on the expert's path, or None (single-page apps)."""
    p = task.params
    if task.app == "Settings":
        return (
            _pick(
                rng,
                [
                    pg
                    for pg in ("apps", "battery", "storage", "sound", "about")
                    if pg != SWITCH_PAGE[p["switch"]]
                ],
            ),
            "",
        )
    if task.app == "Messages":
        return ("thread", _pick(rng, [c for c in world.contacts if c != p["contact"]]))
    if task.app == "Files":
        return ("viewer", _pick(rng, [f.name for f in world.files if f.name != p["file"]]))
    if task.app == "Maps":
        return ("place", _pick(rng, [pl.name for pl in world.places if pl.name != p.get("place")]))
    return None
