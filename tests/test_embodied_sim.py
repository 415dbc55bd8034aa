"""Simulator action semantics, bad inputs, and the ObjectNav / waypoint / affordance episode builders."""

import math

import numpy as np
import pytest
from toy import one_room_scene

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.envs.embodied.camera import CameraConfig, project, world_to_camera
from navimaster_jax.envs.embodied.navgrid import footprint_distance
from navimaster_jax.envs.embodied.scene import Category, SceneConfig, generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig, Simulator

CAM = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)


@pytest.fixture(scope="module")
def sim():
    return ProceduralSimulator(SimConfig(camera=CAM, scene=SceneConfig(rows=1, cols=2)))


@pytest.fixture(scope="module")
def room():
    return one_room_scene()


def test_protocol_and_turns(sim, room):
    assert isinstance(sim, Simulator)
    obs = sim.reset(room, sim.base_pose(3.0, 1.0, 0.0))
    assert obs.rgb.shape == (48, 64, 3) and obs.pose.pitch == pytest.approx(math.radians(25))
    assert sim.step(Action(ActionType.TURN_RIGHT)).pose.yaw == pytest.approx(math.pi / 2)
    assert sim.step(Action(ActionType.TURN_LEFT)).pose.yaw == pytest.approx(0.0)
    assert abs(sim.step(Action(ActionType.TURN_AROUND)).pose.yaw) == pytest.approx(math.pi)
    p = sim.step(Action(ActionType.LOOK_DOWN)).pose
    assert p.pitch == pytest.approx(math.radians(55))
    assert sim.step(Action(ActionType.TURN_RIGHT)).pose.pitch == pytest.approx(
        math.radians(55)
    )  # turns keep pitch
    for _ in range(3):
        p = sim.step(Action(ActionType.LOOK_DOWN)).pose
    assert p.pitch == pytest.approx(math.radians(85))  # clamped
    assert (p.x, p.z) == (3.0, 1.0)


def test_moveto_goes_to_the_backprojected_floor_point(sim, room):
    sim.reset(room, sim.base_pose(3.0, 1.0, 0.0))
    target = np.array([3.6, 3.0])
    px = project(world_to_camera(np.array([target[0], 0.0, target[1]]), sim.pose, CAM), CAM)
    obs = sim.step(Action(ActionType.MOVETO, point=(float(px[0]), float(px[1]))))
    # One pixel spans a few cm on the floor at this range; the grid snaps nothing (the target is free).
    assert np.linalg.norm([obs.pose.x - target[0], obs.pose.z - target[1]]) < 0.12
    assert obs.pose.yaw == pytest.approx(
        math.atan2(obs.pose.x - 3.0, obs.pose.z - 1.0)
    )  # faces the way it moved
    assert obs.pose.pitch == pytest.approx(math.radians(25))
    # The walk follows the 8-connected grid path: its length is the geodesic distance, not the straight line.
    assert sim.distance_traveled == pytest.approx(sim.geodesic_distance((3.0, 1.0), (obs.pose.x, obs.pose.z)))


def test_moveto_onto_an_obstacle_stops_beside_it(sim, room):
    sim.reset(room, sim.base_pose(3.0, 2.0, 0.0))
    bed = sim.observe().category == Category.BED
    rows, cols = np.nonzero(bed)
    obs = sim.step(Action(ActionType.MOVETO, point=(float(cols.mean()), float(rows.mean()))))
    d = float(footprint_distance(np.array(obs.pose.x), np.array(obs.pose.z), room, 4))
    assert sim.grid.is_navigable((obs.pose.x, obs.pose.z)) and d < 0.35  # next to the bed, not inside it


