"""Messages: the conversation list (scrolls), a thread with a compose field and Send, and a new-chat page
whose "To" field opens a thread by name. Long-pressing a conversation asks to delete it.
"""

from __future__ import annotations

from navimaster_jax.envs.gui.apps.common import (
    ACCENT,
    DANGER,
    below_title,
    dialog,
    keyboard_box,
    scrolled_list,
    text_field,
    title_bar,
)
from navimaster_jax.envs.gui.layout import Element, Route, Screen
from navimaster_jax.envs.gui.world import APP_COLORS, FIRST_NAMES

_AVATAR = tuple(APP_COLORS.values())


def _avatar_color(name: str) -> tuple[int, int, int]:
    return _AVATAR[sum(map(ord, name)) % len(_AVATAR)]


def _send(contact: str):
    def effect(s) -> None:
        key = f"messages/compose:{contact}"
        text = s.fields.get(key, "").strip()
        if not text:
            return  # Send on an empty field does nothing
        s.world.threads[contact].append((True, text))
        s.world.sent.append((contact, text))
        s.world.contacts.remove(contact)
        s.world.contacts.insert(0, contact)
        s.fields[key] = ""
        s.focus = None

    return effect


def _open_by_name(s, text: str) -> None:
    name = text.strip().title()
    if name in s.world.threads:
        s.fields["messages/to"] = ""
        s.replace(Route("Messages", "thread", name))


def _delete(contact: str):
    def effect(s) -> None:
        s.world.contacts.remove(contact)
        s.world.deleted.append(f"conversation:{contact}")
        s.pop()

    return effect


def _contact_rows(sim, with_snippet: bool):
    g = sim.geometry
    rows = []
    for c in sim.world.contacts:
        sub = sim.world.threads[c][-1][1] if with_snippet else "Mobile"
        e = Element(
            f"row:contact:{c}", "row", (0, 0, 0, 0), label=c, sub=sub, value="avatar", color=_avatar_color(c),
            on_click=lambda s, c=c: s.push(Route("Messages", "thread", c)),
            on_long_press=(lambda s, c=c: s.push(Route("Messages", "confirm_delete", c))) if with_snippet else None,
        )  # fmt: skip
        rows.append((e, g.dp(72)))
    return rows


def build(sim, route: Route) -> Screen:
    """Messages pages: main, thread:<contact>, new, confirm_delete:<contact> (a dialog over main)."""
    g = sim.geometry
    region = (0.0, below_title(g), float(g.width), g.content_bottom)
    if route.page in ("main", "confirm_delete"):
        els = title_bar(sim, "Messages", back=False)
        visible, scroll = scrolled_list(sim, "messages/main", region, _contact_rows(sim, True))
        fab = (
            g.width - g.dp(148),
            g.content_bottom - g.dp(72),
            g.width - g.dp(16),
            g.content_bottom - g.dp(16),
        )
        els = [
            *els,
            *visible,
            Element(
                "fab:start_chat",
                "fab",
                fab,
                label="Start chat",
                color=ACCENT,
                on_click=lambda s: s.push(Route("Messages", "new")),
            ),
        ]
        if route.page == "confirm_delete":
            c = route.param
            els += dialog(
                sim,
                "Delete conversation?",
                f"Your conversation with {c} will be deleted.",
                [("Cancel", lambda s: s.pop(), ACCENT), ("Delete", _delete(c), DANGER)],
            )
            return Screen(route.screen_id, "Messages", "Messages", els, scroll=scroll, modal=True)
        return Screen(route.screen_id, "Messages", "Messages", els, scroll=scroll)
    if route.page == "new":
        els = title_bar(sim, "New conversation")
        top = below_title(g)
        els.append(
            text_field(
                sim,
                "messages/to",
                (g.dp(16), top + g.dp(8), g.width - g.dp(16), top + g.dp(52)),
                "To: type a name",
                on_submit=_open_by_name,
            )
        )
        region = (0.0, top + g.dp(64), float(g.width), g.content_bottom)
        visible, scroll = scrolled_list(sim, "messages/new", region, _contact_rows(sim, False))
        return Screen(
            route.screen_id,
            "Messages",
            "New conversation",
            els + visible,
            scroll=scroll,
            keyboard_box=keyboard_box(sim),
        )
    c = route.param
    if c not in sim.world.threads or c not in FIRST_NAMES:
        raise KeyError(f"unknown contact {c!r} in route {route.screen_id}")
    els = title_bar(sim, c)
    kb = keyboard_box(sim)
    bottom = kb[1] if kb is not None else g.content_bottom
    fy = bottom - g.dp(60)
    y = fy - g.dp(12)
    for i, (mine, text) in enumerate(reversed(sim.world.threads[c][-6:])):
        tw = min(g.width * 0.7, g.dp(24) + len(text) * g.dp(8))
        x0 = g.width - g.dp(16) - tw if mine else g.dp(16)
        box = (x0, y - g.dp(40), x0 + tw, y)
        if box[1] < below_title(g):
            break
        els.append(Element(f"bubble:{i}", "bubble", box, label=text, value=mine))
        y -= g.dp(48)
    els.append(
        text_field(
            sim, f"messages/compose:{c}", (g.dp(12), fy, g.width - g.dp(84), fy + g.dp(48)), "Text message"
        )
    )
    els.append(
        Element(
            "btn:send",
            "button",
            (g.width - g.dp(76), fy, g.width - g.dp(12), fy + g.dp(48)),
            label="Send",
            color=ACCENT,
            on_click=_send(c),
        )
    )
    return Screen(route.screen_id, "Messages", c, els, keyboard_box=kb)
