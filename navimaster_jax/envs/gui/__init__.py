"""Synthetic GUI app simulator: procedural phone screens, tasks, and an expert that records trajectories.

Public API:
  GuiSimulator(seed, resolution=(1080, 2400), scale=1.0, max_steps=30): reset(task) -> screenshot,
    step(action) -> StepOutput(screenshot, done, info), task_success(), screen (elements with boxes).
  Task, sample_task(rng, world, kinds=None), KINDS: what to do and when it is done.
  ExpertSolver, solve(sim, task), generate_expert_trajectories(n, seed, ...) -> Iterator[Trajectory],
    replay(traj) -> (sim, frames after each step; the last one is the final step's "after" image).
  Geometry, RESOLUTIONS: the pixel frame (dp layout, scale factor).
"""

from navimaster_jax.envs.gui.expert import Decision, ExpertSolver, generate_expert_trajectories, replay, solve
from navimaster_jax.envs.gui.layout import RESOLUTIONS, Element, Geometry, Route, Screen
from navimaster_jax.envs.gui.simulator import GuiSimulator, StepOutput
from navimaster_jax.envs.gui.tasks import KINDS, Task, sample_task
from navimaster_jax.envs.gui.world import WorldState, make_world

__all__ = [
    "KINDS",
    "RESOLUTIONS",
    "Decision",
    "Element",
    "ExpertSolver",
    "Geometry",
    "GuiSimulator",
    "Route",
    "Screen",
    "StepOutput",
    "Task",
    "WorldState",
    "generate_expert_trajectories",
    "make_world",
    "replay",
    "sample_task",
    "solve",
]