def test_bad_inputs(sim, room):
    with pytest.raises(ValueError, match="inside a wall"):
        sim.reset(room, sim.base_pose(3.0, 5.0, 0.0))  # inside the bed
    with pytest.raises(ValueError, match="inside a wall"):
        sim.reset(room, sim.base_pose(0.05, 3.0, 0.0))  # against the wall (within the agent radius)
    sim.reset(room, sim.base_pose(3.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="not an embodied action"):
        sim.step(Action(ActionType.CLICK, point=(3.0, 3.0)))
    with pytest.raises(ValueError, match="outside"):
        sim.step(Action(ActionType.MOVETO, point=(64.0, 10.0)))
    with pytest.raises(ValueError, match="point"):
        sim.step(Action(ActionType.MOVETO))
    with pytest.raises(RuntimeError, match="before reset"):
        ProceduralSimulator(sim.config).observe()


def test_scene_generation_is_seeded():
    a, b = generate_scene(11), generate_scene(11)
    np.testing.assert_array_equal(a.center, b.center)
    assert (
        not np.array_equal(a.center, generate_scene(12).center) or a.num_boxes != generate_scene(12).num_boxes
    )
    present = {int(c) for c in np.concatenate([generate_scene(s).category for s in range(10)])}
    assert {int(c) for c in emb.CATEGORY_NAMES} <= present  # all ObjectNav categories appear
    with pytest.raises(ValueError, match="room_size"):
        SceneConfig(room_size=(5.0, 3.0))


def test_objectnav_episode(sim):
    scene = generate_scene(4, sim.config.scene)
    cfg = emb.EpisodeConfig()
    ep = emb.sample_objectnav(sim, scene, np.random.default_rng(0), cfg)
    assert ep.geodesic_distance >= cfg.min_geodesic and len(ep.view_points) > 0
    near = np.min(
        [footprint_distance(ep.view_points[:, 0], ep.view_points[:, 1], scene, i) for i in ep.instance_ids], 0
    )
    assert np.all(near <= cfg.view_radius) and all(sim.grid.is_navigable(p) for p in ep.view_points)
    traj = emb.objectnav_trajectory(sim, ep, cfg, "on-0")
    back = emb.episode_from_meta(traj.meta)
    assert back.start == pytest.approx(ep.start, abs=1e-4) and back.category == ep.category
    np.testing.assert_allclose(back.view_points, ep.view_points, atol=1e-3)
    with pytest.raises(ValueError, match="'view_points'"):
        emb.episode_from_meta({k: v for k, v in traj.meta.items() if k != "view_points"})
    assert traj.domain == Domain.EMBODIED and traj.source == "embodied_sim"
    assert traj.instruction == f"Find the {emb.CATEGORY_NAMES[ep.category]}."
    assert traj.meta["target_category"] == emb.CATEGORY_NAMES[ep.category] and traj.meta["scene_seed"] == 4
    end = np.array([sim.pose.x, sim.pose.z])
    dist = min(sim.geodesic_distance(end, v) for v in ep.view_points)
    assert dist < 0.3  # within the VLMnav success radius of a view point
    assert np.any(np.isin(traj.steps[-1].image.shape, [48]))
    assert np.any(np.isin(sim.observe().instance, ep.instance_ids))  # the target is in view at stop


def test_waypoint_episode(sim):
    for seed in range(10):
        try:
            traj = emb.waypoint_trajectory(
                sim,
                generate_scene(seed, sim.config.scene),
                np.random.default_rng(seed),
                emb.EpisodeConfig(),
                "wp",
            )
            break
        except emb.EpisodeSamplingError:
            continue
    a, b = traj.meta["targets"]
    assert traj.instruction == f"Go to the {a}, then the {b}."
    end = np.array([sim.pose.x, sim.pose.z])
    assert sim.geodesic_distance(end, traj.meta["goal_view_points"][1]) < 0.3


def test_affordance_samples(sim):
    seen = set()
    for seed in range(12):
        scene = generate_scene(seed % 4, sim.config.scene)
        try:
            traj = emb.affordance_trajectory(
                sim, scene, np.random.default_rng(seed), emb.EpisodeConfig(), f"af-{seed}"
            )
        except emb.EpisodeSamplingError:
            continue
        (step,) = traj.steps
        mask, (x, y) = step.target_mask, step.action.point
        assert traj.source == "embodied_affordance" and step.action.type == ActionType.MOVETO
        assert mask.shape == (48, 64) and mask[int(y), int(x)]  # the target point lies in the mask
        rel = step.meta["relation"]
        seen.add(rel)
        inst = traj.meta["instance_id"]
        if rel == "at":
            np.testing.assert_array_equal(mask, sim.observe().category == scene.category[inst])
        else:
            assert np.all(sim.observe().category[mask] == Category.FLOOR)
            obj_cols = np.nonzero(sim.observe().instance == inst)[1]
            cols = np.nonzero(mask)[1]
            if rel == "left of":
                assert cols.mean() < obj_cols.mean()
            elif rel == "right of":
                assert cols.mean() > obj_cols.mean()
    assert len(seen) >= 2
    with pytest.raises(ValueError, match="unknown relation"):
        emb._free_floor_mask(sim, sim.observe(), 0, "above", 1.0)
