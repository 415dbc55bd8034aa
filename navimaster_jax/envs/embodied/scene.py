"""Procedural indoor scenes from a seed: a grid of rooms joined by doors, walls, floor, ceiling and
furniture of the ObjectNav categories, every solid a yaw-rotated box (metres).

The box list is padded to a fixed count (`SceneConfig.max_boxes`) by `Scene.arrays`, so one compiled
renderer serves every scene of a config.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import NamedTuple

import numpy as np


class Category(enum.IntEnum):
    """Per-pixel category ids of the category map. Structure first, then the ObjectNav categories."""

    NONE = 0
    FLOOR = 1
    CEILING = 2
    WALL = 3
    CHAIR = 4
    BED = 5
    SOFA = 6
    TOILET = 7
    TV = 8
    PLANT = 9
    TABLE = 10


OBJECT_CATEGORIES = (
    Category.CHAIR,
    Category.BED,
    Category.SOFA,
    Category.TOILET,
    Category.TV,
    Category.PLANT,
    Category.TABLE,
)
#: Names as instructions spell them (VLMnav renames tv_monitor to "tv screen").
CATEGORY_NAMES: dict[Category, str] = {
    Category.CHAIR: "chair",
    Category.BED: "bed",
    Category.SOFA: "sofa",
    Category.TOILET: "toilet",
    Category.TV: "tv screen",
    Category.PLANT: "plant",
    Category.TABLE: "table",
}
#: (width x, height y, depth z) before jitter, and the y of the box bottom.
_SIZES = {
    Category.CHAIR: ((0.5, 0.9, 0.5), 0.0),
    Category.BED: ((1.6, 0.55, 2.0), 0.0),
    Category.SOFA: ((1.9, 0.8, 0.9), 0.0),
    Category.TOILET: ((0.45, 0.8, 0.7), 0.0),
    Category.TV: ((1.0, 0.6, 0.1), 0.7),
    Category.PLANT: ((0.4, 1.1, 0.4), 0.0),
    Category.TABLE: ((1.2, 0.75, 0.8), 0.0),
}
#: Base RGB in [0, 1], distinct per category so a policy can tell them apart.
CATEGORY_COLORS: dict[Category, tuple[float, float, float]] = {
    Category.WALL: (0.82, 0.78, 0.70),
    Category.CHAIR: (0.85, 0.45, 0.10),
    Category.BED: (0.25, 0.40, 0.85),
    Category.SOFA: (0.60, 0.15, 0.20),
    Category.TOILET: (0.95, 0.95, 0.97),
    Category.TV: (0.08, 0.08, 0.10),
    Category.PLANT: (0.15, 0.65, 0.20),
    Category.TABLE: (0.55, 0.35, 0.20),
}
TEXTURE_PLAIN, TEXTURE_STRIPES = 0, 1


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Knobs of the procedural generator.

    Attributes:
      rows, cols: room grid; every pair of adjacent rooms shares a door.
      room_size: (min, max) side length of a room, metres.
      objects_per_room: (min, max) furniture count per room.
      ceiling_height, door_width, door_height, wall_thickness: metres.
      max_boxes: padded box count (walls + lintels + furniture must fit).
    """

    rows: int = 1
    cols: int = 3
    room_size: tuple[float, float] = (3.5, 5.0)
    objects_per_room: tuple[int, int] = (2, 4)
    ceiling_height: float = 2.6
    door_width: float = 1.0
    door_height: float = 2.1
    wall_thickness: float = 0.1
    max_boxes: int = 48

    def __post_init__(self):
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"SceneConfig: rows and cols must be >= 1, got {self.rows}x{self.cols}")
        if not 0 < self.room_size[0] <= self.room_size[1]:
            raise ValueError(f"SceneConfig.room_size must be 0 < min <= max, got {self.room_size}")
        if self.room_size[0] < self.door_width + 1.0:
            raise ValueError(
                f"SceneConfig.room_size min {self.room_size[0]} too small for door_width {self.door_width}"
            )
        if not 0 <= self.objects_per_room[0] <= self.objects_per_room[1]:
            raise ValueError(
                f"SceneConfig.objects_per_room must be 0 <= min <= max, got {self.objects_per_room}"
            )


