"""Adapter that puts a habitat_sim scene behind our `Simulator` protocol (untested here: habitat_sim is
not installed in this project's environment; the import is guarded and only happens on construction).

Usage::

    import habitat_sim
    from navimaster_jax.envs.embodied.camera import CameraConfig
    from navimaster_jax.envs.embodied.habitat import HabitatSimulator

    cam = CameraConfig(width=1920, height=1080, hfov_deg=131, camera_height=1.5, base_pitch_deg=25.8)
    sim = HabitatSimulator("hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb", cam,
                           scene_dataset_config="hm3d_annotated_basis.scene_dataset_config.json")
    obs = sim.reset(None, sim.base_pose(x, z, yaw))   # x, z: habitat's world x and z
    obs = sim.step(Action(ActionType.MOVETO, point=(960, 900)))

Frames: habitat's world is y-up like ours and we use its x and z directly. Habitat's identity rotation
faces −z; our yaw faces (sin yaw, cos yaw) in (x, z), so the agent quaternion is a rotation about +y by
yaw + π. The depth sensor returns z-depth, matching our convention. Action semantics follow
`simulator.py`: moveto back-projects the pixel, snaps the floor point to the navmesh and walks the
`ShortestPath` to it; the semantic sensor's object ids become the instance map (category ids are left
−1 unless `category_of` maps an instance id to a `scene.Category`).

Online training (`data.online_envs.ObjectNavEnv(simulator=HabitatSimulator(...))`): `pose`, `done` and
`distance_traveled` (the walked path lengths since reset) are what the env reads beside the protocol, and
episodes carry their goal objects' centres (`ObjectNavEpisode.object_centers`);
`data.habitat_episodes.load_habitat_objectnav(<content>.json.gz)` reads HM3D ObjectNav episodes so::

    for h in load_habitat_objectnav("objectnav_hm3d_v2/val/content/TEEsavR23oF.json.gz"):
        env = ObjectNavEnv(simulator=HabitatSimulator(h.scene_id, cam), max_steps=40)
        obs = env.reset(h.episode, h.episode.scene_seed)

`copy.copy` of the adapter shares the habitat simulator but keeps its own pose: every observation
re-applies the pose of the copy it comes from, so Algorithm 1's scratch probe leaves this adapter's agent
where it was.
"""

from __future__ import annotations

import math
from collections.abc import Callable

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
from navimaster_jax.envs.embodied.navgrid import path_length
from navimaster_jax.envs.embodied.simulator import Observation


