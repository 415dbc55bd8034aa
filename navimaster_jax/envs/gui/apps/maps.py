"""Maps: a map with a search field and category chips; a search shows a loading screen (one step: the
expert waits), then a results list; a place page has Directions / Save / Call; directions have Start.
"""

from __future__ import annotations

from navimaster_jax.envs.gui.apps.common import (
    ACCENT,
    below_title,
    scrolled_list,
    text_field,
    text_page,
    title_bar,
)
from navimaster_jax.envs.gui.layout import Element, Route, Screen

CHIPS = ("Restaurant", "Cafe", "Gas station", "Pharmacy")


def _search(s, text: str) -> None:
    query = " ".join(text.split())
    if not query:
        return
    s.world.last_query = query
    s.fields["maps/search"] = ""
    s.start_loading(Route("Maps", "results", query), "Searching...")


def _toggle_save(name: str):
    def effect(s) -> None:
        saved = s.world.saved_places
        if name in saved:
            saved.remove(name)
        else:
            saved.append(name)

    return effect


def build(sim, route: Route) -> Screen:
    """Maps pages: main, results:<query>, place:<name>, directions:<name>, navigate:<name>."""
    g = sim.geometry
    w = sim.world
    full = (0.0, g.content_top, float(g.width), g.content_bottom)
    if route.page == "main":
        els = [Element("map", "map", full, label="home-area")]
        fb = (g.dp(16), g.content_top + g.dp(12), g.width - g.dp(16), g.content_top + g.dp(60))
        els.append(text_field(sim, "maps/search", fb, "Search here", on_submit=_search))
        cw = (g.width - g.dp(16)) / len(CHIPS)
        for i, chip in enumerate(CHIPS):
            box = (
                g.dp(8) + i * cw + g.dp(4),
                fb[3] + g.dp(10),
                g.dp(8) + (i + 1) * cw - g.dp(4),
                fb[3] + g.dp(42),
            )
            els.append(
                Element(f"chip:{chip}", "chip", box, label=chip, on_click=lambda s, c=chip: _search(s, c))
            )
        sheet_top = g.content_bottom - g.dp(120)
        els.append(
            Element(
                "panel:sheet",
                "panel",
                (0.0, sheet_top, float(g.width), g.content_bottom),
                color=(255, 255, 255),
            )
        )
        els.append(
            Element(
                "text:explore",
                "text",
                (g.dp(16), sheet_top + g.dp(12), g.width - g.dp(16), sheet_top + g.dp(40)),
                label="Explore nearby",
                value=16,
            )
        )
        els.append(
            Element(
                "btn:go",
                "button",
                (g.width - g.dp(120), sheet_top + g.dp(56), g.width - g.dp(16), sheet_top + g.dp(100)),
                label="Go",
                color=ACCENT,
                on_click=lambda s: None,
            )
        )
        return Screen(route.screen_id, "Maps", "Maps", els)
    if route.page == "results":
        els = title_bar(sim, route.param)
        region = (0.0, below_title(g), float(g.width), g.content_bottom)
        hits = w.search_places(route.param)
        if not hits:
            return text_page(sim, route, "Maps", "text:none", f"No results for {route.param}")
        rows = []
        for p in hits:
            sub = f"{p.rating} stars - {p.kind} - {p.address}"
            rows.append(
                (
                    Element(
                        f"row:place:{p.name}",
                        "row",
                        (0, 0, 0, 0),
                        label=p.name,
                        sub=sub,
                        value="place",
                        on_click=lambda s, n=p.name: s.push(Route("Maps", "place", n)),
                    ),
                    g.dp(76),
                )
            )
        visible, scroll = scrolled_list(sim, route.screen_id, region, rows)
        return Screen(route.screen_id, "Maps", route.param, els + visible, scroll=scroll)
    p = w.place(route.param)
    if p is None:
        raise KeyError(f"unknown place {route.param!r} in route {route.screen_id}")
    top = below_title(g)
    if route.page == "place":
        els = title_bar(sim, p.name)
        els.append(Element("map", "map", (0.0, top, float(g.width), top + g.dp(200)), label=p.name))
        cx, cy = g.width / 2, top + g.dp(100)
        els.append(Element("pin", "pin", (cx - g.dp(12), cy - g.dp(24), cx + g.dp(12), cy + g.dp(6))))
        y = top + g.dp(216)
        for i, line in enumerate((p.name, f"{p.rating} stars - {p.kind}", p.address)):
            els.append(
                Element(
                    f"text:info{i}",
                    "text",
                    (g.dp(16), y, g.width - g.dp(16), y + g.dp(28)),
                    label=line,
                    value=20 if i == 0 else 14,
                )
            )
            y += g.dp(30)
        bw = (g.width - g.dp(48)) / 3
        saved = p.name in w.saved_places
        for i, (label, effect) in enumerate(
            (
                ("Directions", lambda s: s.push(Route("Maps", "directions", p.name))),
                ("Saved" if saved else "Save", _toggle_save(p.name)),
                ("Call", lambda s: s.push(Route("Phone", "item", p.name))),
            )
        ):
            box = (
                g.dp(16) + i * (bw + g.dp(8)),
                y + g.dp(12),
                g.dp(16) + i * (bw + g.dp(8)) + bw,
                y + g.dp(56),
            )
            els.append(
                Element(
                    f"btn:{label.lower()}",
                    "button",
                    box,
                    label=label,
                    color=ACCENT if i == 0 else (95, 99, 104),
                    on_click=effect,
                )
            )
        return Screen(route.screen_id, "Maps", p.name, els)
    if route.page == "directions":
        els = title_bar(sim, "Directions")
        els.append(
            Element(
                "text:from",
                "text",
                (g.dp(16), top + g.dp(8), g.width - g.dp(16), top + g.dp(36)),
                label="Your location",
            )
        )
        els.append(
            Element(
                "text:to",
                "text",
                (g.dp(16), top + g.dp(40), g.width - g.dp(16), top + g.dp(68)),
                label=p.name,
            )
        )
        els.append(
            Element(
                "map",
                "map",
                (0.0, top + g.dp(80), float(g.width), g.content_bottom - g.dp(96)),
                label="route-" + p.name,
            )
        )
        y = g.content_bottom - g.dp(88)
        els.append(
            Element(
                "text:eta",
                "text",
                (g.dp(16), y, g.width / 2, y + g.dp(32)),
                label=f"{p.minutes} min",
                value=20,
            )
        )
        els.append(
            Element(
                "btn:start",
                "button",
                (g.width - g.dp(136), y + g.dp(8), g.width - g.dp(16), y + g.dp(56)),
                label="Start",
                color=ACCENT,
                on_click=lambda s: s.push(Route("Maps", "navigate", p.name)),
            )
        )
        return Screen(route.screen_id, "Maps", "Directions", els)
    els = title_bar(sim, f"To {p.name}")
    els.append(Element("map", "map", (0.0, top, float(g.width), g.content_bottom), label="nav-" + p.name))
    return Screen(route.screen_id, "Maps", f"To {p.name}", els)