class SceneArrays(NamedTuple):
    """Padded arrays the renderer consumes; N = max_boxes."""

    center: np.ndarray  # (N, 3) float32
    half: np.ndarray  # (N, 3) float32 half extents in the box frame
    yaw: np.ndarray  # (N,) float32, rotation about +y (same compass sense as the agent yaw)
    color: np.ndarray  # (N, 3) float32 in [0, 1]
    texture: np.ndarray  # (N,) int32 TEXTURE_*
    category: np.ndarray  # (N,) int32 Category
    valid: np.ndarray  # (N,) bool, False for padding
    ceiling_height: np.ndarray  # () float32


@dataclasses.dataclass
class Scene:
    """A generated scene. Box i is instance i of the instance map.

    Attributes:
      seed: generator seed.
      center, half, yaw, category, color, texture: per-box arrays (unpadded), see SceneArrays.
      rooms: (x0, z0, x1, z1) interior rectangle of each room.
      bounds: (x0, z0, x1, z1) of the whole house interior.
      ceiling_height: metres.
    """

    seed: int
    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    category: np.ndarray
    color: np.ndarray
    texture: np.ndarray
    rooms: list[tuple[float, float, float, float]]
    bounds: tuple[float, float, float, float]
    ceiling_height: float

    @property
    def num_boxes(self) -> int:
        return int(self.center.shape[0])

    def object_ids(self, category: Category | None = None) -> list[int]:
        """Box indices of furniture (optionally of one category)."""
        cats = [int(c) for c in OBJECT_CATEGORIES] if category is None else [int(category)]
        return [i for i in range(self.num_boxes) if int(self.category[i]) in cats]

    def footprint_corners(self, i: int) -> np.ndarray:
        """(4, 2) floor (x, z) corners of box i."""
        hx, hz = float(self.half[i, 0]), float(self.half[i, 2])
        local = np.array([[-hx, -hz], [hx, -hz], [hx, hz], [-hx, hz]])
        c, s = math.cos(float(self.yaw[i])), math.sin(float(self.yaw[i]))
        # Box-local x maps to world (cos, −sin), local z to (sin, cos): the camera's right/forward at that yaw.
        rot = np.array([[c, -s], [s, c]])
        return local @ rot + self.center[i, [0, 2]]

    def arrays(self, max_boxes: int) -> SceneArrays:
        """Pads the box list to `max_boxes` for the renderer.

        Raises:
          ValueError: if the scene has more boxes than `max_boxes`.
        """
        n = self.num_boxes
        if n > max_boxes:
            raise ValueError(
                f"scene seed {self.seed} has {n} boxes > max_boxes={max_boxes}; raise SceneConfig.max_boxes"
            )
        pad = max_boxes - n

        def p(a, fill=0):
            a = np.asarray(a)
            return np.concatenate([a, np.full((pad, *a.shape[1:]), fill, a.dtype)])

        return SceneArrays(
            center=p(self.center.astype(np.float32)),
            half=p(self.half.astype(np.float32), 1.0),
            yaw=p(self.yaw.astype(np.float32)),
            color=p(self.color.astype(np.float32)),
            texture=p(self.texture.astype(np.int32)),
            category=p(self.category.astype(np.int32)),
            valid=np.arange(max_boxes) < n,
            ceiling_height=np.float32(self.ceiling_height),
        )


class _Builder:
    def __init__(self):
        self.boxes: list[tuple] = []

    def add(self, lo, hi, category, color, texture=TEXTURE_PLAIN, yaw=0.0, center=None, half=None):
        if center is None:
            lo, hi = np.asarray(lo, float), np.asarray(hi, float)
            center, half = (lo + hi) / 2, (hi - lo) / 2
        self.boxes.append(
            (np.asarray(center, float), np.asarray(half, float), float(yaw), int(category), color, texture)
        )


