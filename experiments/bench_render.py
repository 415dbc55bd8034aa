r"""Frames per second of the JAX renderer against a straightforward NumPy ray caster of the same scene.

    python experiments/bench_render.py --json runs/bench/bench_render.json [--repeats=5]

The scene has 10 furniture objects plus its walls. The NumPy caster below does the same maths (slab test
per box, floor and ceiling planes, the same shading), vectorised over all pixels and looping over the
boxes; both depth maps are checked to agree before anything is timed. Compile time (first call) is
reported separately. Target: ours ≥ 3× NumPy at 640×480 and 1280×720.
"""

from __future__ import annotations

import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from navimaster_jax.envs.embodied.camera import (
    CameraConfig,
    Pose,
    camera_center,
    pixel_rays,
    rotation_world_to_camera,
)
from navimaster_jax.envs.embodied.render import _CEILING, _FLOOR_A, _FLOOR_B, _LIGHT, make_renderer
from navimaster_jax.envs.embodied.scene import Category, SceneConfig, generate_scene

_JSON = flags.DEFINE_string("json", None, "Write the results here as JSON.")
_REPEATS = flags.DEFINE_integer("repeats", 5, "Timed frames per renderer and size.")
SIZES = ((640, 480), (1280, 720))


def bench_scene(n_objects: int = 10):
    """A 3-room scene with exactly `n_objects` furniture boxes (first seed that has enough)."""
    cfg = SceneConfig(rows=1, cols=3, objects_per_room=(3, 5))
    for seed in range(100):
        s = generate_scene(seed, cfg)
        objs = s.object_ids()
        if len(objs) >= n_objects:
            keep = np.array([i for i in range(s.num_boxes) if i not in objs[n_objects:]])
            for f in ("center", "half", "yaw", "category", "color", "texture"):
                setattr(s, f, getattr(s, f)[keep])
            return s
    raise RuntimeError("no seed with enough objects")


def numpy_render(scene, pose: Pose, cam: CameraConfig):
    """The reference: same rays, slab tests and shading as render.py, vectorised over pixels in NumPy."""
    rays = pixel_rays(cam).reshape(-1, 3).astype(np.float32)
    rot = rotation_world_to_camera(pose.yaw, pose.pitch).astype(np.float32)
    o = camera_center(pose, cam).astype(np.float32)
    d = rays @ rot  # (P, 3)
    p_count = d.shape[0]
    t_best = np.full(p_count, np.inf, np.float32)
    i_best = np.zeros(p_count, np.int64)

    def nz(x):
        return np.where(np.abs(x) < 1e-9, np.float32(1e-9), x)

    inv_y = 1.0 / nz(d[:, 1])
    for i in range(scene.num_boxes):
        c, s = np.float32(math.cos(scene.yaw[i])), np.float32(math.sin(scene.yaw[i]))
        rel = o - scene.center[i].astype(np.float32)
        olx, oly, olz = rel[0] * c - rel[2] * s, rel[1], rel[0] * s + rel[2] * c
        ix = 1.0 / nz(d[:, 0] * c - d[:, 2] * s)
        iz = 1.0 / nz(d[:, 0] * s + d[:, 2] * c)
        hx, hy, hz = scene.half[i].astype(np.float32)
        ax, bx = (-hx - olx) * ix, (hx - olx) * ix
        ay, by = (-hy - oly) * inv_y, (hy - oly) * inv_y
        az, bz = (-hz - olz) * iz, (hz - olz) * iz
        tmin = np.maximum(np.maximum(np.minimum(ax, bx), np.minimum(ay, by)), np.minimum(az, bz))
        tmax = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az, bz))
        better = (tmax >= tmin) & (tmin > 1e-4) & (tmin < t_best)
        t_best = np.where(better, tmin, t_best)
        i_best = np.where(better, i, i_best)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[:, 1] < -1e-9, -o[1] / np.minimum(d[:, 1], -1e-9), np.inf)
        t_ceil = np.where(d[:, 1] > 1e-9, (scene.ceiling_height - o[1]) / np.maximum(d[:, 1], 1e-9), np.inf)
    t = np.minimum(t_best, np.minimum(t_floor, t_ceil))
    is_box = t_best <= np.minimum(t_floor, t_ceil)
    is_floor = ~is_box & (t_floor <= t_ceil)
    hit = np.isfinite(t)
    p = o + np.where(hit, t, 0)[:, None] * d
    view = d / np.linalg.norm(d, axis=1, keepdims=True)
    yaw = scene.yaw[i_best].astype(np.float32)
    c, s = np.cos(yaw), np.sin(yaw)
    rel = p - scene.center[i_best]
    pl = np.stack([rel[:, 0] * c - rel[:, 2] * s, rel[:, 1], rel[:, 0] * s + rel[:, 2] * c], -1)
    half = scene.half[i_best]
    axis = np.argmax(np.abs(pl) / half, -1)
    nl = np.where(np.arange(3)[None] == axis[:, None], np.sign(pl), 0.0)
    n_box = np.stack([nl[:, 0] * c + nl[:, 2] * s, nl[:, 1], -nl[:, 0] * s + nl[:, 2] * c], -1)
    along = np.where(half[:, 0] >= half[:, 2], pl[:, 0], pl[:, 2])
    stripe = np.where((scene.texture[i_best] == 1) & (np.floor(along / 0.3) % 2 == 0), 0.85, 1.0)
    base_box = scene.color[i_best] * (stripe * np.where(p[:, 1] < 0.1, 0.7, 1.0))[:, None]
    checker = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 2] / 0.5)) % 2 == 0
    base_floor = np.where(checker[:, None], _FLOOR_A, _FLOOR_B)
    base = np.where(is_box[:, None], base_box, np.where(is_floor[:, None], base_floor, _CEILING))
    normal = np.where(is_box[:, None], n_box, np.where(is_floor[:, None], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]))
    light = 0.35 + 0.45 * np.maximum(normal @ _LIGHT, 0) + 0.25 * np.abs(np.sum(normal * view, -1))
    rgb = np.where(hit[:, None], base * light[:, None], 0.0)
    cat = np.where(
        ~hit,
        Category.NONE,
        np.where(is_box, scene.category[i_best], np.where(is_floor, Category.FLOOR, Category.CEILING)),
    )
    h, w = cam.height, cam.width
    rgb8 = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8).reshape(h, w, 3)
    return rgb8, np.where(hit, t, 0).reshape(h, w).astype(np.float32), cat.reshape(h, w)


