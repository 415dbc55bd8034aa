"""Every app without its own screens: a title bar and a list of items, each opening a detail page.

These are where wrong clicks land, so a policy that opens the wrong app sees a plausible app, not a
blank screen, and has to navigate back out.
"""

from __future__ import annotations

from navimaster_jax.envs.gui.apps.common import below_title, generic_rows, scrolled_list, text_page, title_bar
from navimaster_jax.envs.gui.layout import Route, Screen

_ITEMS = {
    "Camera": ("Photo", "Video", "Portrait", "Night Sight", "Panorama"),
    "Chrome": ("New tab", "Bookmarks", "History", "Downloads", "Recent tabs", "Settings"),
    "Phone": ("Favorites", "Recents", "Contacts", "Voicemail"),
    "Mail": ("Inbox", "Starred", "Sent", "Drafts", "Spam", "Trash"),
    "Calendar": ("Today", "Team meeting", "Dentist", "Gym", "Birthday party"),
    "Clock": ("Alarm 6:30 AM", "Alarm 7:15 AM", "Timer", "Stopwatch", "Bedtime"),
}


def build(sim, route: Route) -> Screen:
    """The app's item list ("main") or an item page ("item:<name>")."""
    g = sim.geometry
    app = route.app
    if route.page == "item":
        return text_page(sim, route, app, "text:body", f"{route.param} in {app}")
    items = _ITEMS.get(app, tuple(f"{app} item {i + 1}" for i in range(6)))
    els = title_bar(sim, app, back=False)
    region = (0.0, below_title(g), float(g.width), g.content_bottom)
    rows = generic_rows(g, "row", items, lambda label: lambda s: s.push(Route(app, "item", label)))
    visible, scroll = scrolled_list(sim, f"{app}/main", region, rows)
    return Screen(route.screen_id, app, app, els + visible, scroll=scroll)