def generate_scene(seed: int, config: SceneConfig | None = None) -> Scene:
    """Builds a scene deterministically from `seed`.

    Args:
      seed: integer seed; the same seed and config give the same scene.
      config: generator knobs.

    Returns:
      The Scene (unpadded).
    """
    rng = np.random.default_rng(seed)
    c = config or SceneConfig()
    t = c.wall_thickness
    widths = rng.uniform(*c.room_size, size=c.cols)  # along x
    depths = rng.uniform(*c.room_size, size=c.rows)  # along z
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    zs = np.concatenate([[0.0], np.cumsum(depths)])
    b = _Builder()
    wall = CATEGORY_COLORS[Category.WALL]
    h = c.ceiling_height
    x_end, z_end = xs[-1], zs[-1]
    # Outer walls sit just outside the interior rectangle [0, x_end] × [0, z_end].
    b.add((-t, 0, -t), (x_end + t, h, 0), Category.WALL, wall, TEXTURE_STRIPES)
    b.add((-t, 0, z_end), (x_end + t, h, z_end + t), Category.WALL, wall, TEXTURE_STRIPES)
    b.add((-t, 0, 0), (0, h, z_end), Category.WALL, wall, TEXTURE_STRIPES)
    b.add((x_end, 0, 0), (x_end + t, h, z_end), Category.WALL, wall, TEXTURE_STRIPES)
    doors: list[tuple[float, float]] = []
    half_door = c.door_width / 2

    def wall_with_door(axis: str, pos: float, a0: float, a1: float):
        # A wall along `axis` ("z": constant x = pos, spanning z in [a0, a1]) with one door gap.
        d = rng.uniform(a0 + half_door + 0.3, a1 - half_door - 0.3)
        for s0, s1 in ((a0, d - half_door), (d + half_door, a1)):
            lo, hi = (pos - t / 2, 0, s0), (pos + t / 2, h, s1)
            b.add(
                lo if axis == "z" else (lo[2], 0, lo[0]),
                hi if axis == "z" else (hi[2], h, hi[0]),
                Category.WALL,
                wall,
                TEXTURE_STRIPES,
            )
        lo, hi = (pos - t / 2, c.door_height, d - half_door), (pos + t / 2, h, d + half_door)
        b.add(
            lo if axis == "z" else (lo[2], lo[1], lo[0]),
            hi if axis == "z" else (hi[2], h, hi[0]),
            Category.WALL,
            wall,
            TEXTURE_STRIPES,
        )
        doors.append((pos, d) if axis == "z" else (d, pos))

    for j in range(1, c.cols):
        for r in range(c.rows):
            wall_with_door("z", xs[j], zs[r], zs[r + 1])
    for r in range(1, c.rows):
        for j in range(c.cols):
            wall_with_door("x", zs[r], xs[j], xs[j + 1])

    rooms = []
    for r in range(c.rows):
        for j in range(c.cols):
            room = (xs[j] + t / 2, zs[r] + t / 2, xs[j + 1] - t / 2, zs[r + 1] - t / 2)
            rooms.append(tuple(float(v) for v in room))
            _furnish(b, rng, room, doors, c)
    center, half, yaw, cat, color, tex = zip(*b.boxes)
    return Scene(
        seed=int(seed),
        center=np.stack(center),
        half=np.stack(half),
        yaw=np.array(yaw),
        category=np.array(cat, np.int32),
        color=np.array(color, np.float64),
        texture=np.array(tex, np.int32),
        rooms=rooms,
        bounds=(0.0, 0.0, float(x_end), float(z_end)),
        ceiling_height=float(h),
    )


def _furnish(b: _Builder, rng: np.random.Generator, room, doors, c: SceneConfig) -> None:
    """Places furniture in one room without overlaps, keeping door zones and a walkway clear."""
    x0, z0, x1, z1 = room
    n = int(rng.integers(c.objects_per_room[0], c.objects_per_room[1] + 1))
    placed: list[tuple[float, float, float, float]] = []  # AABBs of footprints
    for _ in range(n):
        cat = OBJECT_CATEGORIES[int(rng.integers(len(OBJECT_CATEGORIES)))]
        (sx, sy, sz), bottom = _SIZES[cat]
        size = np.array([sx, sy, sz]) * rng.uniform(0.85, 1.15, size=3)
        for _attempt in range(30):
            yaw = float(rng.integers(4)) * math.pi / 2
            if cat in (Category.CHAIR, Category.PLANT):
                yaw += float(rng.uniform(-0.6, 0.6))
            ext_x = abs(math.cos(yaw)) * size[0] / 2 + abs(math.sin(yaw)) * size[2] / 2
            ext_z = abs(math.sin(yaw)) * size[0] / 2 + abs(math.cos(yaw)) * size[2] / 2
            margin = 0.05 if cat == Category.TV else 0.15
            if x1 - x0 < 2 * (ext_x + margin) or z1 - z0 < 2 * (ext_z + margin):
                continue
            cx = float(rng.uniform(x0 + ext_x + margin, x1 - ext_x - margin))
            cz = float(rng.uniform(z0 + ext_z + margin, z1 - ext_z - margin))
            box = (cx - ext_x, cz - ext_z, cx + ext_x, cz + ext_z)
            # 0.6 m clearance to other furniture leaves a walkway for an agent of radius ≤ 0.25 m.
            if any(_overlap(box, o, 0.6) for o in placed):
                continue
            if any(_overlap(box, (dx - 0.9, dz - 0.9, dx + 0.9, dz + 0.9), 0.0) for dx, dz in doors):
                continue
            placed.append(box)
            tint = rng.uniform(0.85, 1.1)
            color = tuple(float(min(1.0, v * tint)) for v in CATEGORY_COLORS[cat])
            center = (cx, bottom + size[1] / 2, cz)
            b.add(None, None, cat, color, TEXTURE_PLAIN, yaw=yaw, center=center, half=size / 2)
            break


