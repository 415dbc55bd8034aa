"""Projection (paper eqs. 1–2), Algorithm 1's view actions, and replaying its trajectories."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.actions import Action, ActionType
from navimaster_jax.data.visual_target import (
    TrajectoryCollectionError,
    VisualTargetConfig,
    collect_visual_target_steps,
    view_action,
    visual_target_trajectory,
    waypoints_along,
)
from navimaster_jax.envs.embodied.camera import (
    CameraConfig,
    Pose,
    backproject,
    camera_to_world,
    project,
    world_to_camera,
)
from navimaster_jax.envs.embodied.scene import (
    Category,
    SceneConfig,
    generate_scene,
    scene_from_boxes,
    segment_clear,
)
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig

CAM = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)
POSE = Pose(1.0, 2.0, 0.7, math.radians(25))


def _ahead(pose, dist, lateral=0.0, y=None):
    """World point `dist` ahead of and `lateral` to the right of the agent."""
    f = np.array([math.sin(pose.yaw), math.cos(pose.yaw)])
    r = np.array([math.cos(pose.yaw), -math.sin(pose.yaw)])
    p = np.array([pose.x, pose.z]) + dist * f + lateral * r
    return np.array([p[0], CAM.camera_height if y is None else y, p[1]])


def test_point_on_optical_axis_projects_to_centre():
    level = POSE._replace(pitch=0.0)
    a, px = view_action(_ahead(level, 3.0), level, CAM)
    assert a is None
    np.testing.assert_allclose(px, [32.0, 24.0], atol=1e-9)
    # With pitch, the optical axis meets the floor at camera_height / tan(pitch) ahead.
    d = CAM.camera_height / math.tan(POSE.pitch)
    _, px = view_action(_ahead(POSE, d, y=0.0), POSE, CAM)
    np.testing.assert_allclose(px, [32.0, 24.0], atol=1e-9)


def test_view_actions():
    assert view_action(_ahead(POSE, -2.0, y=0.0), POSE, CAM)[0] == ActionType.TURN_AROUND
    assert view_action(_ahead(POSE, 1.0, lateral=-3.0, y=0.0), POSE, CAM)[0] == ActionType.TURN_LEFT
    assert view_action(_ahead(POSE, 1.0, lateral=3.0, y=0.0), POSE, CAM)[0] == ActionType.TURN_RIGHT
    assert view_action(_ahead(POSE, 0.3, y=0.0), POSE, CAM)[0] == ActionType.LOOK_DOWN  # below the image
    assert view_action(_ahead(POSE, 2.0, y=0.0), POSE, CAM)[0] is None
    with pytest.raises(TrajectoryCollectionError, match="above the image"):
        view_action(_ahead(POSE, 3.0, y=2.0), POSE, CAM)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(0, 63.99), st.floats(0, 47.99), st.floats(0.2, 20.0), st.floats(-3.1, 3.1), st.floats(0, 1.4)
)
def test_pixel_depth_roundtrip(x, y, depth, yaw, pitch):
    pose = Pose(0.5, -1.0, yaw, pitch)
    world = camera_to_world(backproject(np.array([x, y]), depth, CAM), pose, CAM)
    cam_pt = world_to_camera(world, pose, CAM)
    assert cam_pt[2] == pytest.approx(depth)  # z-depth convention
    np.testing.assert_allclose(project(cam_pt, CAM), [x, y], atol=1e-6)


@pytest.fixture(scope="module")
def sim():
    return ProceduralSimulator(SimConfig(camera=CAM, scene=SceneConfig(rows=1, cols=2)))


def _episode(sim, seed):
    scene = generate_scene(seed, sim.config.scene)
    sim.load_scene(scene)
    rng = np.random.default_rng(seed)
    free = np.argwhere(sim.grid.free)
    dist = np.inf
    while not (3.0 <= dist < np.inf):
        a, b = (sim.grid.to_point(tuple(free[rng.integers(len(free))])) for _ in range(2))
        dist = sim.geodesic_distance(a, b)
    return scene, a, b, float(rng.uniform(-math.pi, math.pi))


@pytest.mark.parametrize("seed", [0, 1, 2, 5])
def test_algorithm1_replays_to_goal(sim, seed):
    scene, a, b, yaw = _episode(sim, seed)
    step = 1.5
    wps = waypoints_along(sim.shortest_path(a, b), step)
    sim.reset(scene, sim.base_pose(a[0], a[1], yaw))
    cfg = VisualTargetConfig(max_view_actions=4)
    traj = visual_target_trajectory(sim, "go", wps, source="embodied_sim", episode_id=str(seed), config=cfg)
    end = np.array([sim.pose.x, sim.pose.z])
    assert np.linalg.norm(end - wps[-1]) <= step
    acts = [s.action for s in traj.steps]
    assert acts[-1].type == ActionType.STOP and all(a.type != ActionType.STOP for a in acts[:-1])
    run = 0
    for s in traj.steps:
        assert s.depth is not None and s.depth.shape == (48, 64) and "pose" in s.meta
        if s.action.type == ActionType.MOVETO:
            x, y = s.action.point
            assert 0 <= x < 64 and 0 <= y < 48
            run = 0
        elif s.action.type != ActionType.STOP:
            run += 1
            assert run <= cfg.max_view_actions
    # Replaying the recorded actions from s_0 in a fresh simulator reproduces every observation.
    fresh = ProceduralSimulator(sim.config)
    obs = fresh.reset(scene, sim.base_pose(a[0], a[1], yaw))
    for s in traj.steps:
        np.testing.assert_array_equal(obs.rgb, s.image)
        obs = fresh.step(s.action)
    assert fresh.pose == sim.pose and fresh.done


def test_turn_loop_is_bounded(sim):
    scene, a, b, _yaw = _episode(sim, 0)
    sim.reset(scene, sim.base_pose(a[0], a[1], 0.0))
    behind = np.array([a[0], a[1] - 2.0])  # yaw 0 faces +z, so this is behind the agent
    with pytest.raises(TrajectoryCollectionError, match="not in view"):
        collect_visual_target_steps(sim, np.stack([a, behind]), config=VisualTargetConfig(max_view_actions=0))
    with pytest.raises(ValueError, match="step_length"):
        waypoints_along(np.stack([a, b]), 0.0)


def test_turns_bring_point_behind_into_view(sim):
    scene, a, _, _ = _episode(sim, 1)
    sim.reset(scene, sim.base_pose(a[0], a[1], 0.0))
    steps = collect_visual_target_steps(sim, np.stack([a, a]), look_at=np.array([a[0], 1.0, a[1] - 3.0]))
    assert [s.action.type for s in steps] == [ActionType.TURN_AROUND, ActionType.STOP]
    assert sim.step(Action(ActionType.STOP)) is not None and sim.done


def test_hidden_waypoint_is_reached_through_a_visible_detour():
    # A tall screen between the agent (facing +z) and its waypoint; the path has to go around it.
    screen = {"lo": (0.4, 0.0, 2.0), "hi": (2.2, 2.0, 2.2), "category": Category.WALL}
    scene = scene_from_boxes([screen], bounds=(0, 0, 4, 5))
    sim = ProceduralSimulator(SimConfig(camera=CAM))
    s0, s1 = np.array([1.0, 1.0]), np.array([1.0, 3.2])
    eye = np.array([1.0, CAM.camera_height, 1.0])
    assert not segment_clear(scene, eye, [1.0, 0.0, 3.2]) and segment_clear(scene, eye, [3.0, 0.0, 2.0])
    sim.reset(scene, sim.base_pose(*s0, 0.0))
    steps = collect_visual_target_steps(sim, np.stack([s0, s1]))
    moves = [s for s in steps if s.action.type == ActionType.MOVETO]
    assert len(moves) >= 2  # a detour first, then the waypoint
    assert np.linalg.norm([sim.pose.x - s1[0], sim.pose.z - s1[1]]) < 0.3
