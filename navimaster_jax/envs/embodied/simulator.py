"""The embodied simulator protocol and our procedural implementation.

Action semantics (paper appendix D, official_code.md §6):
  * moveto(x, y): the pixel is back-projected with the depth map (z-depth, camera.py) to a 3-D point; its
    foot on the floor is the target. The agent walks the A* path to the target, or — when the target is
    blocked (furniture, wall) or unreachable — to the reachable free cell nearest to it; with
    `max_move_m` set it stops after that much path length. Afterwards the agent faces the direction it
    moved (start → end) and the pitch returns to `base_pitch_deg`.
  * turn_left / turn_right: yaw ∓ 90°; turn_around: yaw + 180°. Turns keep the pitch, so a look_down
    followed by a turn still looks down (Algorithm 1 relies on this); only moveto resets it.
  * look_down: pitch + `pitch_step_deg`, clamped at `max_pitch_deg`.
  * stop: no motion; `done` becomes True.
GUI action types raise ValueError, as does a moveto without a point or with a point outside the image.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from navimaster_jax.actions import Action, ActionType
from navimaster_jax.envs.embodied.camera import (
    CameraConfig,
    Pose,
    backproject,
    camera_to_world,
    in_image,
    wrap_angle,
)
from navimaster_jax.envs.embodied.navgrid import NavGrid, path_length
from navimaster_jax.envs.embodied.render import render_frame
from navimaster_jax.envs.embodied.scene import Scene, SceneConfig, generate_scene


class Observation(NamedTuple):
    """What the agent sees at `pose`."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth, metres
    instance: np.ndarray  # (H, W) int32, −1 for floor / ceiling
    category: np.ndarray  # (H, W) int32 scene.Category
    pose: Pose