def _overlap(a, b, gap: float) -> bool:
    return not (a[2] + gap <= b[0] or b[2] + gap <= a[0] or a[3] + gap <= b[1] or b[3] + gap <= a[1])


def scene_from_boxes(
    boxes: list[dict],
    bounds: tuple[float, float, float, float],
    *,
    ceiling_height: float = 2.6,
    seed: int = -1,
) -> Scene:
    """A hand-made scene (tests, demos): each box a dict with `lo`/`hi` corners (axis-aligned) or
    `center`/`half` (+ optional `yaw`), a `category`, and optional `color` and `texture`.

    Raises:
      ValueError: for a box without a category or with non-positive extents (the box index is named).
    """
    b = _Builder()
    for i, spec in enumerate(boxes):
        if "category" not in spec:
            raise ValueError(f"scene_from_boxes: box {i} has no 'category'")
        cat = Category(spec["category"])
        color = spec.get("color", CATEGORY_COLORS.get(cat, (0.5, 0.5, 0.5)))
        if "lo" in spec:
            lo, hi = np.asarray(spec["lo"], float), np.asarray(spec["hi"], float)
            center, half = (lo + hi) / 2, (hi - lo) / 2
        else:
            center, half = np.asarray(spec["center"], float), np.asarray(spec["half"], float)
        if np.any(half <= 0):
            raise ValueError(f"scene_from_boxes: box {i} has non-positive extents {2 * half}")
        b.add(
            None,
            None,
            cat,
            color,
            spec.get("texture", TEXTURE_PLAIN),
            yaw=spec.get("yaw", 0.0),
            center=center,
            half=half,
        )
    center, half, yaw, cat, color, tex = zip(*b.boxes)
    return Scene(
        seed=seed,
        center=np.stack(center),
        half=np.stack(half),
        yaw=np.array(yaw),
        category=np.array(cat, np.int32),
        color=np.array(color, np.float64),
        texture=np.array(tex, np.int32),
        rooms=[tuple(float(v) for v in bounds)],
        bounds=tuple(float(v) for v in bounds),
        ceiling_height=float(ceiling_height),
    )


def segment_clear(scene: Scene, a, b, margin: float = 0.02) -> bool:
    """Whether the 3-D segment a→b crosses no box (slab test in NumPy; the renderer's maths, one ray).

    The last `margin` metres before b are not tested, so a floor point right next to furniture counts as
    visible when nothing else is in the way.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.linalg.norm(b - a))
    if length <= margin:
        return True
    d = (b - a) / length
    c, s = np.cos(scene.yaw), np.sin(scene.yaw)  # (N,)
    rel = a[None, :] - scene.center  # (N, 3)
    ol = np.stack([rel[:, 0] * c - rel[:, 2] * s, rel[:, 1], rel[:, 0] * s + rel[:, 2] * c], -1)
    dl = np.stack([d[0] * c - d[2] * s, np.full_like(c, d[1]), d[0] * s + d[2] * c], -1)
    dl = np.where(np.abs(dl) < 1e-9, 1e-9, dl)
    t1, t2 = (-scene.half - ol) / dl, (scene.half - ol) / dl
    tmin, tmax = np.max(np.minimum(t1, t2), -1), np.min(np.maximum(t1, t2), -1)
    hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin < length - margin)
    return not bool(np.any(hit))
