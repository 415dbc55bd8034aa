"""Screen builders of the simulated apps: `build_screen(sim, route) -> Screen`."""

from __future__ import annotations

from navimaster_jax.envs.gui.apps import calculator, files, generic, home, maps, messages, settings
from navimaster_jax.envs.gui.layout import Route, Screen

_BUILDERS = {
    "home": home.build,
    "Settings": settings.build,
    "Maps": maps.build,
    "Messages": messages.build,
    "Calculator": calculator.build,
    "Files": files.build,
}


def build_screen(sim, route: Route) -> Screen:
    """Builds the screen of `route` from the simulator's world state (apps without screens are generic)."""
    return _BUILDERS.get(route.app, generic.build)(sim, route)


__all__ = ["build_screen"]
