"""ObjectNav: SPL and both success rules by hand, scripted episodes in a hand-made room with known geometry,
wasted steps, and the reference agents on generated held-out episodes (oracle 100 %, random far less)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from toy import one_room_scene

from navimaster_jax.actions import Action, ActionType
from navimaster_jax.data.embodied_episodes import ObjectNavEpisode
from navimaster_jax.envs.embodied.camera import CameraConfig, project, world_to_camera
from navimaster_jax.envs.embodied.scene import Category, SceneConfig
from navimaster_jax.envs.embodied.simulator import SimConfig
from navimaster_jax.eval import objectnav as on
from navimaster_jax.eval.agents import CentreAgent, OracleAgent, RandomAgent, Response, format_response

CAM = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)
EMBODIED = {
    "camera": {"width": 64, "height": 48, "hfov_deg": 90.0, "camera_height": 1.25, "base_pitch_deg": 25.0},
    "scene": {"rows": 1, "cols": 2, "room_size": (3.5, 5.0), "objects_per_room": (2, 4), "max_boxes": 48},
    "episode": {"min_geodesic": 1.5},
    "episodes_per_scene": 1,
}


def test_spl_and_success_rules_by_hand():
    assert on.spl(True, 2.0, 4.0) == 0.5 and on.spl(True, 2.0, 1.5) == 1.0 and on.spl(False, 2.0, 2.0) == 0.0
    with pytest.raises(ValueError, match="positive"):
        on.spl(True, 0.0, 1.0)
    o = on.episode_outcome(0.25, True, 2.0, 4.0)  # stopped 0.25 m away: VLMnav yes, Habitat no
    assert o == {"success_vlmnav": 1.0, "spl_vlmnav": 0.5, "success_habitat": 0.0, "spl_habitat": 0.0}
    o = on.episode_outcome(0.05, False, 2.0, 2.0)  # at the goal but never stopped (step budget ran out)
    assert o["success_vlmnav"] == 1.0 and o["success_habitat"] == 0.0
    o = on.episode_outcome(0.05, True, 2.0, 2.5)
    assert o["success_habitat"] == 1.0 and o["spl_habitat"] == pytest.approx(0.8)
    assert on.episode_outcome(0.3, True, 2.0, 2.0)["success_vlmnav"] == 0.0  # strict <


@pytest.fixture(scope="module")
def room():
    return one_room_scene()


class Scripted:
    """Moves to given floor points (projected from the live pose) or takes given actions, in order."""

    name = "scripted"

    def __init__(self, script):
        self.script, self.t = script, 0

    def act(self, queries):
        out = []
        for q in queries:
            step = self.script[min(self.t, len(self.script) - 1)]
            self.t += 1
            if isinstance(step, ActionType):
                out.append(Response(format_response(Action(step))))
                continue
            if isinstance(step, str):
                out.append(Response(step))
                continue
            pc = world_to_camera(np.array([step[0], 0.0, step[1]]), q.info["pose"], CAM)
            px = project(pc, CAM)
            assert 0 <= px[0] < CAM.width and 0 <= px[1] < CAM.height, f"{step} not in view: {px}"
            out.append(
                Response(format_response(Action(ActionType.MOVETO, point=(float(px[0]), float(px[1])))))
            )
        return out


# Cell centres of the 0.1 m grid. The goal's view points: the cells within 0.15 m of VP (a small disc, as
# view points are a region); the nearest one to START is (3.05, 2.95), so ℓ = 1.9 m straight along +z.
START, VP, ELL = (3.05, 1.05), (3.05, 3.05), 1.9
VIEW_POINTS = np.array([(3.05 + 0.1 * i, 3.05 + 0.1 * j) for i in (-1, 0, 1) for j in (-1, 0, 1)])


def _run(room, script, max_steps=6):
    cfg = SimConfig(camera=CAM, scene=SceneConfig())
    ep = ObjectNavEpisode(-1, (*START, 0.0), Category.BED, [4], VIEW_POINTS, ELL)
    m, logs = on.run_objectnav(Scripted(script), cfg, [on.NavEpisode(0, ep, [], room)], max_steps=max_steps)
    return m, logs[0]


def test_scripted_straight_to_goal_and_stop(room):
    m, log = _run(room, [VP, ActionType.STOP])
    assert log["d_final"] < 0.1 and log["stopped"] and log["steps"] == 2
    assert 1.95 < log["path_length"] < 2.25  # walked to ≈VP itself (within a cell), past the nearest one
    assert m["SR"] == 100.0 and m["SR_habitat"] == 100.0
    assert m["SPL"] == pytest.approx(100 * ELL / log["path_length"]) and m["SPL"] < 100.0


def test_scripted_no_stop_counts_only_for_vlmnav(room):
    m, log = _run(room, [VP], max_steps=1)
    assert not log["stopped"] and m["SR"] == 100.0 and m["SR_habitat"] == 0.0 and m["SPL_habitat"] == 0.0


def test_scripted_short_of_goal(room):
    m, log = _run(room, [(3.05, 2.75), ActionType.STOP])  # ≈0.2 m short of the disc: inside 0.3, not 0.1
    assert 0.1 <= log["d_final"] < 0.3
    assert m["SR"] == 100.0 and m["SR_habitat"] == 0.0


def test_scripted_detour_lowers_spl(room):
    m, log = _run(room, [(3.55, 2.05), ActionType.TURN_LEFT, VP, ActionType.STOP])
    # octile grid legs: (0.5, 1.0) → 0.5 + 0.5·√2 = 1.21 m, then (−0.5, 1.0) → 1.21 m: p ≈ 2.41 m
    assert log["path_length"] == pytest.approx(1 + math.sqrt(2), abs=0.2) and m["SR_habitat"] == 100.0
    assert m["SPL"] == pytest.approx(100 * ELL / log["path_length"])


def test_scripted_turn_and_stop_fails(room):
    m, log = _run(room, [ActionType.TURN_LEFT, ActionType.STOP])
    assert log["path_length"] == 0.0 and log["d_final"] == pytest.approx(ELL, abs=0.01)
    assert m["SR"] == 0.0 and m["SPL"] == 0.0 and m["mean_steps"] == 2.0


def test_wasted_steps_are_counted(room):
    click = format_response(Action(ActionType.CLICK, point=(1.0, 1.0)))
    off = format_response(Action(ActionType.MOVETO, point=(500.0, 10.0)))
    m, log = _run(room, ["garbage", click, off, ActionType.STOP])
    assert m["unparsed"] == 1 and m["invalid"] == 2 and log["steps"] == 4 and log["path_length"] == 0.0


@pytest.fixture(scope="module")
def episodes():
    return on.heldout_objectnav_episodes(3, EMBODIED)


@pytest.mark.slow
def test_heldout_episodes(episodes):
    _, eps = episodes
    assert len(eps) == 3 and all(e.episode.scene_seed >= 2**31 for e in eps)
    assert all(e.plan[-1].type is ActionType.STOP and e.episode.geodesic_distance >= 1.5 for e in eps)


@pytest.mark.slow
def test_reference_agents_on_heldout_episodes(episodes):
    cfg, eps = episodes
    m, logs = on.run_objectnav(OracleAgent(), cfg, eps, max_steps=40, batch_size=2)
    assert m["SR"] == 100.0 and m["SR_habitat"] == 100.0 and m["n"] == 3
    assert all(0 < g["spl_habitat"] <= 1.0 for g in logs) and m["stop_rate"] == 100.0
    rnd, _ = on.run_objectnav(RandomAgent(0), cfg, eps, max_steps=10, batch_size=3)
    ctr, _ = on.run_objectnav(CentreAgent(), cfg, eps, max_steps=10, batch_size=3)
    assert rnd["SR_habitat"] <= 34.0 and ctr["SR_habitat"] == 0.0  # the centre agent never stops
    assert rnd["SPL"] < m["SPL"] and math.isfinite(rnd["mean_d_final"])
