"""Habitat ObjectNav content files (data/habitat_episodes.py): fields, frames and categories converted as the
format and the Habitat adapter define them, checked by hand; malformed files name the episode and field."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest

from navimaster_jax.data.habitat_episodes import load_habitat_objectnav, scene_seed, yaw_from_rotation
from navimaster_jax.envs.embodied.scene import Category

SCENE = "hm3d_v0.2/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb"


def _vp(x, z):
    return {"agent_state": {"position": [x, 0.05, z], "rotation": [0, 0, 0, 1]}}


def _content():
    q = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]  # 90° about +y
    return {
        "episodes": [
            {"episode_id": "17", "scene_id": SCENE, "start_position": [1.2, 0.05, -3.4],
             "start_rotation": [0, 0.38, 0, 0.92], "object_category": "bed", "info": {"geodesic_distance": 6.31}},
            {"episode_id": "18", "scene_id": SCENE, "start_position": [0.0, 0.05, 0.0], "start_rotation": q,
             "object_category": "tv_monitor", "info": {"geodesic_distance": 2.5}},
        ],
        "goals_by_category": {
            "TEEsavR23oF.basis.glb_bed": [
                {"object_id": 41, "position": [4.0, 0.5, -1.0], "view_points": [_vp(3.5, -1.0), _vp(3.4, -1.2)]},
                {"object_id": 77, "position": [-2.0, 0.5, 2.0], "view_points": [_vp(-1.5, 2.0)]},
            ],
            "TEEsavR23oF.basis.glb_tv_monitor": [
                {"object_id": 9, "position": [0.0, 1.2, 2.0], "view_points": [_vp(0.0, 1.0)]},
            ],
        },
    }  # fmt: skip


def _write(tmp_path, data, name="TEEsavR23oF.json.gz"):
    path = tmp_path / name
    with gzip.open(path, "wt") as f:
        json.dump(data, f)
    return path


def _forward_of(q):
    """Habitat's agent forward (−z rotated by the unit quaternion q = [x, y, z, w]) on the floor: (x, z)."""
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    f = r @ np.array([0.0, 0.0, -1.0])
    return f[[0, 2]]


def test_a_content_file_becomes_objectnav_episodes(tmp_path):
    eps = load_habitat_objectnav(_write(tmp_path, _content()))
    assert [e.episode_id for e in eps] == ["17", "18"] and {e.scene_id for e in eps} == {SCENE}
    bed, tv = eps[0].episode, eps[1].episode
    assert bed.category is Category.BED and tv.category is Category.TV  # tv_monitor → "tv screen"
    assert bed.scene_seed == tv.scene_seed == scene_seed(SCENE) and 0 <= bed.scene_seed < 2**31
    assert bed.start[:2] == (1.2, -3.4) and bed.instance_ids == [41, 77] and bed.geodesic_distance == 6.31
    np.testing.assert_allclose(bed.view_points, [[3.5, -1.0], [3.4, -1.2], [-1.5, 2.0]])
    np.testing.assert_allclose(bed.object_centers, [[4.0, 0.5, -1.0], [-2.0, 0.5, 2.0]])
    # 90° about +y: habitat's agent faces −x, which is our yaw −π/2 (we face (sin yaw, cos yaw) in (x, z)).
    assert tv.start[2] == pytest.approx(-math.pi / 2)
    for ep, q in ((bed, [0, 0.38, 0, 0.92]), (tv, _content()["episodes"][1]["start_rotation"])):
        yaw = ep.start[2]
        np.testing.assert_allclose([math.sin(yaw), math.cos(yaw)], _forward_of(q), atol=1e-9)
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(_content()))
    assert load_habitat_objectnav(plain)[1].episode.start == tv.start  # .json as well as .json.gz


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda d: d["episodes"][0].update(object_category="lamp"), r"episode 0: unknown object_category 'lamp'"),
        (lambda d: d["goals_by_category"].pop("TEEsavR23oF.basis.glb_bed"), r"episode 0: .*no goals under"),
        (lambda d: d["episodes"][1].pop("start_position"), r"episode 1: missing field 'start_position'"),
        (lambda d: d["episodes"][1].update(start_position=[0, 1]), r"episode 1: start_position: expected"),
        (lambda d: d["episodes"][0].update(start_rotation=[0.3, 0.3, 0, 0.9]), r"not a rotation about \+y"),
        (lambda d: d["episodes"][0]["info"].pop("geodesic_distance"), r"'geodesic_distance'"),
        (lambda d: [g.update(view_points=[]) for g in d["goals_by_category"]["TEEsavR23oF.basis.glb_bed"]],
         r"episode 0: the goals under .* have no view point"),
        (lambda d: d["goals_by_category"]["TEEsavR23oF.basis.glb_tv_monitor"][0].update(position=None),
         r"episode 1: goals_by_category.*\[0\]\.position: expected \[x, y, z\]"),
    ],
)  # fmt: skip
def test_malformed_content_names_the_episode_and_field(tmp_path, edit, message):
    data = _content()
    edit(data)
    with pytest.raises(ValueError, match=message):
        load_habitat_objectnav(_write(tmp_path, data))


def test_missing_or_unreadable_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no file .*nope\.json\.gz"):
        load_habitat_objectnav(tmp_path / "nope.json.gz")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"bad\.json: not a JSON episode file"):
        load_habitat_objectnav(bad)
    with pytest.raises(ValueError, match="start_rotation: expected a quaternion"):
        yaw_from_rotation([0, 1, 0])