def run(repeats: int = 5) -> dict:
    """Benchmarks both renderers at each size; returns the JSON-able results."""
    scene = bench_scene()
    room = scene.rooms[1]
    pose = Pose((room[0] + room[2]) / 2, room[1] + 0.4, 0.4, math.radians(20))
    arrays = scene.arrays(scene.num_boxes)
    out: dict = {
        "boxes": scene.num_boxes,
        "objects": len(scene.object_ids()),
        "repeats": repeats,
        "backend": jax.default_backend(),
    }
    for w, h in SIZES:
        cam = CameraConfig(width=w, height=h, hfov_deg=90.0)
        render = make_renderer(cam, scene.num_boxes)
        center = jnp.asarray(camera_center(pose, cam), jnp.float32)
        rot = jnp.asarray(rotation_world_to_camera(pose.yaw, pose.pitch), jnp.float32)
        t0 = time.perf_counter()
        frame = jax.block_until_ready(render(arrays, center, rot))
        compile_s = time.perf_counter() - t0
        ref_rgb, ref_depth, ref_cat = numpy_render(scene, pose, cam)
        np.testing.assert_allclose(np.asarray(frame.depth), ref_depth, rtol=1e-4, atol=1e-4)
        cat_agree = float(np.mean(np.asarray(frame.category) == ref_cat))
        assert cat_agree > 0.999, cat_agree
        t0 = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(render(arrays, center, rot))
        ours = repeats / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(repeats):
            numpy_render(scene, pose, cam)
        ref = repeats / (time.perf_counter() - t0)
        key = f"{w}x{h}"
        out.update(
            {
                f"ours_fps_{key}": ours,
                f"numpy_fps_{key}": ref,
                f"speedup_{key}": ours / ref,
                f"compile_s_{key}": compile_s,
                f"category_agreement_{key}": cat_agree,
                f"rgb_mean_abs_diff_{key}": float(np.mean(np.abs(np.asarray(frame.rgb, float) - ref_rgb))),
            }
        )
        print(
            f"{key}: ours {ours:.2f} fps, numpy {ref:.2f} fps, speedup {ours / ref:.2f}x, compile {compile_s:.2f}s"
        )
    return out


def main(argv: list[str]) -> None:
    del argv
    res = run(_REPEATS.value)
    if _JSON.value:
        os.makedirs(os.path.dirname(os.path.abspath(_JSON.value)), exist_ok=True)
        with open(_JSON.value, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    app.run(main)
