"""Embodied episodes on procedural scenes: ObjectNav ("find the bed"), waypoint following ("go to the
table, then the sofa") and RoboPoint-style spatial-affordance samples ("point to free floor space left of
the sofa"), each turned into a `Trajectory(domain=Domain.EMBODIED)`.

ObjectNav goals follow Habitat/VLMnav (eval_protocols.md §6–7): the view points of an instance are the
free, reachable grid cells within `view_radius` (1 m) of its footprint with a clear line of sight to it;
success is judged against the nearest view point of any instance of the category.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data.trajectory import Step, Trajectory
from navimaster_jax.data.visual_target import VisualTargetConfig, visual_target_trajectory, waypoints_along
from navimaster_jax.envs.embodied.camera import backproject, camera_to_world, world_to_camera
from navimaster_jax.envs.embodied.depth_edges import (
    EdgeQuota,
    EdgeSpec,
    check_depth_edge_settings,
    edge_target,
)
from navimaster_jax.envs.embodied.navgrid import footprint_distance
from navimaster_jax.envs.embodied.scene import CATEGORY_NAMES, Category, Scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator


class EpisodeSamplingError(RuntimeError):
    """No valid episode could be sampled in this scene (the caller tries another scene)."""


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Episode sampling knobs (metres).

    Attributes:
      step_length: waypoint spacing for Algorithm 1 (within the camera's view range).
      view_radius: view points lie within this distance of the instance footprint.
      min_geodesic: start-to-goal geodesic distance lower bound.
      affordance_min_pixels: fraction of the image a target mask must cover at least.
      affordance_region: free floor within this distance of the reference object counts for relations.
      depth_edge_fraction: share of moveto and affordance targets placed at a depth discontinuity, so that
        a point `depth_edge_radius` px off lands ≥ `depth_edge_gap` metres nearer or farther (where the
        reward's depth gate θh decides); 0 (default) keeps every target where Algorithm 1 / the mask
        centroid puts it.
      depth_edge_gap: metres the depth within `depth_edge_radius` px of such a target must span (≥).
      depth_edge_radius: neighbourhood radius of the depth-edge test, pixels of the frame.
      depth_edge_max_shift: how far (metres) a moveto target may move from its waypoint to an edge.
    """

    step_length: float = 1.5
    view_radius: float = 1.0
    min_geodesic: float = 2.0
    affordance_min_pixels: float = 0.004
    affordance_region: float = 1.0
    depth_edge_fraction: float = 0.0
    depth_edge_gap: float = 1.0
    depth_edge_radius: int = 4
    depth_edge_max_shift: float = 0.75
    visual_target: VisualTargetConfig = dataclasses.field(default_factory=VisualTargetConfig)

    def __post_init__(self):
        check_depth_edge_settings(
            self.depth_edge_fraction,
            self.depth_edge_gap,
            self.depth_edge_radius,
            self.depth_edge_max_shift,
            "EpisodeConfig",
        )

    @property
    def depth_edges(self) -> EdgeSpec | None:
        """The depth-edge requirement, or None when `depth_edge_fraction` is 0."""
        if self.depth_edge_fraction <= 0:
            return None
        return EdgeSpec(
            self.depth_edge_fraction, self.depth_edge_gap, self.depth_edge_radius, self.depth_edge_max_shift
        )


@dataclasses.dataclass
class ObjectNavEpisode:
    """An ObjectNav episode: start pose, target category, its instances and their view points."""

    scene_seed: int
    start: tuple[float, float, float]  # (x, z, yaw)
    category: Category
    instance_ids: list[int]
    view_points: np.ndarray  # (K, 2) floor points
    geodesic_distance: float
    # (len(instance_ids), 3) world centres of the instances, for a simulator without our scene (Habitat:
    # the episode's goal objects); None = read them from the procedural scene.
    object_centers: np.ndarray | None = None

    def to_meta(self) -> dict:
        return {
            "scene_seed": self.scene_seed,
            "start": [round(v, 4) for v in self.start],
            "target_category": CATEGORY_NAMES[self.category],
            "target_category_id": int(self.category),
            "instance_ids": self.instance_ids,
            "view_points": np.round(self.view_points, 3).tolist(),
            "geodesic_distance": round(self.geodesic_distance, 4),
            **(
                {}
                if self.object_centers is None
                else {"object_centers": np.round(self.object_centers, 4).tolist()}
            ),
        }