@runtime_checkable
class Simulator(Protocol):
    """What Algorithm 1, the episode builders and the closed-loop evaluator need from a simulator."""

    camera: CameraConfig

    def reset(self, scene, pose: Pose) -> Observation: ...

    def observe(self) -> Observation: ...

    def step(self, action: Action) -> Observation: ...

    def geodesic_distance(self, a, b) -> float: ...

    def shortest_path(self, a, b) -> np.ndarray: ...


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything the procedural simulator needs.

    Attributes:
      camera: the RGB-D camera.
      scene: procedural scene generator knobs (its max_boxes fixes the renderer's padded box count).
      cell_size: navigability grid cell, metres.
      agent_radius: obstacle inflation, metres (Habitat ObjectNav: 0.18).
      agent_height: obstacles whose bottom is at or above this are ignored (door lintels).
      max_move_m: optional cap on the path length of one moveto (None: walk all the way).
    """

    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    cell_size: float = 0.1
    agent_radius: float = 0.18
    agent_height: float = 1.5
    max_move_m: float | None = None


class ProceduralSimulator:
    """Simulator over procedural scenes rendered by the JAX renderer (see the module docstring)."""

    def __init__(self, config: SimConfig | None = None):
        config = config or SimConfig()
        self.config = config
        self.camera = config.camera
        self.scene: Scene | None = None
        self.grid: NavGrid | None = None
        self._arrays = None
        self._pose: Pose | None = None
        self._obs: Observation | None = None
        self.done = False
        self.distance_traveled = 0.0

    @property
    def pose(self) -> Pose:
        self._require()
        return self._pose

    def load_scene(self, scene: Scene | int) -> Scene:
        """Makes `scene` (or the scene generated from that seed) current and builds its grid."""
        if not isinstance(scene, Scene):
            scene = generate_scene(int(scene), self.config.scene)
        if self.scene is not scene:
            self.scene = scene
            self.grid = NavGrid(
                scene, self.config.cell_size, self.config.agent_radius, self.config.agent_height
            )
            self._arrays = scene.arrays(self.config.scene.max_boxes)
        return scene

    def reset(self, scene: Scene | int, pose: Pose) -> Observation:
        """Places the agent; the pitch of `pose` is used as given.

        Raises:
          ValueError: if the pose is inside an obstacle (inflated by the agent radius) or off the floor.
        """
        self.load_scene(scene)
        if not self.grid.is_navigable((pose.x, pose.z)):
            raise ValueError(
                f"reset: start pose ({pose.x:.3f}, {pose.z:.3f}) of scene {self.scene.seed} is inside a wall or "
                "obstacle (or off the floor)"
            )
        self.done, self.distance_traveled = False, 0.0
        self._set_pose(Pose(float(pose.x), float(pose.z), wrap_angle(float(pose.yaw)), float(pose.pitch)))
        return self._obs

    def base_pose(self, x: float, z: float, yaw: float) -> Pose:
        """A pose with the camera's base pitch."""
        return Pose(float(x), float(z), float(yaw), math.radians(self.camera.base_pitch_deg))

    def observe(self) -> Observation:
        self._require()
        return self._obs

    def step(self, action: Action) -> Observation:
        """Executes one embodied action and returns the new observation (see the module docstring)."""
        self._require()
        p, cam = self._pose, self.camera
        t = action.type
        if t == ActionType.TURN_LEFT:
            new = p._replace(yaw=wrap_angle(p.yaw - math.pi / 2))
        elif t == ActionType.TURN_RIGHT:
            new = p._replace(yaw=wrap_angle(p.yaw + math.pi / 2))
        elif t == ActionType.TURN_AROUND:
            new = p._replace(yaw=wrap_angle(p.yaw + math.pi))
        elif t == ActionType.LOOK_DOWN:
            new = p._replace(
                pitch=min(p.pitch + math.radians(cam.pitch_step_deg), math.radians(cam.max_pitch_deg))
            )
        elif t == ActionType.STOP:
            self.done = True
            return self._obs
        elif t == ActionType.MOVETO:
            new = self._moveto(action)
        else:
            raise ValueError(
                f"step: {t.name} is not an embodied action (expected moveto/turn_*/look_down/stop)"
            )
        self._set_pose(new)
        return self._obs

    def pixel_to_floor(self, point) -> np.ndarray:
        """Back-projects an image point of the current observation to the floor point (x, z) below it."""
        cam = self.camera
        if point is None or not in_image(np.asarray(point, float), cam):
            raise ValueError(
                f"moveto: point {point} is missing or outside the {cam.width}x{cam.height} image"
            )
        col, row = int(point[0]), int(point[1])
        d = float(self._obs.depth[row, col])
        if d <= 0:
            raise ValueError(f"moveto: pixel {point} has no depth (the ray hits nothing)")
        # The ray through the pixel centre is the one the renderer cast, so its depth is exact there.
        centre = np.array([col + 0.5, row + 0.5])
        world = camera_to_world(backproject(centre, d, cam), self._pose, cam)
        return world[[0, 2]]

    def _moveto(self, action: Action) -> Pose:
        p = self._pose
        start = np.array([p.x, p.z])
        target = self.grid.nearest_reachable(self.pixel_to_floor(action.point), start)
        path = self.grid.shortest_path(start, target)
        if self.config.max_move_m is not None:
            path = _clip_path(path, self.config.max_move_m)
        end = path[-1]
        self.distance_traveled += path_length(path)
        delta = end - start
        yaw = math.atan2(delta[0], delta[1]) if np.linalg.norm(delta) > 1e-6 else p.yaw
        return Pose(float(end[0]), float(end[1]), wrap_angle(yaw), math.radians(self.camera.base_pitch_deg))

    def geodesic_distance(self, a, b) -> float:
        """Navigable path length between floor points (x, z); inf if unreachable."""
        self._require_scene()
        return self.grid.geodesic_distance(a, b)

    def shortest_path(self, a, b) -> np.ndarray:
        """(K, 2) navigable path from a to b. Raises UnreachableError (a ValueError)."""
        self._require_scene()
        return self.grid.shortest_path(a, b)

    def _set_pose(self, pose: Pose) -> None:
        self._pose = pose
        f = render_frame(self._arrays, pose, self.camera)
        self._obs = Observation(f.rgb, f.depth, f.instance, f.category, pose)

    def _require_scene(self) -> None:
        if self.grid is None:
            raise RuntimeError("simulator has no scene: call load_scene(scene) or reset(scene, pose) first")

    def _require(self) -> None:
        if self._pose is None:
            raise RuntimeError("simulator used before reset(scene, pose)")


def _clip_path(path: np.ndarray, max_len: float) -> np.ndarray:
    """Truncates a polyline after `max_len` metres."""
    out, left = [path[0]], max_len
    for a, b in itertools.pairwise(path):
        seg = float(np.linalg.norm(b - a))
        if seg >= left:
            out.append(a + (b - a) * (left / seg if seg > 0 else 0.0))
            return np.stack(out)
        out.append(b)
        left -= seg
    return np.stack(out)
