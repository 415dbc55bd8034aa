"""The JAX RGB-D renderer: one ray per pixel cast against the scene's yaw-rotated boxes and the floor and
ceiling planes, returning RGB, metric z-depth, and instance and category maps.

A pure per-pixel function is `jax.vmap`-ed over the pixels of the image and jitted once per
(CameraConfig, max_boxes): the scene and the pose are traced arguments, so every scene of a config and
every pose reuse one compilation. Shading: per-box colour, Lambert + a view-facing term, wall stripes and
a floor checkerboard computed in the shader so a policy has texture to see.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.envs.embodied.camera import (
    CameraConfig,
    Pose,
    camera_center,
    pixel_rays,
    rotation_world_to_camera,
)
from navimaster_jax.envs.embodied.scene import Category, SceneArrays

_EPS = 1e-4
_TINY = 1e-9
_LIGHT = np.array([0.35, 0.85, 0.4]) / np.linalg.norm([0.35, 0.85, 0.4])
_FLOOR_A = np.array([0.62, 0.55, 0.46])
_FLOOR_B = np.array([0.45, 0.38, 0.30])
_CEILING = np.array([0.93, 0.93, 0.90])


class Frame(NamedTuple):
    """One rendered frame (numpy on the host, or jax arrays straight from the jitted function)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth in metres, 0 where the ray hits nothing
    instance: np.ndarray  # (H, W) int32 box index, −1 for floor / ceiling / nothing
    category: np.ndarray  # (H, W) int32 Category


def _nearest_box(o, d, scene: SceneArrays):
    """Slab test of one ray (o, d) against the N boxes: (t of the nearest hit or inf, its box index).

    A `fori_loop` over boxes with scalar carries: vmapped over pixels it becomes one fused pass over the
    image per box, which is several times faster on CPU than materialising a (pixels, boxes) table.
    """
    c, s = jnp.cos(scene.yaw), jnp.sin(scene.yaw)  # (N,)
    rel = o[None, :] - scene.center  # (N, 3)
    # World → box frame: the inverse of the box's yaw rotation (see Scene.footprint_corners).
    olx, oly, olz = rel[:, 0] * c - rel[:, 2] * s, rel[:, 1], rel[:, 0] * s + rel[:, 2] * c
    inv_y = 1.0 / _nonzero(d[1])  # the yaw rotation leaves y alone, so one reciprocal serves all boxes

    def body(i, carry):
        t_best, i_best = carry
        ix = 1.0 / _nonzero(d[0] * c[i] - d[2] * s[i])
        iz = 1.0 / _nonzero(d[0] * s[i] + d[2] * c[i])
        hx, hy, hz = scene.half[i, 0], scene.half[i, 1], scene.half[i, 2]
        ax, bx = (-hx - olx[i]) * ix, (hx - olx[i]) * ix
        ay, by = (-hy - oly[i]) * inv_y, (hy - oly[i]) * inv_y
        az, bz = (-hz - olz[i]) * iz, (hz - olz[i]) * iz
        tmin = jnp.maximum(jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by)), jnp.minimum(az, bz))
        tmax = jnp.minimum(jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by)), jnp.maximum(az, bz))
        better = scene.valid[i] & (tmax >= tmin) & (tmin > _EPS) & (tmin < t_best)
        return jnp.where(better, tmin, t_best), jnp.where(better, i, i_best)

    init = (jnp.asarray(jnp.inf, d.dtype), jnp.asarray(0, jnp.int32))
    return jax.lax.fori_loop(0, scene.yaw.shape[0], body, init)


def _nonzero(x):
    return jnp.where(jnp.abs(x) < _TINY, _TINY, x)


