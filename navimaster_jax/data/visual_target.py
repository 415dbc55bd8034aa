"""Algorithm 1 of the paper: turn A* waypoints into a visual-target trajectory of turns, moveto(x, y)
and a final stop, executing every action in the simulator so each step's observation is what the agent
actually sees.

For waypoint s_{k+1}, seen from the agent's current pose:
  * eq. 1: s' = (u', v', w') = R_wc (s_{k+1} − c), the standard world→camera transform (camera.py states the
    frames: u' right, v' down, w' forward; the paper's "r⁻¹ × (…) × r" denotes the same rotation);
  * eq. 2: p = (W/2 + f·u'/w', H/2 + f·v'/w');
  * while p ∉ [0, W) × [0, H): turn_around if w' ≤ 0, else turn_left if x < 0, turn_right if x ≥ W,
    look_down if y ≥ H — each executed and recorded with its observation; at most `max_view_actions`.
  * then moveto(p) with the observation in which p is inside the image.
Departures, each needed to make the recorded actions reproduce the path:
  * the agent's pose after each moveto comes from the simulator (not the ideal s_{k+1}), so projection
    errors do not accumulate and the trajectory replays exactly;
  * a waypoint hidden behind an obstacle (the pixel's depth disagrees with w') is first approached through
    the farthest point of the path toward it that the camera can see (turning / looking down as needed);
    waypoints closer than `min_move` are skipped;
  * with `look_at` (ObjectNav), before the stop the agent turns until that 3-D point is in view;
  * with `depth_edges` (EpisodeConfig.depth_edge_*), a share of the moveto steps aims at the walkable floor
    pixel nearest the waypoint's pixel whose neighbourhood spans a depth discontinuity, its floor point
    within `max_shift` metres of the route from the agent through this waypoint to the next; the final
    waypoint and detours are never moved.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data.trajectory import Step, Trajectory
from navimaster_jax.envs.embodied.camera import (
    CameraConfig,
    Pose,
    backproject,
    camera_to_world,
    project,
    world_to_camera,
)
from navimaster_jax.envs.embodied.depth_edges import EdgeQuota, EdgeSpec, edge_target
from navimaster_jax.envs.embodied.navgrid import path_length, resample_path
from navimaster_jax.envs.embodied.scene import Category, segment_clear
from navimaster_jax.envs.embodied.simulator import Observation, Simulator


class TrajectoryCollectionError(RuntimeError):
    """Algorithm 1 could not bring a waypoint into view or reach it."""


@dataclasses.dataclass(frozen=True)
class VisualTargetConfig:
    """Knobs of Algorithm 1.

    Attributes:
      max_view_actions: bound on consecutive turn / look_down actions per waypoint.
      min_move: waypoints nearer than this (metres) are skipped.
      occlusion_tol: a pixel shows the waypoint when |depth − w'| ≤ occlusion_tol + 3 % of w'.
      max_detours: how many times an occluded waypoint may be approached through a nearer visible point.
    """

    max_view_actions: int = 4
    min_move: float = 0.3
    occlusion_tol: float = 0.08
    max_detours: int = 3


def view_action(point_world, pose: Pose, cam: CameraConfig) -> tuple[ActionType | None, np.ndarray]:
    """Algorithm 1's test for one 3-D point: the view-shifting action needed, or None if it is in view.

    Args:
      point_world: (x, y, z) world point.
      pose: the agent pose.
      cam: the camera.

    Returns:
      (action type or None, projected pixel (2,); meaningless when the point is behind the camera).

    Raises:
      TrajectoryCollectionError: if the point is above the image (no look_up action exists).
    """
    pc = world_to_camera(np.asarray(point_world, float), pose, cam)
    if pc[2] <= 1e-6:
        return ActionType.TURN_AROUND, np.array([np.nan, np.nan])
    px = project(pc, cam)
    if px[0] < 0:
        return ActionType.TURN_LEFT, px
    if px[0] >= cam.width:
        return ActionType.TURN_RIGHT, px
    if px[1] >= cam.height:
        return ActionType.LOOK_DOWN, px
    if px[1] < 0:
        raise TrajectoryCollectionError(
            f"point {tuple(np.round(point_world, 3))} projects above the image at {px}"
        )
    return None, px


def _floor(p2) -> np.ndarray:
    return np.array([p2[0], 0.0, p2[1]])


class _Recorder:
    def __init__(self, sim: Simulator):
        self.sim, self.steps = sim, []
        self.obs: Observation = sim.observe()

    def do(self, action: Action, **meta) -> None:
        o = self.obs
        self.steps.append(
            Step(image=o.rgb, action=action, depth=o.depth, meta={"pose": o.pose.to_dict(), **meta})
        )
        self.obs = self.sim.step(action)

    def bring_into_view(
        self, point_world, k: int, cfg: VisualTargetConfig, allow_look_down: bool = True
    ) -> np.ndarray | None:
        cam = self.sim.camera
        for _ in range(cfg.max_view_actions + 1):
            a, px = view_action(point_world, self.obs.pose, cam)
            if a is None or (a == ActionType.LOOK_DOWN and not allow_look_down):
                return px
            if self._view_run() >= cfg.max_view_actions:
                break
            self.do(Action(a), waypoint=k)
        raise TrajectoryCollectionError(
            f"waypoint {k}: not in view after {cfg.max_view_actions} view actions"
        )

    def _view_run(self) -> int:
        n = 0
        for s in reversed(self.steps):
            if s.action.type in (ActionType.MOVETO, ActionType.STOP):
                break
            n += 1
        return n

    def visible(self, point_world, px, cfg: VisualTargetConfig) -> bool:
        cam = self.sim.camera
        col, row = int(px[0]), int(px[1])
        w = world_to_camera(np.asarray(point_world, float), self.obs.pose, cam)[2]
        d = float(self.obs.depth[row, col])
        cat = int(self.obs.category[row, col])
        # A simulator without a category map (−1, e.g. Habitat without a mapping) is judged by depth alone.
        return cat in (Category.FLOOR, -1) and abs(d - w) <= cfg.occlusion_tol + 0.03 * w


def collect_visual_target_steps(
    sim: Simulator,
    waypoints: np.ndarray,
    *,
    config: VisualTargetConfig | None = None,
    look_at: np.ndarray | None = None,
    depth_edges: EdgeSpec | None = None,
    rng: np.random.Generator | None = None,
) -> list[Step]:
    """Runs Algorithm 1 from the simulator's current pose (which should be at waypoints[0]).

    Args:
      sim: a reset simulator.
      waypoints: (m+1, 2) floor points (x, z) s_0..s_m, consecutive ones within view range.
      config: algorithm knobs.
      look_at: optional (x, y, z) point to turn toward before the final stop.
      depth_edges: optional depth-edge requirement for a share of the moveto targets (module docstring);
        such steps carry meta "depth_edge".
      rng: draws the phase of the depth-edge quota; required with `depth_edges`.

    Returns:
      The steps (observation, action) ending with stop; Step.depth and Step.meta["pose"] filled.

    Raises:
      TrajectoryCollectionError: if a waypoint cannot be brought into view or is hidden beyond repair.
    """
    cfg = config or VisualTargetConfig()
    if depth_edges is not None and rng is None:
        raise ValueError("collect_visual_target_steps: depth_edges needs an rng for its quota")
    quota = None if depth_edges is None else EdgeQuota(depth_edges.fraction, rng)
    rec = _Recorder(sim)
    wps = np.asarray(waypoints, float)
    for k in range(1, len(wps)):
        goal, detouring = wps[k], False
        for _detour in range(cfg.max_detours + 1):
            here = np.array([rec.obs.pose.x, rec.obs.pose.z])
            if np.linalg.norm(goal - here) < cfg.min_move:
                if not detouring:
                    break
                goal, detouring = wps[k], False
                continue
            px = rec.bring_into_view(_floor(goal), k, cfg)
            if not rec.visible(_floor(goal), px, cfg):
                goal, detouring = _unoccluded_point_toward(rec, here, wps[k], cfg), True
                continue
            point = (float(int(px[0])), float(int(px[1])))  # integer pixels, as the public data stores
            target, edge = goal, {}
            if quota is not None:
                hit = None
                if quota.want() and not detouring and k < len(wps) - 1:
                    hit = _edge_moveto(rec, goal, wps[k + 1], px, depth_edges)
                quota.record(hit is not None)
                if hit is not None:
                    (point, target), edge = hit, {"depth_edge": True}
            rec.do(
                Action(ActionType.MOVETO, point=point),
                waypoint=k,
                target_world=[float(target[0]), float(target[1])],
                **edge,
            )
            if not detouring:
                break
            goal, detouring = wps[k], False
        else:
            raise TrajectoryCollectionError(f"waypoint {k} stays hidden after {cfg.max_detours} detours")
    if look_at is not None:
        rec.bring_into_view(np.asarray(look_at, float), len(wps), cfg, allow_look_down=False)
    o = rec.obs
    rec.steps.append(
        Step(image=o.rgb, action=Action(ActionType.STOP), depth=o.depth, meta={"pose": o.pose.to_dict()})
    )
    return rec.steps


def _edge_moveto(rec: _Recorder, goal, ahead, px, spec: EdgeSpec):
    """(pixel, floor point) of a walkable floor pixel at a depth edge whose floor point lies within
    `spec.max_shift` of the route agent → goal → ahead (the next waypoint), nearest `px` in the image;
    None when the view has none."""
    obs, cam = rec.obs, rec.sim.camera
    h, w = obs.depth.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    world = camera_to_world(backproject(np.stack([jj, ii], -1), obs.depth, cam), obs.pose, cam)  # (H, W, 3)
    xz = world[..., [0, 2]]
    here = np.array([obs.pose.x, obs.pose.z])
    off_route = np.minimum(_to_segment(xz, here, goal), _to_segment(xz, goal, np.asarray(ahead, float)))
    cand = (obs.category == Category.FLOOR) & (off_route <= spec.max_shift)
    grid = getattr(rec.sim, "grid", None)
    if grid is not None:  # only floor the agent can walk to from here (ProceduralSimulator)
        dist = grid.distances_from(here)
        cells = np.floor((xz - np.asarray(grid.origin)) / grid.cell_size).astype(int)  # (H, W, 2): col, row
        rows, cols = cells[..., 1], cells[..., 0]
        on = (rows >= 0) & (rows < dist.shape[0]) & (cols >= 0) & (cols < dist.shape[1])
        reach = np.zeros_like(on)
        reach[on] = np.isfinite(dist[rows[on], cols[on]])
        cand &= reach
    point = edge_target(obs.depth, cand, px, gap=spec.gap, radius=spec.radius)
    if point is None:
        return None
    return point, xz[int(point[1]), int(point[0])]


def _to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (..., 2) to the segment a–b."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _unoccluded_point_toward(rec: _Recorder, here, target, cfg: VisualTargetConfig) -> np.ndarray:
    """The farthest point of the navigable path here→target with a clear line of sight from the camera.

    Occlusion is tested geometrically when the simulator exposes its `scene` (ProceduralSimulator);
    otherwise the path's midpoint is used, and the depth check at moveto time decides again.
    """
    path = rec.sim.shortest_path(here, target)
    dense = resample_path(path, 0.1)
    scene = getattr(rec.sim, "scene", None)
    if scene is None:
        return dense[len(dense) // 2]
    eye = np.array([rec.obs.pose.x, rec.sim.camera.camera_height, rec.obs.pose.z])
    for p in dense[::-1]:
        if np.linalg.norm(p - here) < cfg.min_move:
            break
        if segment_clear(scene, eye, _floor(p)):
            return p
    raise TrajectoryCollectionError(
        f"no unoccluded point on the {path_length(path):.2f} m path toward {tuple(np.round(target, 2))}"
    )


def visual_target_trajectory(
    sim: Simulator,
    instruction: str,
    waypoints: np.ndarray,
    *,
    source: str,
    episode_id: str,
    meta: dict | None = None,
    look_at: np.ndarray | None = None,
    config: VisualTargetConfig | None = None,
    depth_edges: EdgeSpec | None = None,
    rng: np.random.Generator | None = None,
) -> Trajectory:
    """Algorithm 1 wrapped into an embodied `Trajectory` (see `collect_visual_target_steps`)."""
    steps = collect_visual_target_steps(
        sim, waypoints, config=config, look_at=look_at, depth_edges=depth_edges, rng=rng
    )
    return Trajectory(
        instruction=instruction,
        domain=Domain.EMBODIED,
        steps=steps,
        source=source,
        episode_id=episode_id,
        meta=dict(meta or {}),
    )


def waypoints_along(path: np.ndarray, step_length: float) -> np.ndarray:
    """A* path → waypoints every `step_length` metres (s_0 = start, s_m = goal).

    Raises:
      ValueError: if step_length is not positive.
    """
    if not math.isfinite(step_length) or step_length <= 0:
        raise ValueError(f"step_length must be a positive number of metres, got {step_length}")
    return resample_path(path, step_length)
