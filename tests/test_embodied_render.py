"""The JAX renderer: analytic depth, determinism, depth ordering vs the category map, no retrace."""

import math

import numpy as np
import pytest

from navimaster_jax.envs.embodied.camera import CameraConfig, Pose, backproject, camera_to_world, pixel_rays
from navimaster_jax.envs.embodied.render import make_renderer, render_frame
from navimaster_jax.envs.embodied.scene import Category, SceneConfig, generate_scene, scene_from_boxes

CAM = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25)
MAX_BOXES = 48
LEVEL = Pose(0.0, 0.0, 0.0, 0.0)  # at the origin, facing +z, level


def _scene(*extra):
    # A long corridor: a wall across z = 3 in front of the camera, floor and ceiling.
    wall = {"lo": (-10, 0, 3.0), "hi": (10, 2.6, 3.1), "category": Category.WALL}
    return scene_from_boxes([wall, *extra], bounds=(-10, -10, 10, 10))


def test_wall_depth_is_constant_z_depth():
    f = render_frame(_scene().arrays(MAX_BOXES), LEVEL, CAM)
    wall = f.category == Category.WALL
    assert wall.mean() > 0.5  # level camera: the upper part of the image sees the wall
    # z-depth of a fronto-parallel plane is the same at every pixel: 3 m ahead of the camera.
    np.testing.assert_allclose(f.depth[wall], 3.0, atol=1e-4)
    assert np.all(f.instance[wall] == 0)


def test_floor_depth_matches_analytic_ray():
    pitch = math.radians(30)
    f = render_frame(_scene().arrays(MAX_BOXES), Pose(0.0, 0.0, 0.0, pitch), CAM)
    floor = f.category == Category.FLOOR
    rays = pixel_rays(CAM)  # (H, W, 3) with w' = 1
    b = rays[..., 1]
    # World y of the ray (a, b, 1) at yaw 0 and pitch φ is −(b cos φ + sin φ); the floor is 1.25 m below.
    expected = 1.25 / (b * math.cos(pitch) + math.sin(pitch))
    assert floor.sum() > 100
    np.testing.assert_allclose(f.depth[floor], expected[floor], rtol=1e-4)


