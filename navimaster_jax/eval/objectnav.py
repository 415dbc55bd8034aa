"""Closed-loop ObjectNav on held-out procedural scenes: success under two rules, and SPL.

Episodes (`heldout_objectnav_episodes`): scene seeds from `heldout.eval_seed` (≥ 2³¹, never a training
scene), a start pose and a target category drawn by `sample_objectnav`, kept only when Algorithm 1 (the
expert used to build training data) can solve them; its action list is the oracle's plan.

Loop (`run_objectnav`): at each step the agent sees the navigation prompt (prompts.NAVIGATION_PROMPT)
with "Find the <category>." and its own (thought, action) history, and answers moveto / turn_left /
turn_right / turn_around / look_down / stop, executed by `ProceduralSimulator`. An unparsable answer, a
GUI action, or a moveto the simulator refuses (off-image, no depth) is a wasted step (counted). The
episode ends at stop or after `max_steps` actions (VLMnav's benchmark runs 40).

Metrics, with d_T the geodesic distance from the final position to the nearest view point of any
instance of the category, ℓ the start-to-goal geodesic and p the path length travelled:
  * VLMnav: success iff d_T < 0.3 m when the episode ends (stop OR step budget exhausted);
  * Habitat: success iff the agent called stop and d_T < 0.1 m;
  * SPL = S · ℓ / max(ℓ, p) for each rule; means over episodes (percent).
p is the simulator's walked path length (each moveto walks its A* path), which equals Habitat's sum of
per-step displacements at its 0.25 m granularity; VLMnav's sum of straight segments between decision
points would undercount a moveto that walks around an obstacle.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm import tqdm

from navimaster_jax.actions import EMBODIED_ACTIONS, Action, ActionType, Domain
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data.samples import Sample
from navimaster_jax.envs.embodied.scene import CATEGORY_NAMES, Scene, generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator, SimConfig
from navimaster_jax.eval.agents import Agent, Query
from navimaster_jax.eval.heldout import draw_heldout
from navimaster_jax.eval.predictions import parse_prediction

__all__ = [
    "HABITAT_SUCCESS_M",
    "VLMNAV_SUCCESS_M",
    "NavEpisode",
    "distance_to_goal",
    "episode_outcome",
    "heldout_objectnav_episodes",
    "run_objectnav",
    "spl",
]

VLMNAV_SUCCESS_M = 0.3
HABITAT_SUCCESS_M = 0.1


@dataclasses.dataclass
class NavEpisode:
    """A held-out ObjectNav episode and the oracle's plan."""

    index: int
    episode: emb.ObjectNavEpisode
    plan: list[Action]  # Algorithm 1's actions from the start pose, ending with stop
    scene: Scene | None = None  # a given scene (tests, hand-made layouts); None: generate from the seed

    @property
    def instruction(self) -> str:
        return f"Find the {CATEGORY_NAMES[self.episode.category]}."


def spl(success: bool, shortest: float, path: float) -> float:
    """S · ℓ / max(ℓ, p) (Anderson et al. 2018); 0 on failure. ℓ must be > 0."""
    if shortest <= 0:
        raise ValueError(f"SPL needs a positive shortest-path length, got {shortest}")
    return float(success) * shortest / max(shortest, path)


def episode_outcome(
    d_final: float,
    stopped: bool,
    shortest: float,
    path: float,
    *,
    vlmnav_m: float = VLMNAV_SUCCESS_M,
    habitat_m: float = HABITAT_SUCCESS_M,
) -> dict[str, float]:
    """Both success rules and their SPL for one finished episode (see the module docstring)."""
    s_v = d_final < vlmnav_m
    s_h = stopped and d_final < habitat_m
    return {
        "success_vlmnav": float(s_v),
        "spl_vlmnav": spl(s_v, shortest, path),
        "success_habitat": float(s_h),
        "spl_habitat": spl(s_h, shortest, path),
    }


def distance_to_goal(sim: ProceduralSimulator, view_points: np.ndarray, point=None) -> float:
    """Geodesic distance (m) from `point` (default: the agent) to the nearest view point; inf if none."""
    if point is None:
        point = (sim.pose.x, sim.pose.z)
    dist = sim.grid.distances_from(point)
    return float(min(dist[sim.grid.to_cell(p)] for p in view_points))


def heldout_objectnav_episodes(n: int, embodied: Any, seed: int = 0) -> tuple[SimConfig, list[NavEpisode]]:
    """`n` episodes on held-out scenes (one scene per episode; a scene that yields no solvable episode is
    replaced by the next attempt's seed).

    Args:
      n: number of episodes.
      embodied: the `embodied` config block (data/collect_config.EmbodiedConfig, or a mapping of it).
      seed: the evaluation seed.

    Returns:
      (the SimConfig to run them with, the episodes).

    Raises:
      RuntimeError: when an episode finds no valid scene in max_attempts tries.
    """

    def draw(sim, scene, ep_cfg, k, s):
        ep = emb.sample_objectnav(sim, scene, np.random.default_rng([s, 0x0B]), ep_cfg)
        traj = emb.objectnav_trajectory(sim, ep, ep_cfg, f"eval-{k}", source="objectnav_eval")
        return NavEpisode(k, ep, [st.action for st in traj.steps])

    return draw_heldout(n, embodied, seed, "ObjectNav episode", draw)