def episode_from_meta(meta: dict) -> ObjectNavEpisode:
    """Rebuilds the ObjectNavEpisode stored in a trajectory's meta (for closed-loop evaluation).

    Raises:
      ValueError: if a required key is missing (named).
    """
    for key in (
        "scene_seed",
        "start",
        "target_category_id",
        "instance_ids",
        "view_points",
        "geodesic_distance",
    ):
        if key not in meta:
            raise ValueError(f"trajectory meta has no {key!r}; not an embodied ObjectNav episode")
    return ObjectNavEpisode(
        scene_seed=int(meta["scene_seed"]),
        start=tuple(float(v) for v in meta["start"]),
        category=Category(int(meta["target_category_id"])),
        instance_ids=[int(i) for i in meta["instance_ids"]],
        view_points=np.asarray(meta["view_points"], float).reshape(-1, 2),
        geodesic_distance=float(meta["geodesic_distance"]),
        object_centers=(
            np.asarray(meta["object_centers"], float).reshape(-1, 3) if "object_centers" in meta else None
        ),
    )


def view_points(sim: ProceduralSimulator, instance: int, radius: float) -> np.ndarray:
    """Free cells within `radius` of the instance footprint with line of sight to its centre. (K, 2)."""
    grid, scene = sim.grid, sim.scene
    rows, cols = np.nonzero(grid.free)
    xs = grid.origin[0] + (cols + 0.5) * grid.cell_size
    zs = grid.origin[1] + (rows + 0.5) * grid.cell_size
    near = footprint_distance(xs, zs, scene, instance) <= radius
    centre = scene.center[instance, [0, 2]]
    pts = [np.array([x, z]) for x, z in zip(xs[near], zs[near])]
    return np.array([p for p in pts if grid.line_of_sight(p, centre, ignore=(instance,))]).reshape(-1, 2)


def sample_objectnav(
    sim: ProceduralSimulator, scene: Scene, rng: np.random.Generator, cfg: EpisodeConfig
) -> ObjectNavEpisode:
    """Samples a reachable ObjectNav episode in `scene` (loaded into `sim`).

    Raises:
      EpisodeSamplingError: when the scene offers no reachable goal far enough from any start.
    """
    sim.load_scene(scene)
    cats = sorted({int(scene.category[i]) for i in scene.object_ids()})
    rng.shuffle(cats)
    for cat in cats:
        ids = scene.object_ids(Category(cat))
        vps = np.concatenate([view_points(sim, i, cfg.view_radius) for i in ids])
        if len(vps) == 0:
            continue
        for _ in range(10):
            start = _random_free_point(sim, rng)
            dist = sim.grid.distances_from(start)
            d = np.array([dist[sim.grid.to_cell(p)] for p in vps])
            g = float(np.min(d))
            if math.isfinite(g) and g >= cfg.min_geodesic:
                return ObjectNavEpisode(
                    scene.seed,
                    (*map(float, start), float(rng.uniform(-math.pi, math.pi))),
                    Category(cat),
                    ids,
                    vps,
                    g,
                )
    raise EpisodeSamplingError(
        f"scene {scene.seed}: no ObjectNav episode with geodesic >= {cfg.min_geodesic} m"
    )


def objectnav_trajectory(
    sim: ProceduralSimulator,
    ep: ObjectNavEpisode,
    cfg: EpisodeConfig,
    episode_id: str,
    source: str = "embodied_sim",
) -> Trajectory:
    """Runs Algorithm 1 along the A* path to the nearest view point; turns to face the object; stops."""
    x, z, yaw = ep.start
    sim.reset(sim.scene, sim.base_pose(x, z, yaw))
    dist = sim.grid.distances_from((x, z))
    d = np.array([dist[sim.grid.to_cell(p)] for p in ep.view_points])
    goal = ep.view_points[int(np.argmin(d))]
    path = sim.shortest_path((x, z), goal)
    # Face the instance nearest the chosen view point.
    inst = min(ep.instance_ids, key=lambda i: float(footprint_distance(goal[0], goal[1], sim.scene, i)))
    instruction = f"Find the {CATEGORY_NAMES[ep.category]}."
    meta = {**ep.to_meta(), "task": "objectnav", "goal_view_point": np.round(goal, 3).tolist()}
    return visual_target_trajectory(
        sim,
        instruction,
        waypoints_along(path, cfg.step_length),
        source=source,
        episode_id=episode_id,
        meta=meta,
        look_at=sim.scene.center[inst],
        config=cfg.visual_target,
        depth_edges=cfg.depth_edges,
        # The episode's own stream (its signature has no rng): fixed by the scene and the episode id.
        rng=np.random.default_rng(zlib.crc32(f"{ep.scene_seed}/{episode_id}".encode())),
    )