def test_box_depth_axis_aligned_and_rotated():
    near = {"center": (0.0, 1.25, 2.0), "half": (0.3, 0.3, 0.3), "category": Category.TV}
    f = render_frame(_scene(near).arrays(MAX_BOXES), LEVEL, CAM)
    c = (CAM.height // 2, CAM.width // 2)  # pixel centre (32.5, 24.5): ray almost straight ahead
    assert f.category[c] == Category.TV and f.instance[c] == 1
    np.testing.assert_allclose(f.depth[c], 1.7, atol=1e-4)  # front face at z = 2 − 0.3

    # The same box turned 45°: an edge now points at the camera, 0.3·√2 in front of the centre.
    rotated = {**near, "yaw": math.pi / 4}
    f = render_frame(_scene(rotated).arrays(MAX_BOXES), LEVEL, CAM)
    rays = pixel_rays(CAM)[c]
    # The near faces are the lines z − (2 − 0.3√2) = |x|; the ray (a·t, t) meets them at t = z0 / (1 − |a|).
    a = rays[0]
    t = (2.0 - 0.3 * math.sqrt(2)) / (1.0 - abs(a))
    np.testing.assert_allclose(f.depth[c], t, atol=1e-3)


def test_nearer_object_wins_and_backprojection_lands_on_surface():
    far = {"center": (0.0, 1.25, 2.5), "half": (0.6, 0.6, 0.2), "category": Category.SOFA}
    near = {"center": (0.0, 1.25, 1.5), "half": (0.2, 0.2, 0.2), "category": Category.CHAIR}
    f = render_frame(_scene(far, near).arrays(MAX_BOXES), LEVEL, CAM)
    c = (CAM.height // 2, CAM.width // 2)
    assert f.category[c] == Category.CHAIR
    assert (f.category == Category.SOFA).sum() > 0  # the far box is visible around the near one
    np.testing.assert_allclose(f.depth[f.category == Category.CHAIR], 1.3, atol=1e-4)
    # Back-projecting every wall pixel with its depth lands on the wall's front face z = 3.
    jj, ii = np.meshgrid(np.arange(CAM.width) + 0.5, np.arange(CAM.height) + 0.5)
    world = camera_to_world(backproject(np.stack([jj, ii], -1), f.depth, CAM), LEVEL, CAM)
    np.testing.assert_allclose(world[f.category == Category.WALL][:, 2], 3.0, atol=1e-3)


@pytest.fixture(scope="module")
def proc_scene():
    return generate_scene(7, SceneConfig())


def test_category_map_agrees_with_per_box_depth_ordering(proc_scene):
    arrays = proc_scene.arrays(MAX_BOXES)
    room = proc_scene.rooms[0]
    pose = Pose((room[0] + room[2]) / 2, (room[1] + room[3]) / 2, 1.1, math.radians(20))
    full = render_frame(arrays, pose, CAM)
    # Render each box alone: the full frame's box pixels must be those where that box is nearest.
    depths = []
    for i in range(proc_scene.num_boxes):
        only = arrays._replace(valid=np.arange(MAX_BOXES) == i)
        f = render_frame(only, pose, CAM)
        depths.append(np.where(f.instance == i, f.depth, np.inf))
    depths = np.stack(depths)  # (N, H, W)
    nearest = np.argmin(depths, 0)
    hit_box = full.instance >= 0
    assert hit_box.any()
    np.testing.assert_array_equal(full.instance[hit_box], nearest[hit_box])
    np.testing.assert_allclose(full.depth[hit_box], depths.min(0)[hit_box], rtol=1e-5)
    np.testing.assert_array_equal(full.category[hit_box], proc_scene.category[full.instance[hit_box]])
    # Non-box pixels are floor or ceiling and no box is nearer there.
    assert np.all(np.isin(full.category[~hit_box], [Category.FLOOR, Category.CEILING]))
    assert np.all(depths.min(0)[~hit_box] >= full.depth[~hit_box] - 1e-4)


def test_deterministic_and_single_compile(proc_scene):
    pose = Pose(1.0, 1.0, 0.3, 0.2)
    a = render_frame(proc_scene.arrays(MAX_BOXES), pose, CAM)
    other = generate_scene(7, SceneConfig())
    b = render_frame(other.arrays(MAX_BOXES), pose, CAM)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert a.rgb.dtype == np.uint8 and a.rgb.shape == (48, 64, 3)
    assert a.depth.dtype == np.float32 and a.instance.dtype == np.int32 and a.category.dtype == np.int32
    assert a.rgb.std() > 10  # textured, shaded: not a flat image
    render_frame(generate_scene(8, SceneConfig()).arrays(MAX_BOXES), pose._replace(yaw=2.0), CAM)
    assert make_renderer(CAM, MAX_BOXES)._cache_size() == 1  # scenes and poses never retrace


def test_bad_inputs():
    with pytest.raises(ValueError, match="width=0"):
        CameraConfig(width=0, height=48)
    with pytest.raises(ValueError, match="hfov_deg"):
        CameraConfig(hfov_deg=0.0)
    with pytest.raises(ValueError, match="focal_px"):
        CameraConfig(focal_px=-1.0)
    # A focal length given in pixels overrides the field of view: f = W/2 is a 90° camera.
    assert CameraConfig(width=64, height=48, focal_px=32.0).focal == pytest.approx(CAM.focal)
    with pytest.raises(ValueError, match="max_boxes"):
        generate_scene(0, SceneConfig(rows=2, cols=2)).arrays(4)
    with pytest.raises(ValueError, match="box 0"):
        scene_from_boxes([{"lo": (0, 0, 0), "hi": (1, 1, 1)}], bounds=(0, 0, 1, 1))