def _shade_pixel(ray_cam, rot, o, scene: SceneArrays):
    """Renders one pixel. Returns (rgb float (3,), depth, instance, category)."""
    d = ray_cam @ rot  # world direction, scaled so the camera-frame w' component is 1
    tb, best = _nearest_box(o, d, scene)
    t_floor = jnp.where(d[1] < -_TINY, -o[1] / jnp.minimum(d[1], -_TINY), jnp.inf)
    t_ceil = jnp.where(d[1] > _TINY, (scene.ceiling_height - o[1]) / jnp.maximum(d[1], _TINY), jnp.inf)
    t = jnp.minimum(tb, jnp.minimum(t_floor, t_ceil))
    is_box = tb <= jnp.minimum(t_floor, t_ceil)
    is_floor = (~is_box) & (t_floor <= t_ceil)
    hit = jnp.isfinite(t)
    p = o + jnp.where(hit, t, 0.0) * d  # world hit point
    view = d / jnp.linalg.norm(d)

    # Box shading: the face normal is the local axis where the hit point is nearest its half extent.
    c, s = jnp.cos(scene.yaw[best]), jnp.sin(scene.yaw[best])
    rel = p - scene.center[best]
    pl = jnp.stack([rel[0] * c - rel[2] * s, rel[1], rel[0] * s + rel[2] * c])
    half = scene.half[best]
    axis = jnp.argmax(jnp.abs(pl) / half)
    nl = jnp.where(jnp.arange(3) == axis, jnp.sign(pl), 0.0)
    n_box = jnp.stack([nl[0] * c + nl[2] * s, nl[1], -nl[0] * s + nl[2] * c])
    along = jnp.where(half[0] >= half[2], pl[0], pl[2])
    stripe = jnp.where((scene.texture[best] == 1) & (jnp.floor(along / 0.3) % 2 == 0), 0.85, 1.0)
    base_box = scene.color[best] * stripe * jnp.where(p[1] < 0.1, 0.7, 1.0)  # darker baseboard

    checker = (jnp.floor(p[0] / 0.5) + jnp.floor(p[2] / 0.5)) % 2 == 0
    base_floor = jnp.where(checker, jnp.asarray(_FLOOR_A), jnp.asarray(_FLOOR_B))
    base = jnp.where(is_box, base_box, jnp.where(is_floor, base_floor, jnp.asarray(_CEILING)))
    normal = jnp.where(
        is_box, n_box, jnp.where(is_floor, jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, -1.0, 0.0]))
    )
    light = 0.35 + 0.45 * jnp.maximum(normal @ jnp.asarray(_LIGHT), 0.0) + 0.25 * jnp.abs(normal @ view)
    rgb = jnp.where(hit, base * light, 0.0)
    category = jnp.where(
        ~hit,
        Category.NONE,
        jnp.where(is_box, scene.category[best], jnp.where(is_floor, Category.FLOOR, Category.CEILING)),
    )
    instance = jnp.where(hit & is_box, best, -1)
    return rgb, jnp.where(hit, t, 0.0), instance.astype(jnp.int32), category.astype(jnp.int32)


@functools.lru_cache(maxsize=8)
def make_renderer(cam: CameraConfig, max_boxes: int) -> Callable[[SceneArrays, jax.Array, jax.Array], Frame]:
    """Builds the jitted renderer for one camera and padded box count.

    Args:
      cam: the camera (image size and focal length are static).
      max_boxes: the padded box count every SceneArrays passed in must have.

    Returns:
      render(scene_arrays, camera_center (3,), rot_world_to_camera (3, 3)) -> Frame of jax arrays.
    """
    rays = jnp.asarray(pixel_rays(cam).reshape(-1, 3))  # (P, 3)

    @jax.jit
    def render(scene: SceneArrays, center: jax.Array, rot: jax.Array) -> Frame:
        if scene.center.shape[0] != max_boxes:
            raise ValueError(f"renderer built for max_boxes={max_boxes}, got {scene.center.shape[0]} boxes")
        rgb, depth, inst, cat = jax.vmap(_shade_pixel, in_axes=(0, None, None, None))(
            rays, rot, center, scene
        )
        rgb8 = jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)
        h, w = cam.height, cam.width
        return Frame(rgb8.reshape(h, w, 3), depth.reshape(h, w), inst.reshape(h, w), cat.reshape(h, w))

    return render


def render_frame(scene: SceneArrays, pose: Pose, cam: CameraConfig) -> Frame:
    """Renders `scene` from `pose` and returns numpy arrays.

    Args:
      scene: padded scene arrays (`Scene.arrays(max_boxes)`).
      pose: agent pose (the camera sits `cam.camera_height` above (pose.x, pose.z)).
      cam: camera config.

    Returns:
      Frame with numpy rgb (H, W, 3) uint8, depth (H, W) float32, instance and category (H, W) int32.
    """
    render = make_renderer(cam, int(scene.center.shape[0]))
    center = jnp.asarray(camera_center(pose, cam), jnp.float32)
    rot = jnp.asarray(rotation_world_to_camera(pose.yaw, pose.pitch), jnp.float32)
    out = render(scene, center, rot)
    return Frame(*(np.asarray(a) for a in out))
