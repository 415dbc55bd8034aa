"""`ObjectNavEnv`: the online `Env` (envs/protocol.py) over `ProceduralSimulator` or any other `Simulator`
(`envs/embodied/habitat.HabitatSimulator`), with Algorithm 1 as the expert from the agent's current pose.

Why here and not in envs/: the expert is Algorithm 1 (`data.visual_target`) and the task type is
`data.embodied_episodes.ObjectNavEpisode`; envs/ may import neither (DESIGN.md's layering), so the adapter
sits beside them and reuses them.

Expert (`expert_action`), replanned at every turn from where the agent actually is:
  1. goal = the episode's view point nearest by geodesic distance; the object to face before stopping is
     the instance nearest that view point (as `embodied_episodes.objectnav_trajectory`);
  2. A* from here to the goal, waypoints every `EpisodeConfig.step_length` (`waypoints_along`);
  3. Algorithm 1 from the current pose on those waypoints (`collect_visual_target_steps`), of which only
     the first action is taken. It runs on a scratch copy of the simulator up to its first moveto (the
     view actions before it are executed there, so Algorithm 1's own bound of `max_view_actions` view
     actions still holds: a state where it would turn back and forth, or look down at the pitch limit,
     fails instead of advising a turn that the next turn's replan undoes). No moveto left = the view
     actions toward the object, then stop.
  Recovery (a departure; Algorithm 1 never visits such states): where Algorithm 1 fails from here (e.g. the
  agent looked down, so the next waypoint or the object is above the image and no look_up exists), the
  expert walks to the farthest point of the A* path that the current frame shows (floor, depth agreeing):
  a moveto, which also resets the pitch; from the base pitch that point must be at least
  `visual_target.min_move` away. Only when no such point exists is the advice a dead end, as it is when
  no view point is reachable. Depth-edge targets (`EpisodeConfig.depth_edge_*`) are not used online.

`state_key()` = ("embodied", scene seed, grid row, grid column, heading bin, pitch in whole degrees): the
floor position quantised to the navigation grid's cells (`NavGrid.to_cell`, `SimConfig.cell_size`), the
yaw to `heading_bins` sectors centred on the turn headings (default 4: the 90° turn step), and the pitch,
which only takes the discrete values base + k·pitch_step (clamped at max_pitch_deg).

Success (`info["success"]`): the agent called stop with the geodesic distance to the nearest view point
below `success_radius` (0.3 m, VLMnav's radius, eval/objectnav.py); the last turn's info also carries
distance_to_goal, path_length and stopped.

Another simulator (`simulator=`, e.g. Habitat): what the env then reads is the `Simulator` protocol
(reset, observe, step, geodesic_distance, shortest_path) plus base_pose, pose, done, camera and
distance_traveled, and `copy.copy(simulator)` must give a probe whose steps leave the original's pose alone
(HabitatSimulator re-applies its own pose at every observation). Without our scene and grid: the episode's
`object_centers` give the object to face (the instance whose centre is nearest the goal view point), the
geodesic distances come from `geodesic_distance` per view point, the state key quantises x and z to
`SimConfig.cell_size` cells from the origin, and a frame without a category map (−1 everywhere, Habitat
without `category_of`) takes a path point as floor by its depth alone, as Algorithm 1 does.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Hashable
from typing import Any

import numpy as np

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data.embodied_episodes import EpisodeConfig, ObjectNavEpisode
from navimaster_jax.data.visual_target import (
    TrajectoryCollectionError,
    collect_visual_target_steps,
    waypoints_along,
)
from navimaster_jax.envs.embodied.camera import in_image, project, world_to_camera
from navimaster_jax.envs.embodied.navgrid import UnreachableError, footprint_distance, resample_path
from navimaster_jax.envs.embodied.scene import CATEGORY_NAMES, Category, Scene, generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig
from navimaster_jax.envs.protocol import EnvBase, ExpertAdvice

__all__ = ["ObjectNavEnv"]


class _FirstAction(Exception):  # a signal that carries Algorithm 1's first action, not an error
    def __init__(self, action: Action):
        super().__init__(action)
        self.action = action


class _Probe:
    """A scratch copy of the simulator for Algorithm 1: view actions (turns, look_down) run on the copy,
    which renders their frames; the first moveto raises with the first action, so the real simulator never
    moves. (A shallow copy: scene, grid and renderer arrays are shared; pose and frame are its own.)"""

    def __init__(self, sim: ProceduralSimulator):
        self._sim = copy.copy(sim)
        self._first: Action | None = None

    def __getattr__(self, name: str):
        return getattr(self._sim, name)

    def step(self, action: Action):
        self._first = self._first or action
        if action.type is ActionType.MOVETO:
            raise _FirstAction(self._first)
        return self._sim.step(action)


class ObjectNavEnv(EnvBase):
    """`Env` over `ProceduralSimulator` (or `simulator`): `reset(task: ObjectNavEpisode, seed)`, seed = the
    scene seed.

    The episode ends at stop or after `max_steps` turns. See the module docstring for the expert, the
    state key and success.

    Args:
      config: the simulator (camera, scene generator, grid).
      episode: step_length and visual_target (Algorithm 1's knobs) of the expert.
      max_steps: turns per episode (VLMnav's benchmark: 40).
      success_radius: metres from the nearest view point within which a stop succeeds.
      heading_bins: yaw sectors of the state key.
      scene_fn: scene seed → Scene (default `generate_scene(seed, config.scene)`; tests pass hand-made
        scenes). The last scene is kept, so G resets to one seed build it once per env.
      simulator: another simulator to run in (module docstring; its scene is its own, scene_fn and
        config.scene are unused, config.cell_size quantises the state key); None = a ProceduralSimulator of
        config.
    """

    domain = Domain.EMBODIED
    prompt_task = "navigation"

    def __init__(
        self,
        config: SimConfig | None = None,
        *,
        episode: EpisodeConfig | None = None,
        max_steps: int = 40,
        success_radius: float = 0.3,
        heading_bins: int = 4,
        scene_fn: Callable[[int], Scene] | None = None,
        simulator: Any = None,
    ):
        super().__init__(max_steps)
        ok = isinstance(success_radius, int | float) and math.isfinite(success_radius) and success_radius > 0
        if not ok:
            raise ValueError(
                f"ObjectNavEnv.success_radius must be a finite number > 0, got {success_radius!r}"
            )
        if isinstance(heading_bins, bool) or not isinstance(heading_bins, int) or heading_bins < 1:
            raise ValueError(f"ObjectNavEnv.heading_bins must be an integer >= 1, got {heading_bins!r}")
        self.config = config or SimConfig()
        self.episode_config = episode or EpisodeConfig()
        self.success_radius, self.heading_bins = float(success_radius), heading_bins
        self._scene_fn = scene_fn or (lambda s: generate_scene(s, self.config.scene))
        self._sim = ProceduralSimulator(self.config) if simulator is None else simulator
        self._procedural = isinstance(self._sim, ProceduralSimulator)  # our scene and grid are there
        self._scene: Scene | None = None
        self._scene_seed: int | None = None
        self.task: ObjectNavEpisode | None = None

    @property
    def simulator(self) -> Any:
        self._require_started()
        return self._sim

    def _start(self, task: Any, seed: int) -> None:
        if not isinstance(task, ObjectNavEpisode):
            raise ValueError(
                f"ObjectNavEnv.reset: task must be a data.embodied_episodes.ObjectNavEpisode, got "
                f"{type(task).__name__} (a GUI task goes to envs.protocol.GuiEnv)"
            )
        if seed != task.scene_seed:
            raise ValueError(
                f"ObjectNavEnv.reset: seed {seed} is not the episode's scene_seed {task.scene_seed} "
                "(an ObjectNav episode exists only in its own scene)"
            )
        if len(task.view_points) == 0:
            raise ValueError("ObjectNavEnv.reset: task.view_points is empty (no goal to reach)")
        if not self._procedural and task.object_centers is None:
            raise ValueError(
                "ObjectNavEnv.reset: task.object_centers is None, but a simulator other than "
                "ProceduralSimulator has no scene to read the goal objects' centres from"
            )
        if not self._procedural:
            self._scene_seed = seed  # the simulator's own scene
        elif self._scene is None or self._scene_seed != seed:
            self._scene, self._scene_seed = self._scene_fn(seed), seed
        x, z, yaw = task.start
        self._sim.reset(self._scene, self._sim.base_pose(x, z, yaw))
        self.task, self.instruction = task, f"Find the {CATEGORY_NAMES[task.category]}."

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        obs = self._sim.observe()
        return obs.rgb, obs.depth

    def _apply(self, action: Action) -> tuple[str | None, dict[str, Any]]:
        try:
            self._sim.step(action)
        except ValueError as e:  # a moveto onto a pixel without depth (UnreachableError is one too)
            return str(e), {}
        return None, {"pose": self._sim.pose}

    def _terminal(self) -> bool:
        return self._sim.done

    def _success(self) -> bool:
        return self._sim.done and self.distance_to_goal() < self.success_radius

    def _final_info(self) -> dict[str, Any]:
        return {
            "distance_to_goal": self.distance_to_goal(),
            "path_length": self._sim.distance_traveled,
            "stopped": self._sim.done,
        }

    def distance_to_goal(self) -> float:
        """Geodesic metres from the agent to the nearest view point (inf if none is reachable)."""
        self._require_started()
        return float(self._view_point_distances().min())

    def _view_point_distances(self) -> np.ndarray:
        """(K,) geodesic metres from the agent to each view point (inf where unreachable)."""
        sim = self._sim
        here = (sim.pose.x, sim.pose.z)
        if self._procedural:  # one grid search for all of them
            dist = sim.grid.distances_from(here)
            return np.array([dist[sim.grid.to_cell(p)] for p in self.task.view_points], float)
        return np.array([sim.geodesic_distance(here, tuple(p)) for p in self.task.view_points], float)

    def state_key(self) -> Hashable:
        self._require_started()
        p = self._sim.pose
        if self._procedural:
            row, col = self._sim.grid.to_cell((p.x, p.z))
        else:
            cell = self.config.cell_size
            row, col = math.floor(p.z / cell), math.floor(p.x / cell)
        heading = round(p.yaw / (2 * math.pi / self.heading_bins)) % self.heading_bins
        return ("embodied", self._scene_seed, int(row), int(col), int(heading), round(math.degrees(p.pitch)))

    def _expert(self) -> ExpertAdvice:
        sim, ep, cfg = self._sim, self.task, self.episode_config
        here = np.array([sim.pose.x, sim.pose.z])
        d = self._view_point_distances()
        if not np.isfinite(d).any():
            return ExpertAdvice(None, dead_end="no view point of the goal is reachable from here")
        goal = ep.view_points[int(np.argmin(d))]
        look_at = self._object_to_face(goal)
        try:
            path = sim.shortest_path(here, goal)
        except UnreachableError as e:
            return ExpertAdvice(None, dead_end=str(e))
        wps = waypoints_along(path, cfg.step_length)
        try:
            steps = collect_visual_target_steps(_Probe(sim), wps, config=cfg.visual_target, look_at=look_at)
            return ExpertAdvice(steps[0].action)  # no moveto left: view actions toward the object, or stop
        except _FirstAction as first:
            return ExpertAdvice(first.action)
        except (TrajectoryCollectionError, UnreachableError) as e:
            failure = str(e)
        walk = self._walk_visible(path)
        if walk is None:
            return ExpertAdvice(None, dead_end=f"Algorithm 1: {failure}; no path point in view")
        return ExpertAdvice(walk, instruction=f"recovery: {failure}")

    def _object_to_face(self, goal: np.ndarray) -> np.ndarray:
        """The world centre of the episode's instance nearest the goal view point (module docstring)."""
        ep, sim = self.task, self._sim
        if ep.object_centers is not None:  # by centre distance (no footprints without our scene)
            centers = np.asarray(ep.object_centers, float).reshape(-1, 3)
            return centers[int(np.argmin(np.hypot(centers[:, 0] - goal[0], centers[:, 2] - goal[1])))]
        inst = min(ep.instance_ids, key=lambda i: float(footprint_distance(goal[0], goal[1], sim.scene, i)))
        return sim.scene.center[inst]

    def _walk_visible(self, path: np.ndarray) -> Action | None:
        """moveto the farthest point of `path` that the current frame shows (module docstring), or None."""
        sim, vt = self._sim, self.episode_config.visual_target
        obs, cam = sim.observe(), sim.camera
        here = np.array([obs.pose.x, obs.pose.z])
        pitched = obs.pose.pitch > math.radians(cam.base_pitch_deg) + 1e-6
        dense = resample_path(path, 0.1)  # (K, 2)
        pc = world_to_camera(np.stack([dense[:, 0], np.zeros(len(dense)), dense[:, 1]], -1), obs.pose, cam)
        px = project(pc, cam)  # (K, 2)
        for k in range(len(dense) - 1, -1, -1):
            w = float(pc[k, 2])
            if w <= 1e-6 or not in_image(px[k], cam):
                continue
            if not pitched and np.linalg.norm(dense[k] - here) < vt.min_move:
                continue
            col, row = int(px[k, 0]), int(px[k, 1])
            cat = int(obs.category[row, col])
            floor = cat == Category.FLOOR or cat < 0  # −1: no category map, the depth alone decides
            if floor and abs(float(obs.depth[row, col]) - w) <= vt.occlusion_tol + 0.03 * w:
                return Action(ActionType.MOVETO, point=(float(col), float(row)))
        return None
