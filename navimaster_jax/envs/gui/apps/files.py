"""Files: a long file list (scrolls), a viewer, selection mode by long press, and a confirm dialog before
deleting.
"""

from __future__ import annotations

from navimaster_jax.envs.gui.apps.common import ACCENT, DANGER, below_title, dialog, scrolled_list, title_bar
from navimaster_jax.envs.gui.layout import Element, Route, Screen

_EXT_COLORS = {
    ".pdf": (219, 68, 55), ".jpg": (52, 168, 83), ".png": (52, 168, 83), ".docx": (66, 133, 244),
    ".txt": (120, 120, 120), ".mp3": (156, 39, 176), ".xlsx": (15, 157, 88), ".zip": (255, 160, 0),
}  # fmt: skip


def _ext(name: str) -> str:
    return name[name.rfind(".") :] if "." in name else ""


def _delete(name: str):
    def effect(s) -> None:
        s.world.files = [f for f in s.world.files if f.name != name]
        s.world.deleted.append(name)
        s.pop()  # the dialog
        s.pop()  # selection mode

    return effect


def _rows(sim, selected: str | None):
    g = sim.geometry
    rows = []
    for f in sim.world.files:
        label = f.name
        if selected is not None:
            # in selection mode a tap moves the selection, as a single-select picker does
            click = lambda s, n=f.name: s.replace(Route("Files", "select", n))  # noqa: E731
        else:
            click = lambda s, n=f.name: s.push(Route("Files", "viewer", n))  # noqa: E731
        sub = f"{f.size_kb} kB - {f.date}" + (" - selected" if f.name == selected else "")
        e = Element(
            f"row:file:{f.name}", "row", (0, 0, 0, 0), label=label, sub=sub, value="file",
            color=_EXT_COLORS.get(_ext(f.name), (120, 120, 120)), on_click=click,
            on_long_press=(lambda s, n=f.name: s.push(Route("Files", "select", n))) if selected is None else None,
        )  # fmt: skip
        rows.append((e, g.dp(64)))
    return rows


def build(sim, route: Route) -> Screen:
    """Files pages: main, viewer:<name>, select:<name>, confirm:<name> (a dialog over select)."""
    g = sim.geometry
    region = (0.0, below_title(g), float(g.width), g.content_bottom)
    if route.page == "viewer":
        els = title_bar(sim, route.param)
        top = below_title(g)
        els.append(
            Element(
                "panel:page",
                "panel",
                (g.dp(24), top + g.dp(24), g.width - g.dp(24), g.content_bottom - g.dp(24)),
                color=(255, 255, 255),
            )
        )
        els.append(
            Element(
                "text:name",
                "text",
                (g.dp(40), top + g.dp(48), g.width - g.dp(40), top + g.dp(76)),
                label=route.param,
                value=16,
            )
        )
        return Screen(route.screen_id, "Files", route.param, els, background=(60, 64, 67))
    if route.page == "main":
        els = title_bar(sim, "Files", back=False)
        visible, scroll = scrolled_list(sim, "files/main", region, _rows(sim, None))
        return Screen(route.screen_id, "Files", "Files", els + visible, scroll=scroll)
    name = route.param
    if all(f.name != name for f in sim.world.files):
        raise KeyError(f"unknown file {name!r} in route {route.screen_id}")
    els = title_bar(sim, "1 selected")
    top = g.content_top
    els.append(
        Element(
            "btn:share",
            "text_button",
            (g.width - g.dp(176), top + g.dp(8), g.width - g.dp(96), top + g.dp(48)),
            label="Share",
            color=ACCENT,
            on_click=lambda s: None,
        )
    )
    els.append(
        Element(
            "btn:delete",
            "text_button",
            (g.width - g.dp(92), top + g.dp(8), g.width - g.dp(12), top + g.dp(48)),
            label="Delete",
            color=DANGER,
            on_click=lambda s: s.push(Route("Files", "confirm", name)),
        )
    )
    visible, scroll = scrolled_list(sim, "files/main", region, _rows(sim, name))
    els += visible
    if route.page == "confirm":
        els += dialog(
            sim,
            f"Delete {name}?",
            "This file will be deleted permanently.",
            [("Cancel", lambda s: s.pop(), ACCENT), ("Delete", _delete(name), DANGER)],
        )
        return Screen(route.screen_id, "Files", "Files", els, scroll=scroll, modal=True)
    return Screen(route.screen_id, "Files", "1 selected", els, scroll=scroll)