class HabitatSimulator:
    """`Simulator` over habitat_sim (import-guarded; see the module docstring)."""

    def __init__(
        self,
        scene_path: str,
        camera: CameraConfig,
        *,
        scene_dataset_config: str | None = None,
        category_of: Callable[[int], int] | None = None,
    ):
        try:
            import habitat_sim
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("HabitatSimulator needs habitat_sim (conda install habitat-sim)") from e
        self._hs = habitat_sim
        self.camera = camera
        self._category_of = category_of
        sim_cfg = habitat_sim.SimulatorConfiguration()
        sim_cfg.scene_id = scene_path
        if scene_dataset_config:
            sim_cfg.scene_dataset_config_file = scene_dataset_config
        sensors = []
        for uuid, kind in (
            ("rgb", habitat_sim.SensorType.COLOR),
            ("depth", habitat_sim.SensorType.DEPTH),
            ("semantic", habitat_sim.SensorType.SEMANTIC),
        ):
            spec = habitat_sim.CameraSensorSpec()
            spec.uuid, spec.sensor_type = uuid, kind
            spec.resolution = [camera.height, camera.width]
            spec.hfov = camera.hfov_deg
            spec.position = [0.0, camera.camera_height, 0.0]
            sensors.append(spec)
        agent_cfg = habitat_sim.agent.AgentConfiguration(sensor_specifications=sensors)
        self._sim = habitat_sim.Simulator(habitat_sim.Configuration(sim_cfg, [agent_cfg]))
        self._pose: Pose | None = None
        self.done = False
        self.distance_traveled = 0.0

    @property
    def pose(self) -> Pose:
        if self._pose is None:
            raise RuntimeError("simulator used before reset(scene, pose)")
        return self._pose

    def base_pose(self, x: float, z: float, yaw: float) -> Pose:
        return Pose(float(x), float(z), float(yaw), math.radians(self.camera.base_pitch_deg))

    def reset(self, scene, pose: Pose) -> Observation:
        """`scene` is ignored (one habitat scene per adapter); raises ValueError off the navmesh."""
        if not self._sim.pathfinder.is_navigable(self._vec(pose.x, pose.z)):
            raise ValueError(f"reset: start pose ({pose.x:.3f}, {pose.z:.3f}) is not on the navmesh")
        self.done, self.distance_traveled = False, 0.0
        return self._apply(pose)

    def observe(self) -> Observation:
        return self._apply(self._pose)

    def step(self, action: Action) -> Observation:
        p = self._pose
        if action.type == ActionType.TURN_LEFT:
            return self._apply(p._replace(yaw=wrap_angle(p.yaw - math.pi / 2)))
        if action.type == ActionType.TURN_RIGHT:
            return self._apply(p._replace(yaw=wrap_angle(p.yaw + math.pi / 2)))
        if action.type == ActionType.TURN_AROUND:
            return self._apply(p._replace(yaw=wrap_angle(p.yaw + math.pi)))
        if action.type == ActionType.LOOK_DOWN:
            step, top = math.radians(self.camera.pitch_step_deg), math.radians(self.camera.max_pitch_deg)
            return self._apply(p._replace(pitch=min(p.pitch + step, top)))
        if action.type == ActionType.STOP:
            self.done = True
            return self.observe()
        if action.type != ActionType.MOVETO:
            raise ValueError(f"step: {action.type.name} is not an embodied action")
        if action.point is None or not in_image(np.asarray(action.point, float), self.camera):
            raise ValueError(f"moveto: point {action.point} is missing or outside the image")
        obs = self.observe()
        d = float(obs.depth[int(action.point[1]), int(action.point[0])])
        world = camera_to_world(backproject(np.asarray(action.point, float), d, self.camera), p, self.camera)
        target = self._sim.pathfinder.snap_point(self._vec(world[0], world[2]))
        path = self.shortest_path((p.x, p.z), (target[0], target[2]))
        self.distance_traveled += path_length(path)
        end = path[-1]
        dx, dz = end[0] - p.x, end[1] - p.z
        yaw = math.atan2(dx, dz) if math.hypot(dx, dz) > 1e-6 else p.yaw
        return self._apply(
            Pose(float(end[0]), float(end[1]), wrap_angle(yaw), math.radians(self.camera.base_pitch_deg))
        )

    def geodesic_distance(self, a, b) -> float:
        sp = self._path(a, b)
        return float(sp.geodesic_distance) if sp.points else math.inf

    def shortest_path(self, a, b) -> np.ndarray:
        sp = self._path(a, b)
        if not sp.points:
            raise ValueError(f"shortest_path: no navmesh path from {tuple(a)} to {tuple(b)}")
        return np.array([[q[0], q[2]] for q in sp.points])

    def _path(self, a, b):
        sp = self._hs.ShortestPath()
        sp.requested_start, sp.requested_end = self._vec(a[0], a[1]), self._vec(b[0], b[1])
        self._sim.pathfinder.find_path(sp)
        return sp

    def _vec(self, x: float, z: float) -> np.ndarray:
        y = float(self._sim.get_agent(0).get_state().position[1]) if self._pose is not None else 0.0
        return np.array([x, y, z], np.float32)

    def _apply(self, pose: Pose) -> Observation:
        import quaternion  # numpy-quaternion ships with habitat_sim

        agent = self._sim.get_agent(0)
        state = agent.get_state()
        state.position = self._vec(pose.x, pose.z)
        state.rotation = quaternion.from_rotation_vector([0.0, pose.yaw + math.pi, 0.0])
        # Pitch the sensors down (rotation about the camera's x axis; negative = down in habitat).
        pitch_q = quaternion.from_rotation_vector([-pose.pitch, 0.0, 0.0])
        for s in state.sensor_states.values():
            s.rotation = state.rotation * pitch_q
        agent.set_state(state, infer_sensor_states=False)
        self._pose = pose
        o = self._sim.get_sensor_observations()
        inst = np.asarray(o["semantic"], np.int32)
        cat = (
            np.vectorize(self._category_of)(inst).astype(np.int32)
            if self._category_of
            else np.full_like(inst, -1)
        )
        return Observation(
            np.asarray(o["rgb"])[..., :3].astype(np.uint8),
            np.asarray(o["depth"], np.float32),
            inst,
            cat,
            pose,
        )
