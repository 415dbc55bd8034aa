"""The launcher: a search bar, pages of app icons (4 columns) with page dots, and a dock."""

from __future__ import annotations

from navimaster_jax.envs.gui.layout import Element, Route, Screen, ScrollRegion
from navimaster_jax.envs.gui.world import APP_COLORS

COLS = 4


def icon_boxes(
    sim,
) -> tuple[
    list[tuple[float, float, float, float]],
    list[tuple[float, float, float, float]],
    tuple[float, float, float, float],
]:
    """(page grid cell boxes, dock cell boxes, grid region box) in pixels."""
    g = sim.geometry
    cell_w = g.width / COLS
    cell_h = g.dp(92)
    top = g.content_top + g.dp(80)
    dock_top = g.content_bottom - g.dp(100)
    per_page = len(sim.world.home_pages[0]) if sim.world.home_pages else 0
    grid = []
    for i in range(max(per_page, 12)):
        r, c = divmod(i, COLS)
        grid.append((c * cell_w, top + r * cell_h, (c + 1) * cell_w, top + (r + 1) * cell_h))
    dock = [(c * cell_w, dock_top, (c + 1) * cell_w, dock_top + g.dp(92)) for c in range(COLS)]
    region = (0.0, g.content_top + g.dp(72), float(g.width), dock_top - g.dp(24))
    return grid, dock, region


def _open(app: str):
    return lambda s: s.launch(app)


def build(sim, route: Route) -> Screen:
    """The launcher page `sim.scroll_offset('home')` (an int page index)."""
    g = sim.geometry
    w = sim.world
    n_pages = len(w.home_pages)
    page = int(min(max(sim.scroll_offset("home"), 0), n_pages - 1))
    grid, dock, region = icon_boxes(sim)
    els = [
        Element("panel:wallpaper", "panel", (0.0, 0.0, float(g.width), float(g.height)), color=(38, 50, 72))
    ]
    sb = (g.dp(16), g.content_top + g.dp(16), g.width - g.dp(16), g.content_top + g.dp(60))
    els.append(
        Element("search:web", "chip", sb, label="Search the web", on_click=lambda s: s.launch("Chrome"))
    )
    for app, box in zip(w.home_pages[page], grid):
        els.append(Element(f"icon:{app}", "icon", box, label=app, on_click=_open(app), color=APP_COLORS[app]))
    dots_y = region[3] + g.dp(8)
    els.append(
        Element("dots", "dots", (0.0, dots_y, float(g.width), dots_y + g.dp(12)), value=(n_pages, page))
    )
    for app, box in zip(w.dock, dock):
        els.append(Element(f"icon:{app}", "icon", box, label=app, on_click=_open(app), color=APP_COLORS[app]))
    scroll = ScrollRegion("home", region, "x", float(page), float(n_pages - 1))
    return Screen(route.screen_id + f":{page}", "home", "Home", els, scroll=scroll, background=(38, 50, 72))
