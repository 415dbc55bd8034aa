"""Embodied navigation simulator: procedural scenes, a JAX RGB-D renderer, a navigability grid with A*,
and the `Simulator` protocol (`ProceduralSimulator`; `habitat.HabitatSimulator` for habitat_sim)."""

from navimaster_jax.envs.embodied.camera import CameraConfig, Pose
from navimaster_jax.envs.embodied.navgrid import NavGrid, UnreachableError
from navimaster_jax.envs.embodied.render import Frame, make_renderer, render_frame
from navimaster_jax.envs.embodied.scene import (
    CATEGORY_NAMES,
    OBJECT_CATEGORIES,
    Category,
    Scene,
    SceneConfig,
    generate_scene,
    scene_from_boxes,
)
from navimaster_jax.envs.embodied.simulator import Observation, ProceduralSimulator, SimConfig, Simulator

__all__ = [
    "CATEGORY_NAMES",
    "OBJECT_CATEGORIES",
    "CameraConfig",
    "Category",
    "Frame",
    "NavGrid",
    "Observation",
    "Pose",
    "ProceduralSimulator",
    "Scene",
    "SceneConfig",
    "SimConfig",
    "Simulator",
    "UnreachableError",
    "generate_scene",
    "make_renderer",
    "render_frame",
    "scene_from_boxes",
]