def waypoint_trajectory(
    sim: ProceduralSimulator,
    scene: Scene,
    rng: np.random.Generator,
    cfg: EpisodeConfig,
    episode_id: str,
    source: str = "embodied_sim",
) -> Trajectory:
    """'Go to the X, then the Y': two objects of categories unique in the scene, visited in order.

    Raises:
      EpisodeSamplingError: when the scene has fewer than two uniquely named reachable objects.
    """
    sim.load_scene(scene)
    counts = np.bincount(scene.category, minlength=len(Category))
    unique = [i for i in scene.object_ids() if counts[scene.category[i]] == 1]
    start = _random_free_point(sim, rng)
    dist = sim.grid.distances_from(start)
    goals = {}
    for i in unique:
        vps = view_points(sim, i, cfg.view_radius)
        d = np.array([dist[sim.grid.to_cell(p)] for p in vps]) if len(vps) else np.array([np.inf])
        if np.isfinite(d.min()):
            goals[i] = vps[int(np.argmin(d))]
    if len(goals) < 2:
        raise EpisodeSamplingError(f"scene {scene.seed}: fewer than two uniquely named reachable objects")
    a, b = (int(v) for v in rng.choice(sorted(goals), size=2, replace=False))
    pieces = [sim.shortest_path(start, goals[a]), sim.shortest_path(goals[a], goals[b])]
    wps = np.concatenate(
        [waypoints_along(pieces[0], cfg.step_length), waypoints_along(pieces[1], cfg.step_length)[1:]]
    )
    yaw = float(rng.uniform(-math.pi, math.pi))
    sim.reset(scene, sim.base_pose(start[0], start[1], yaw))
    names = [CATEGORY_NAMES[Category(int(scene.category[i]))] for i in (a, b)]
    meta = {
        "task": "waypoints",
        "scene_seed": scene.seed,
        "start": [float(start[0]), float(start[1]), yaw],
        "target_category": names[-1],
        "targets": names,
        "instance_ids": [a, b],
        "goal_view_points": [np.round(goals[a], 3).tolist(), np.round(goals[b], 3).tolist()],
    }
    return visual_target_trajectory(
        sim,
        f"Go to the {names[0]}, then the {names[1]}.",
        wps,
        source=source,
        episode_id=episode_id,
        meta=meta,
        look_at=scene.center[b],
        config=cfg.visual_target,
        depth_edges=cfg.depth_edges,
        rng=rng,
    )


RELATIONS = ("left of", "right of", "in front of")


