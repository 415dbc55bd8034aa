"""Helpers shared by the GUI dataset loaders: load statistics, screenshot decoding, swipe → direction."""

from __future__ import annotations

import collections
import dataclasses
import io
from pathlib import Path

import numpy as np
from PIL import Image

from navimaster_jax.actions import Direction, direction_from_swipe


class LoaderError(ValueError):
    """A malformed source record; the message names the file, episode and field."""


@dataclasses.dataclass
class LoadStats:
    """What a loader produced and what it left out (pass one in to collect; nothing is dropped silently).

    Attributes:
      episodes: trajectories yielded.
      steps: steps yielded.
      skipped_episodes: (episode id, reason) of every episode left out.
      dropped_steps: reason → number of steps left out of otherwise kept episodes.
    """

    episodes: int = 0
    steps: int = 0
    skipped_episodes: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    dropped_steps: collections.Counter[str] = dataclasses.field(default_factory=collections.Counter)


def content_direction_from_finger(start: tuple[float, float], end: tuple[float, float]) -> Direction:
    """Content direction of a finger swipe from `start` to `end` (pixels, y down).

    The finger moving UP reveals content further DOWN (see actions/space.py), so the result is the opposite of
    the finger's dominant-axis motion; the rule itself is `actions.direction_from_swipe` (ties go to the
    vertical axis). Unlike it, no motion is an error here: a source record with no motion is malformed.

    Raises:
      ValueError: start == end (no motion, no direction).
    """
    if start[0] == end[0] and start[1] == end[1]:
        raise ValueError(f"swipe has no motion: start == end == {tuple(start)}")
    return direction_from_swipe(start, end)


def load_rgb(path: Path) -> np.ndarray:
    """Reads an image file as uint8 RGB (H, W, 3); FileNotFoundError names the path."""
    if not path.is_file():
        raise FileNotFoundError(f"missing screenshot {path}")
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def decode_rgb(data: bytes, where: str) -> np.ndarray:
    """Decodes PNG/JPEG bytes as uint8 RGB (H, W, 3); LoaderError names `where` on failure."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as e:  # PIL raises several unrelated types for bad bytes
        raise LoaderError(f"{where}: cannot decode image: {e}") from None
