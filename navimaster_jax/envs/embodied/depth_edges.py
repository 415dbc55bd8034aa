"""Depth discontinuities around target pixels: the frames where the reward's depth gate θh decides.

The reward's gate (rewards/kernel.py) withholds grounding credit when the depth under the predicted point
differs from the depth under the true point by θh or more. On smooth floor a point a few pixels off is a few
centimetres off in depth, so the gate never fires. Next to an occlusion edge — an object in front of a
doorway to a far room, the edge of a table over the floor, a wall corner with the next room behind it — a
point a few pixels off lands metres nearer or farther, and the gate decides.

`depth_gap_map` measures that: per pixel, the largest |Δdepth| to any pixel within a disk of radius r.
`edge_target` is the depth-discontinuity sampler: among candidate pixels (a target mask, or the walkable
floor near a waypoint) it picks the one nearest an anchor whose neighbourhood spans at least `gap` metres.
`EdgeQuota` decides which of a run of samples should be such edge targets so that a configured fraction is
honoured in expectation (error diffusion with a random phase; a miss carries over to the next chance).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "EdgeQuota",
    "EdgeSpec",
    "check_depth_edge_settings",
    "depth_gap_at",
    "depth_gap_map",
    "edge_target",
]


class EdgeSpec(NamedTuple):
    """What a depth-edge target must satisfy (the `depth_edge_*` fields of EpisodeConfig)."""

    fraction: float  # share of targets that should sit at a depth edge
    gap: float  # metres the target's neighbourhood must span
    radius: int  # neighbourhood radius, pixels
    max_shift: float  # metres a moveto target may move from Algorithm 1's waypoint to reach an edge


def check_depth_edge_settings(
    fraction: float, gap: float, radius: int, max_shift: float, where: str = "EpisodeConfig"
) -> None:
    """Validates the depth-edge settings (see EpisodeConfig).

    Raises:
      ValueError: naming the first bad field (`{where}.depth_edge_<field>`).
    """

    def bad(field: str, want: str, value) -> ValueError:
        return ValueError(f"{where}.depth_edge_{field} must be {want}, got {value!r}")

    def finite(v) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

    if not (finite(fraction) and 0.0 <= fraction <= 1.0):
        raise bad("fraction", "a fraction in [0, 1] (0 turns depth-edge targets off)", fraction)
    if not (finite(gap) and gap > 0):
        raise bad("gap", "a finite number of metres > 0", gap)
    if not (isinstance(radius, int) and not isinstance(radius, bool) and radius >= 1):
        raise bad("radius", "an integer number of pixels ≥ 1", radius)
    if not (finite(max_shift) and max_shift > 0):
        raise bad("max_shift", "a finite number of metres > 0", max_shift)


def _disk(radius: int) -> list[tuple[int, int]]:
    r = int(radius)
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy * dy + dx * dx <= r * r]


def depth_gap_map(depth: np.ndarray, radius: int) -> np.ndarray:
    """Per pixel, max |depth(q) − depth(p)| over the pixels q within `radius` px of p (on the image).

    Args:
      depth: (H, W) metres (0 where a ray hits nothing: that is what the reward encoder reads there too).
      radius: neighbourhood radius in pixels (pixel centres at integer offsets, Euclidean).

    Returns:
      (H, W) float32 metres, ≥ 0.
    """
    d = np.asarray(depth, np.float32)
    h, w = d.shape
    r = int(radius)
    hi = np.full((h + 2 * r, w + 2 * r), -np.inf, np.float32)
    lo = np.full_like(hi, np.inf)
    hi[r : r + h, r : r + w] = d
    lo[r : r + h, r : r + w] = d
    top, bottom = d.copy(), d.copy()
    for dy, dx in _disk(r):
        top = np.maximum(top, hi[r + dy : r + dy + h, r + dx : r + dx + w])
        bottom = np.minimum(bottom, lo[r + dy : r + dy + h, r + dx : r + dx + w])
    return np.maximum(top - d, d - bottom)


def depth_gap_at(depth: np.ndarray, point, radius: int) -> float:
    """`depth_gap_map` at one continuous pixel point (x, y), read at pixel (int(y), int(x)) as the reward
    encoder reads depths."""
    d = np.asarray(depth, np.float32)
    col, row = int(point[0]), int(point[1])
    h, w = d.shape
    if not (0 <= row < h and 0 <= col < w):
        raise ValueError(f"depth_gap_at: point {tuple(point)} is outside the {w}x{h} depth map")
    r = int(radius)
    r0, r1, c0, c1 = max(0, row - r), min(h, row + r + 1), max(0, col - r), min(w, col + r + 1)
    yy, xx = np.mgrid[r0:r1, c0:c1]
    inside = (yy - row) ** 2 + (xx - col) ** 2 <= r * r
    window = d[r0:r1, c0:c1]
    return float(np.max(np.abs(window[inside] - d[row, col])))


def edge_target(
    depth: np.ndarray,
    candidates: np.ndarray,
    anchor,
    *,
    gap: float,
    radius: int,
    gaps: np.ndarray | None = None,
) -> tuple[float, float] | None:
    """The depth-discontinuity sampler: the candidate pixel nearest `anchor` whose neighbourhood spans `gap`.

    Args:
      depth: (H, W) metres.
      candidates: (H, W) bool, the pixels that are correct answers (a target mask, walkable floor).
      anchor: (x, y) pixel the choice should stay near (the mask centroid, Algorithm 1's pixel).
      gap: metres the neighbourhood of the chosen pixel must span (`depth_gap_map` ≥ gap).
      radius: neighbourhood radius in pixels.
      gaps: `depth_gap_map(depth, radius)` when the caller has it already.

    Returns:
      (x, y) integer pixel coordinates as floats (column, row), or None when no candidate qualifies. Ties
      in distance go to the first pixel in row-major order, so the choice is deterministic.
    """
    gaps = depth_gap_map(depth, radius) if gaps is None else gaps
    rows, cols = np.nonzero(np.asarray(candidates, bool) & (gaps >= gap))
    if rows.size == 0:
        return None
    k = int(np.argmin((cols + 0.5 - float(anchor[0])) ** 2 + (rows + 0.5 - float(anchor[1])) ** 2))
    return float(cols[k]), float(rows[k])


class EdgeQuota:
    """Which of a run of chances should yield a depth-edge target, so that a fraction f of them do.

    After n chances the run should hold ⌊f·n + u⌋ edge targets, u ~ U[0, 1) drawn once: the expectation is
    exactly f·n, whatever n. A chance that wanted one but found no edge pixel leaves the debt to the next.
    """

    def __init__(self, fraction: float, rng: np.random.Generator):
        self.fraction, self.phase = float(fraction), float(rng.random()) if fraction > 0 else 0.0
        self.chances, self.hits = 0, 0

    def want(self) -> bool:
        """Whether the next chance should be an edge target (call `record` after it)."""
        return self.hits < math.floor(self.fraction * (self.chances + 1) + self.phase)

    def record(self, hit: bool) -> None:
        """Counts one chance, and whether it yielded an edge target."""
        self.chances += 1
        self.hits += int(bool(hit))