def _think(text: str) -> str:
    if "<think>" in text and "</think>" in text:
        return text.split("<think>", 1)[1].split("</think>", 1)[0].strip()
    return ""


def run_objectnav(
    agent: Agent,
    sim_cfg: SimConfig,
    episodes: Sequence[NavEpisode],
    *,
    max_steps: int = 40,
    batch_size: int = 8,
    progress: bool = False,
    keep_frames: int = 0,
) -> tuple[dict, list[dict]]:
    """Runs the episodes closed loop (lockstep batches of `batch_size` episodes, one agent call per step).

    Args:
      agent: the agent; `sample.action` of its queries is the oracle plan's next action.
      sim_cfg: the simulator config the episodes were drawn with.
      episodes: held-out episodes.
      max_steps: decisions per episode.
      batch_size: episodes advanced together.
      progress: show a progress bar.
      keep_frames: episodes whose first observation is kept in the log (case study).

    Returns:
      (metrics: n, SR/SPL for both rules (%), mean d_T, mean steps, stop rate, unparsed, invalid;
       per-episode logs).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    logs: list[dict] = []
    bar = tqdm(total=len(episodes), desc=f"objectnav ({agent.name})", disable=not progress, leave=False)
    for j in range(0, len(episodes), batch_size):
        part = episodes[j : j + batch_size]
        sims = [ProceduralSimulator(sim_cfg) for _ in part]
        for s, e in zip(sims, part):
            x, z, yaw = e.episode.start
            scene = e.scene if e.scene is not None else generate_scene(e.episode.scene_seed, sim_cfg.scene)
            s.reset(scene, s.base_pose(x, z, yaw))
        hist: list[list] = [[] for _ in part]
        logs_part = [
            {
                "index": e.index,
                "instruction": e.instruction,
                "scene_seed": e.episode.scene_seed,
                "actions": [],
                "stopped": False,
                "steps": 0,
                "unparsed": 0,
                "invalid": 0,
            }
            for e in part
        ]
        for k in range(min(max(keep_frames - len(logs), 0), len(part))):
            logs_part[k]["first_frame"] = sims[k].observe().rgb
        active = list(range(len(part)))
        while active:
            queries = []
            for i in active:
                obs, t = sims[i].observe(), logs_part[i]["steps"]
                plan = part[i].plan
                oracle = plan[t] if t < len(plan) else Action(ActionType.STOP)
                sample = Sample(
                    part[i].instruction,
                    list(hist[i]),
                    obs.rgb,
                    oracle,
                    Domain.EMBODIED,
                    "navigation",
                    "objectnav_eval",
                    f"eval-{part[i].index}",
                    t,
                    depth=obs.depth,
                )
                queries.append(Query(f"objectnav/{part[i].index}/{t}", sample, {"pose": obs.pose}))
            still = []
            for i, resp in zip(active, agent.act(queries)):
                log = logs_part[i]
                _, act = parse_prediction(resp)
                log["actions"].append(resp.text)
                log["steps"] += 1
                if act is None:
                    log["unparsed"] += 1
                elif act.type not in EMBODIED_ACTIONS:
                    log["invalid"] += 1
                else:
                    try:
                        sims[i].step(act)
                        hist[i].append((_think(resp.text), act))
                    except ValueError:  # moveto off-image / onto no depth / unreachable
                        log["invalid"] += 1
                    log["stopped"] = act.type is ActionType.STOP and sims[i].done
                if not log["stopped"] and log["steps"] < max_steps:
                    still.append(i)
            active = still
        for s, e, log in zip(sims, part, logs_part):
            d = distance_to_goal(s, e.episode.view_points)
            log.update(
                d_final=d,
                path_length=s.distance_traveled,
                shortest=e.episode.geodesic_distance,
                expert_steps=len(e.plan),
            )
            log.update(episode_outcome(d, log["stopped"], e.episode.geodesic_distance, s.distance_traveled))
        logs += logs_part
        bar.update(len(part))
    bar.close()
    n = len(logs)

    def mean(key: str, scale: float = 1.0) -> float | None:
        vals = [g[key] for g in logs if math.isfinite(g[key])]
        return scale * float(np.mean(vals)) if vals else None

    metrics = {"n": n, "max_steps": max_steps}
    if n:
        metrics.update(
            SR=mean("success_vlmnav", 100),
            SPL=mean("spl_vlmnav", 100),
            SR_habitat=mean("success_habitat", 100),
            SPL_habitat=mean("spl_habitat", 100),
            mean_d_final=mean("d_final"),
            mean_steps=mean("steps"),
            stop_rate=100.0 * float(np.mean([g["stopped"] for g in logs])),
            unparsed=sum(g["unparsed"] for g in logs),
            invalid=sum(g["invalid"] for g in logs),
            unreachable_end=sum(not math.isfinite(g["d_final"]) for g in logs),
        )
    return metrics, logs
