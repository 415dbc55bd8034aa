"""Screen model of the GUI simulator: geometry, elements, screens and navigation routes.

A screen is rebuilt from (world state, route, geometry) after every action, so it is a plain value: a list
of elements in draw order, each with a pixel box in the rendered frame and optional effects (closures over
the simulator) for click, long press and text submission. Hit testing walks the list from the top.

All layout is written in density-independent units (dp): one dp is `width / 360` pixels, so a 1080-wide
phone has 3 px per dp, as a real xxhdpi Android device does, and any resolution or scale factor reuses the
same layout code.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

Box = tuple[float, float, float, float]  # (x0, y0, x1, y1) pixels, x1/y1 exclusive
Effect = Callable[[Any], None]  # receives the GuiSimulator
SubmitEffect = Callable[[Any, str], None]

#: Real phone resolutions (width, height) in pixels.
RESOLUTIONS: dict[str, tuple[int, int]] = {
    "1080x2400": (1080, 2400),
    "1080x1920": (1080, 1920),
    "720x1280": (720, 1280),
    "1440x3120": (1440, 3120),
}


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Pixel frame of the rendered screenshots.

    Attributes:
      width: rendered width in pixels (after the scale factor).
      height: rendered height in pixels.
    """

    width: int
    height: int

    @classmethod
    def create(cls, resolution: tuple[int, int] | str, scale: float = 1.0) -> Geometry:
        """Builds the frame of a phone resolution shrunk by `scale` (e.g. 0.25 for CPU-sized screenshots).

        Args:
          resolution: (width, height) in pixels, or a key of RESOLUTIONS such as "1080x2400".
          scale: factor applied to both sides, in (0, 1].

        Returns:
          The Geometry.
        """
        if isinstance(resolution, str):
            if resolution not in RESOLUTIONS:
                raise ValueError(f"resolution {resolution!r} is not one of {sorted(RESOLUTIONS)}")
            resolution = RESOLUTIONS[resolution]
        if len(resolution) != 2:
            raise ValueError(f"resolution must be (width, height), got {resolution!r}")
        w, h = int(resolution[0]), int(resolution[1])
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"scale must be in (0, 1], got {scale}")
        w, h = round(w * scale), round(h * scale)
        if w < 120 or h < 200 or h < w:
            raise ValueError(
                f"resolution {w}x{h} after scale={scale} is not a portrait phone of at least 120x200"
            )
        return cls(w, h)

    @property
    def unit(self) -> float:
        """Pixels per dp."""
        return self.width / 360.0

    def dp(self, v: float) -> float:
        """Converts dp to pixels."""
        return v * self.unit

    @property
    def status_bar(self) -> Box:
        return (0.0, 0.0, float(self.width), self.dp(24))

    @property
    def nav_bar(self) -> Box:
        return (0.0, self.height - self.dp(40), float(self.width), float(self.height))

    @property
    def content_top(self) -> float:
        return self.dp(24)

    @property
    def content_bottom(self) -> float:
        return self.height - self.dp(40)


@dataclasses.dataclass
class Element:
    """One UI element of a screen.

    Attributes:
      id: identifier unique within the screen, stable across renders ("row:wifi", "icon:Maps").
      kind: drawing/behaviour kind: icon, row, toggle_row, button, fab, text_field, key, chip, text, title,
        bubble, dialog, tab, map, image, scroll.
      box: visible pixel box (clipped to its scroll region).
      label: the visible text (app name, row title, button text).
      sub: secondary text (row subtitle, field hint).
      value: state shown by the element (toggle on/off, field text).
      on_click, on_long_press: effects, or None when the element ignores that gesture.
      on_submit: for text fields, the effect of the enter key with the typed text (None: enter only
        commits the text).
      color: accent colour for icons/avatars/buttons.
      full_box, clip: for rows of a scrolled list, the unclipped box and the viewport: drawing uses the
        full box cut to the viewport, so a half-scrolled row looks cut, not squeezed.
    """

    id: str
    kind: str
    box: Box
    label: str = ""
    sub: str = ""
    value: Any = None
    on_click: Effect | None = None
    on_long_press: Effect | None = None
    on_submit: SubmitEffect | None = None
    color: tuple[int, int, int] = (66, 133, 244)
    full_box: Box | None = None
    clip: Box | None = None

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.box
        return ((x0 + x1) / 2.0, (y0 + y1) / 2.0)

    @property
    def interactive(self) -> bool:
        return self.on_click is not None or self.on_long_press is not None or self.kind == "text_field"


@dataclasses.dataclass
class ScrollRegion:
    """A scrollable container: `offset` pixels of content hidden above (or pages to the left).

    Attributes:
      key: scroll state key in the simulator.
      box: the viewport box (where a swipe must start).
      axis: "y" (lists, offset in pixels) or "x" (launcher pages, offset in pages).
      offset, max_offset: current and largest offset.
      content: row id -> unscrolled (y0, y1) of every row, visible or not (lists only).
    """

    key: str
    box: Box
    axis: str
    offset: float
    max_offset: float
    content: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Screen:
    """What is on the display after an action.

    Attributes:
      id: screen id, "<app>/<page>[:<param>]" (e.g. "settings/network", "messages/thread:Alice").
      app: the foreground app ("home" for the launcher).
      title: the title bar text.
      elements: elements in draw order (hit testing goes from the last one).
      scroll: the screen's scrollable region, if any.
      modal: a dialog covers the screen: only elements with `id` starting "dialog" are hit-testable.
      keyboard_box: the on-screen keyboard's box when a text field has focus.
      background: the base colour.
    """

    id: str
    app: str
    title: str
    elements: list[Element]
    scroll: ScrollRegion | None = None
    modal: bool = False
    keyboard_box: Box | None = None
    background: tuple[int, int, int] = (250, 250, 250)

    def find(self, element_id: str) -> Element | None:
        """Returns the element with this id, or None."""
        for e in self.elements:
            if e.id == element_id:
                return e
        return None

    def hit(self, x: float, y: float) -> Element | None:
        """Returns the topmost interactive element under (x, y), honouring dialogs and the keyboard."""
        if self.keyboard_box is not None and inside(self.keyboard_box, x, y):
            return None  # the keyboard swallows touches; typing goes through input_text
        for e in reversed(self.elements):
            if self.modal and not e.id.startswith("dialog"):
                continue
            if e.interactive and inside(e.box, x, y):
                return e
        return None


@dataclasses.dataclass(frozen=True)
class Route:
    """One entry of the navigation back stack: an app page and its parameter (contact, file, query...)."""

    app: str
    page: str
    param: str = ""

    @property
    def screen_id(self) -> str:
        return f"{self.app}/{self.page}" + (f":{self.param}" if self.param else "")


def inside(box: Box, x: float, y: float) -> bool:
    """Whether (x, y) lies in the half-open box."""
    return box[0] <= x < box[2] and box[1] <= y < box[3]


def clip_box(box: Box, clip: Box) -> Box | None:
    """Intersects `box` with `clip`; None when they do not overlap."""
    x0, y0 = max(box[0], clip[0]), max(box[1], clip[1])
    x1, y1 = min(box[2], clip[2]), min(box[3], clip[3])
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return None
    return (x0, y0, x1, y1)
