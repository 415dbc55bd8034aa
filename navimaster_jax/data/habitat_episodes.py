"""Habitat ObjectNav episodes (HM3D v2 `content/<scene>.json.gz`) as `ObjectNavEpisode`s, for online
training and closed-loop runs in Habitat (`data.online_envs.ObjectNavEnv(simulator=HabitatSimulator(...))`).

The format (habitat-lab's ObjectNav dataset, as VLMnav reads it; shared/reference/eval_protocols.md §6.1):
a content file holds `episodes` and `goals_by_category`; an episode has `episode_id`, `scene_id`,
`start_position` [x, y, z], `start_rotation` (a quaternion [x, y, z, w] about +y), `object_category` and
`info.geodesic_distance`; its goals are `goals_by_category["<scene file name>_<category>"]`, a list of
objects with `object_id`, `position` [x, y, z] and `view_points[].agent_state.position`.

Conversion (the frames of envs/embodied/habitat.py): x and z are used as they are; a rotation by angle a
about +y (q = (0, sin a/2, 0, cos a/2)) faces habitat's −z rotated by a, which is our yaw a − π (the adapter
sets habitat's angle to yaw + π). The category maps by name (`tv_monitor` → Category.TV). The episode's
`scene_seed` is a 31-bit CRC of the scene id (the env's state keys and reset check use it); `instance_ids`
are the goal objects' ids, `object_centers` their positions, `view_points` every goal's view points (x, z).
"""

from __future__ import annotations

import gzip
import json
import math
import os
import zlib
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.data.embodied_episodes import ObjectNavEpisode
from navimaster_jax.envs.embodied.camera import wrap_angle
from navimaster_jax.envs.embodied.scene import Category

__all__ = [
    "HABITAT_CATEGORIES",
    "HabitatEpisode",
    "load_habitat_objectnav",
    "scene_seed",
    "yaw_from_rotation",
]

#: HM3D ObjectNav category names → our categories.
HABITAT_CATEGORIES: dict[str, Category] = {
    "chair": Category.CHAIR,
    "bed": Category.BED,
    "plant": Category.PLANT,
    "toilet": Category.TOILET,
    "tv_monitor": Category.TV,
    "sofa": Category.SOFA,
}


class HabitatEpisode(NamedTuple):
    """One Habitat ObjectNav episode: its scene (the path HabitatSimulator loads) and ids, and the episode."""

    scene_id: str
    episode_id: str
    episode: ObjectNavEpisode


def scene_seed(scene_id: str) -> int:
    """The 31-bit id a Habitat scene stands under in ObjectNavEpisode.scene_seed (a CRC of its path)."""
    return zlib.crc32(scene_id.encode()) & 0x7FFFFFFF


def yaw_from_rotation(q: Any, where: str = "start_rotation") -> float:
    """Our yaw of a Habitat agent rotation quaternion [x, y, z, w] about +y (module docstring).

    Raises:
      ValueError: not 4 finite numbers, or a rotation that is not about +y (names `where`).
    """
    try:
        x, y, z, w = (float(v) for v in q)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a quaternion [x, y, z, w], got {q!r}") from None
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm == 0:
        raise ValueError(f"{where}: not a rotation quaternion: {q!r}")
    if math.hypot(x, z) > 1e-3 * norm:
        raise ValueError(f"{where}: {q!r} is not a rotation about +y (the agent's up axis)")
    return wrap_angle(2.0 * math.atan2(y, w) - math.pi)


def _field(obj: dict, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise ValueError(f"{where}: missing field {key!r}")
    return obj[key]


def _point(v: Any, where: str) -> np.ndarray:
    p = np.asarray(v, float) if isinstance(v, list | tuple) else np.zeros(0)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ValueError(f"{where}: expected [x, y, z], got {v!r}")
    return p


def load_habitat_objectnav(path: str | os.PathLike) -> list[HabitatEpisode]:
    """The episodes of one ObjectNav content file (.json or .json.gz) as ObjectNavEpisodes.

    Raises:
      FileNotFoundError: the file is missing.
      ValueError: malformed JSON, a missing or malformed field, an unknown category, or an episode whose
        goals are missing or have no view point (each names the file, the episode and the field).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Habitat ObjectNav episodes: no file {path}")
    opener = gzip.open if path.endswith(".gz") else open
    try:
        with opener(path, "rt") as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a JSON episode file: {e}") from None
    episodes = _field(data, "episodes", path)
    goals = data.get("goals_by_category", {}) if isinstance(data, dict) else {}
    if not isinstance(episodes, list):
        raise ValueError(f"{path}: 'episodes' must be a list")
    out = []
    for i, ep in enumerate(episodes):
        where = f"{path} episode {i}"
        scene_id = str(_field(ep, "scene_id", where))
        name = str(_field(ep, "object_category", where))
        if name not in HABITAT_CATEGORIES:
            raise ValueError(
                f"{where}: unknown object_category {name!r} (known: {sorted(HABITAT_CATEGORIES)})"
            )
        key = f"{os.path.basename(scene_id)}_{name}"
        objects = goals.get(key)
        if not objects:
            raise ValueError(f"{where}: goals_by_category has no goals under {key!r}")
        ids, centers, views = [], [], []
        for j, obj in enumerate(objects):
            at = f"{where}: goals_by_category[{key!r}][{j}]"
            ids.append(int(_field(obj, "object_id", at)))
            centers.append(_point(_field(obj, "position", at), f"{at}.position"))
            for k, vp in enumerate(_field(obj, "view_points", at)):
                pos = _field(
                    _field(vp, "agent_state", f"{at}.view_points[{k}]"), "position", f"{at}.view_points[{k}]"
                )
                views.append(_point(pos, f"{at}.view_points[{k}].agent_state.position")[[0, 2]])
        if not views:
            raise ValueError(f"{where}: the goals under {key!r} have no view point")
        start = _point(_field(ep, "start_position", where), f"{where}: start_position")
        yaw = yaw_from_rotation(_field(ep, "start_rotation", where), f"{where}: start_rotation")
        geodesic = float(_field(_field(ep, "info", where), "geodesic_distance", f"{where}: info"))
        episode = ObjectNavEpisode(
            scene_seed=scene_seed(scene_id),
            start=(float(start[0]), float(start[2]), yaw),
            category=HABITAT_CATEGORIES[name],
            instance_ids=ids,
            view_points=np.stack(views),
            geodesic_distance=geodesic,
            object_centers=np.stack(centers),
        )
        out.append(HabitatEpisode(scene_id, str(ep.get("episode_id", i)), episode))
    return out
