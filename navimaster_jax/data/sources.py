"""The table of collection sources and its helpers, shared by `data/collect.py` and `data/gui_sources.py`.

A source is `fn(config, seed, start_index) -> Iterator[Trajectory]` yielding episodes start_index,
start_index + 1, … in order, each with `episode_id = episode_id(name, index)`. This module imports no
source, so source modules and the collection driver both depend on it and never on each other.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from navimaster_jax.data.trajectory import Trajectory

SourceFn = Callable[[Any, int, int], Iterator[Trajectory]]
SOURCES: dict[str, SourceFn] = {}


def register_source(name: str) -> Callable[[SourceFn], SourceFn]:
    """Decorator adding a generator to SOURCES under `name`."""

    def deco(fn: SourceFn) -> SourceFn:
        SOURCES[name] = fn
        return fn

    return deco


def episode_id(name: str, index: int) -> str:
    """The episode id of episode `index` of source `name` (the resume point is parsed back from it)."""
    return f"{name}-{index:06d}"
