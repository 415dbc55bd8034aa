"""Settings: a long category list (scrolls on short screens) and sub-pages with switches.

Network & internet holds Wi-Fi and Airplane mode, Connected devices holds Bluetooth, Display holds Dark
theme, Location holds Use location. A switch row toggles when tapped anywhere, as on Android.
"""

from __future__ import annotations

from navimaster_jax.envs.gui.apps.common import below_title, generic_rows, scrolled_list, text_page, title_bar
from navimaster_jax.envs.gui.layout import Element, Route, Screen
from navimaster_jax.envs.gui.world import SWITCH_NAMES

#: page -> (title, subtitle, switches on the page, other rows)
PAGES: dict[str, tuple[str, str, tuple[str, ...], tuple[str, ...]]] = {
    "network": (
        "Network & internet",
        "Wi-Fi, mobile, data usage",
        ("wifi", "airplane"),
        ("Mobile network", "Data usage", "Hotspot", "VPN"),
    ),
    "devices": (
        "Connected devices",
        "Bluetooth, pairing",
        ("bluetooth",),
        ("Pair new device", "Connection preferences"),
    ),
    "apps": ("Apps", "Recent apps, default apps", (), ("See all apps", "Default apps", "Screen time")),
    "notifications": (
        "Notifications",
        "History, conversations",
        (),
        ("Notification history", "Conversations", "Do Not Disturb"),
    ),
    "battery": ("Battery", "85% - Should last until 10 PM", (), ("Battery Saver", "Battery usage")),
    "storage": ("Storage", "46% used - 69 GB free", (), ("Free up space", "Storage manager")),
    "sound": ("Sound & vibration", "Volume, haptics", (), ("Media volume", "Ring volume", "Vibration")),
    "display": (
        "Display",
        "Dark theme, font size",
        ("dark_theme",),
        ("Brightness level", "Screen timeout", "Font size"),
    ),
    "wallpaper": ("Wallpaper & style", "Colors, themed icons", (), ("Change wallpaper", "Themed icons")),
    "accessibility": ("Accessibility", "Display, interaction, audio", (), ("TalkBack", "Select to Speak")),
    "security": ("Security & privacy", "App security, device lock", (), ("Screen lock", "Face unlock")),
    "location": (
        "Location",
        "On - 3 apps have access",
        ("location",),
        ("App location permissions", "Location services"),
    ),
    "accounts": (
        "Passwords & accounts",
        "Saved passwords, autofill",
        (),
        ("Password manager", "Autofill service"),
    ),
    "system": ("System", "Languages, gestures, time", (), ("Languages", "Gestures", "Date & time")),
    "about": ("About phone", "Pixel 7", (), ("Device name", "Phone number", "Android version")),
}
#: which page holds each switch
SWITCH_PAGE = {sw: page for page, (_, _, sws, _) in PAGES.items() for sw in sws}


def _toggle(name: str):
    def effect(s) -> None:
        s.world.switches[name] = not s.world.switches[name]
        if name == "airplane" and s.world.switches[name]:
            s.world.switches["wifi"] = False  # airplane mode drops the radios, as on a phone
            s.world.switches["bluetooth"] = False

    return effect


def build(sim, route: Route) -> Screen:
    """Settings main list ("main"), a category page (its key), or a leaf row page ("leaf:<row>")."""
    g = sim.geometry
    region = (0.0, below_title(g), float(g.width), g.content_bottom)
    if route.page == "main":
        els = title_bar(sim, "Settings", back=False)
        rows = []
        for page, (title, sub, _, _) in PAGES.items():
            rows.append(
                (
                    Element(
                        f"row:{page}",
                        "row",
                        (0, 0, 0, 0),
                        label=title,
                        sub=sub,
                        on_click=lambda s, p=page: s.push(Route("Settings", p)),
                    ),
                    g.dp(72),
                )
            )
        visible, scroll = scrolled_list(sim, "settings/main", region, rows)
        return Screen(route.screen_id, "Settings", "Settings", els + visible, scroll=scroll)
    if route.page == "leaf":
        return text_page(sim, route, "Settings", "text:body", f"{route.param} options")
    title, _, switches, others = PAGES[route.page]
    els = title_bar(sim, title)
    rows = []
    for sw in switches:
        on = sim.world.switches[sw]
        rows.append(
            (
                Element(
                    f"switch:{sw}",
                    "toggle_row",
                    (0, 0, 0, 0),
                    label=SWITCH_NAMES[sw],
                    sub="On" if on else "Off",
                    value=on,
                    on_click=_toggle(sw),
                ),
                g.dp(72),
            )
        )
    rows += generic_rows(g, "row", others, lambda label: lambda s: s.push(Route("Settings", "leaf", label)))
    visible, scroll = scrolled_list(sim, f"settings/{route.page}", region, rows)
    return Screen(route.screen_id, "Settings", title, els + visible, scroll=scroll)
