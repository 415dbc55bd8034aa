"""Layout helpers shared by the app screens: title bar, scrolled lists, dialogs, text fields."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from navimaster_jax.envs.gui.layout import Box, Effect, Element, Geometry, Screen, ScrollRegion, clip_box

ACCENT = (26, 115, 232)
DANGER = (217, 48, 37)


def title_bar(sim, title: str, back: bool = True) -> list[Element]:
    """The app bar (with an up-arrow that acts like navigate_back when `back`)."""
    g: Geometry = sim.geometry
    top = g.content_top
    box = (0.0, top, float(g.width), top + g.dp(56))
    out = [Element("title", "title", box, label=title, sub="back" if back else "")]
    if back:
        out.append(
            Element(
                "btn:up",
                "nav",
                (0.0, top, g.dp(52), top + g.dp(56)),
                label="Navigate up",
                on_click=lambda s: s.back(),
            )
        )
    return out


def below_title(g: Geometry) -> float:
    return g.content_top + g.dp(56)


def text_page(sim, route, app: str, element_id: str, label: str) -> Screen:
    """A page titled `route.param` holding one line of body text (an item page, a leaf, "no results")."""
    g: Geometry = sim.geometry
    els = title_bar(sim, route.param)
    y = below_title(g) + g.dp(24)
    els.append(Element(element_id, "text", (g.dp(16), y, g.width - g.dp(16), y + g.dp(24)), label=label))
    return Screen(route.screen_id, app, route.param, els)


def scrolled_list(
    sim, key: str, region: Box, rows: Sequence[tuple[Element, float]]
) -> tuple[list[Element], ScrollRegion]:
    """Lays rows out top to bottom inside `region`, shifted by the route's scroll offset and clipped.

    Args:
      sim: the simulator (for its geometry and the stored scroll offset of `key`).
      key: the scroll state key (one per list screen).
      region: the visible viewport box.
      rows: (element with a placeholder box, row height in pixels) in content order.

    Returns:
      (visible elements with clipped boxes, the ScrollRegion). The region's `content` maps every row id
      to its unscrolled (y0, y1) so a solver can tell where an off-screen row is.
    """
    x0, y0, x1, y1 = region
    content: dict[str, tuple[float, float]] = {}
    y = 0.0
    for e, h in rows:
        content[e.id] = (y, y + h)
        y += h
    max_off = max(0.0, y - (y1 - y0))
    off = min(max(sim.scroll_offset(key), 0.0), max_off)
    visible = []
    for e, _ in rows:
        c0, c1 = content[e.id]
        full = (x0, y0 + c0 - off, x1, y0 + c1 - off)
        box = clip_box(full, region)
        if box is not None:
            visible.append(dataclasses.replace(e, box=box, full_box=full, clip=region))
    return visible, ScrollRegion(key, region, "y", off, max_off, content)


def text_field(sim, key: str, box: Box, hint: str, on_submit=None) -> Element:
    """A text field bound to the simulator's field buffer `key`."""
    return Element(
        f"field:{key}", "text_field", box, label=hint, value=sim.field_text(key),
        sub="focused" if sim.focus == key else "", on_submit=on_submit,
    )  # fmt: skip


def dialog(
    sim, title: str, message: str, buttons: Sequence[tuple[str, Effect, tuple[int, int, int]]]
) -> list[Element]:
    """A centred confirm dialog; its buttons are the only hit-testable elements (Screen.modal)."""
    g: Geometry = sim.geometry
    w, h = g.width - g.dp(64), g.dp(168)
    x0, y0 = g.dp(32), (g.height - h) / 2
    out = [Element("dialog", "dialog", (x0, y0, x0 + w, y0 + h), label=title, sub=message)]
    bw = g.dp(88)
    bx = x0 + w - g.dp(16)
    for i, (label, effect, color) in enumerate(reversed(list(buttons))):
        box = (bx - bw * (i + 1), y0 + h - g.dp(56), bx - bw * i, y0 + h - g.dp(12))
        out.append(
            Element(f"dialog:{label.lower()}", "text_button", box, label=label, on_click=effect, color=color)
        )
    return out


def keyboard_box(sim) -> Box | None:
    """Where the keyboard sits when a field has focus."""
    if sim.focus is None:
        return None
    g: Geometry = sim.geometry
    return (0.0, g.content_bottom - g.dp(220), float(g.width), g.content_bottom)


def generic_rows(g: Geometry, prefix: str, labels: Sequence[str], effect_for) -> list[tuple[Element, float]]:
    """Plain two-line list rows, each clicking into `effect_for(label)`."""
    rows = []
    for i, label in enumerate(labels):
        e = Element(
            f"{prefix}:{label}",
            "row",
            (0, 0, 0, 0),
            label=label,
            sub=f"{label.split()[0]} details {i + 1}",
            on_click=effect_for(label),
        )
        rows.append((e, g.dp(64)))
    return rows