def affordance_trajectory(
    sim: ProceduralSimulator,
    scene: Scene,
    rng: np.random.Generator,
    cfg: EpisodeConfig,
    episode_id: str,
    source: str = "embodied_affordance",
    tries: int = 20,
) -> Trajectory:
    """One-step spatial-affordance sample: 'Point at the X.' or 'Point to free floor space <rel> the X.'

    The view is rendered from a free cell 1.5–4 m from an object, facing it. The ground-truth mask is the
    category's pixels (point-at) or the free floor pixels (unoccupied, within `affordance_region` of the
    object's footprint) on the named side in the camera frame; the action is moveto(the mask pixel nearest
    the mask's centroid). With `cfg.depth_edge_fraction` > 0 that share of samples instead takes the mask
    pixel nearest the centroid whose neighbourhood spans `depth_edge_gap` metres (step meta "depth_edge"),
    trying other views until one has such a pixel.

    Raises:
      EpisodeSamplingError: when no view yields a large enough mask.
    """
    sim.load_scene(scene)
    cam = sim.camera
    objs = scene.object_ids()
    if not objs:
        raise EpisodeSamplingError(f"scene {scene.seed} has no objects")
    min_px = cfg.affordance_min_pixels * cam.width * cam.height
    edges = cfg.depth_edges
    want_edge = edges is not None and EdgeQuota(edges.fraction, rng).want()  # one chance: Bernoulli(f)
    for _ in range(tries):
        inst = int(rng.choice(objs))
        centre = scene.center[inst, [0, 2]]
        p = _random_free_point(sim, rng)
        r = float(np.linalg.norm(p - centre))
        if not 1.5 <= r <= 4.0:
            continue
        yaw = math.atan2(centre[0] - p[0], centre[1] - p[1]) + float(rng.uniform(-0.3, 0.3))
        obs = sim.reset(scene, sim.base_pose(p[0], p[1], yaw))
        cat = Category(int(scene.category[inst]))
        name = CATEGORY_NAMES[cat]
        kind = int(rng.integers(1 + len(RELATIONS)))
        if kind == 0:
            mask = obs.category == cat
            instruction = f"Point at the {name}."
        else:
            visible = np.unique(obs.instance[obs.category == cat])
            if list(visible) != [inst] or not np.any(obs.instance == inst):
                continue  # the reference must be the only visible object of its category
            rel = RELATIONS[kind - 1]
            mask = _free_floor_mask(sim, obs, inst, rel, cfg.affordance_region)
            instruction = f"Point to free floor space {rel} the {name}."
        if mask.sum() < min_px:
            continue
        rows, cols = np.nonzero(mask)
        k = int(np.argmin((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2))
        point = (float(cols[k]), float(rows[k]))
        if want_edge:
            centroid = (cols.mean() + 0.5, rows.mean() + 0.5)
            point = edge_target(obs.depth, mask, centroid, gap=edges.gap, radius=edges.radius)
            if point is None:
                continue  # no mask pixel at a depth edge in this view
        step_meta = {"pose": obs.pose.to_dict(), "relation": "at" if kind == 0 else RELATIONS[kind - 1]}
        step = Step(
            image=obs.rgb,
            action=Action(ActionType.MOVETO, point=point),
            depth=obs.depth,
            target_mask=mask,
            meta={**step_meta, "depth_edge": True} if want_edge else step_meta,
        )
        meta = {"task": "affordance", "scene_seed": scene.seed, "target_category": name, "instance_id": inst}
        return Trajectory(
            instruction=instruction,
            domain=Domain.EMBODIED,
            steps=[step],
            source=source,
            episode_id=episode_id,
            meta=meta,
        )
    edge = f" with a pixel at a {edges.gap} m depth edge" if want_edge else ""
    raise EpisodeSamplingError(
        f"scene {scene.seed}: no affordance view with a mask of >= {min_px:.0f} pixels{edge}"
    )


def _free_floor_mask(sim: ProceduralSimulator, obs, inst: int, relation: str, region: float) -> np.ndarray:
    """Floor pixels whose floor point is unoccupied, near the object, and on `relation` side of it."""
    cam, scene, grid = sim.camera, sim.scene, sim.grid
    h, w = obs.depth.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    world = camera_to_world(backproject(np.stack([jj, ii], -1), obs.depth, cam), obs.pose, cam)  # (H, W, 3)
    px, pz = world[..., 0], world[..., 2]
    dist = footprint_distance(px, pz, scene, inst)
    occupied = np.minimum.reduce([footprint_distance(px, pz, scene, i) for i in grid.obstacle_ids]) <= 0.05
    base = (obs.category == Category.FLOOR) & ~occupied & (dist > 0.05) & (dist <= region)
    corners = scene.footprint_corners(inst)
    cc = world_to_camera(np.stack([corners[:, 0], np.zeros(4), corners[:, 1]], -1), obs.pose, cam)  # (4, 3)
    pc = world_to_camera(world, obs.pose, cam)  # (H, W, 3)
    # Compare lateral offsets at equal depth: the object's u'/w' extent against each point's u'/w'.
    ratio, cr = pc[..., 0] / np.maximum(pc[..., 2], 1e-6), cc[:, 0] / np.maximum(cc[:, 2], 1e-6)
    if relation == "left of":
        side = ratio < cr.min()
    elif relation == "right of":
        side = ratio > cr.max()
    elif relation == "in front of":
        side = (pc[..., 2] < cc[:, 2].min()) & (ratio >= cr.min()) & (ratio <= cr.max())
    else:
        raise ValueError(f"unknown relation {relation!r}; expected one of {RELATIONS}")
    return base & side


def _random_free_point(sim: ProceduralSimulator, rng: np.random.Generator) -> np.ndarray:
    free = np.argwhere(sim.grid.free)
    if len(free) == 0:
        raise EpisodeSamplingError(f"scene {sim.scene.seed} has no navigable cell")
    return sim.grid.to_point(tuple(free[int(rng.integers(len(free)))]))
