"""The collection driver: fills a dataset directory from a table of trajectory SOURCES, resumably.

A source is `fn(config, seed, start_index) -> Iterator[Trajectory]` yielding episodes start_index,
start_index + 1, … in order, each with `episode_id = episode_id(name, index)` so a rerun knows where to
resume. Adding one is one line: `SOURCES["gui_sim"] = my_generator` (or the `register_source` decorator);
the table and `episode_id` live in `data/sources.py` and are re-exported here.
`config.sources` maps source name → how many episodes the dataset should hold; `collect` writes only the
missing ones (keys (source, episode_id) already on disk are never duplicated). The whole config is
validated first (data/collect_config.CollectConfig: unknown keys and bad values fail naming the dotted
field, before any episode is drawn), and every source receives the validated CollectConfig.

GUI sources ("gui_sim", "gui_odyssey", "android_control") live in `data/gui_sources.py`. When
`config.thoughts.generator` is set (template | openai), every trajectory gets its reasoning thoughts t_i
before it is written (paper eq. 4).

Embodied sources ("embodied_objectnav", "embodied_waypoints", "embodied_affordance") read
`config.embodied` (collect_config.EmbodiedConfig: camera, scene, nav, episode, visual_target,
episodes_per_scene, max_attempts; see configs/collect.py).
Episode i of a source draws everything from `np.random.default_rng([seed, crc32(name), i, attempt])`, and
its scene is `scene_seed = seed · 100003 + i // episodes_per_scene (+ 7919 · attempt)`, so runs are
reproducible and a failed attempt (unreachable goal, hidden waypoint) moves on to a fresh scene.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from tqdm import tqdm

from navimaster_jax.data import collect_config, gui_sources
from navimaster_jax.data import dataset as ds
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data.collect_config import embodied_settings
from navimaster_jax.data.sources import SOURCES, SourceFn, episode_id, register_source
from navimaster_jax.data.trajectory import Trajectory
from navimaster_jax.data.visual_target import TrajectoryCollectionError
from navimaster_jax.envs.embodied.navgrid import UnreachableError
from navimaster_jax.envs.embodied.scene import generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator

# SOURCES, SourceFn, episode_id and register_source are re-exported from data/sources.py, embodied_settings
# from data/collect_config.py.
__all__ = [
    "SOURCES",
    "CollectSummary",
    "SourceFn",
    "collect",
    "embodied_settings",
    "episode_id",
    "register_source",
]

_log = logging.getLogger(__name__)


_RECOVERABLE = (emb.EpisodeSamplingError, TrajectoryCollectionError, UnreachableError)


def _embodied_source(name: str, make: Callable) -> SourceFn:
    def gen(config: Any, seed: int, start_index: int) -> Iterator[Trajectory]:
        sim_cfg, ep_cfg, per_scene, attempts = embodied_settings(config)
        sim = ProceduralSimulator(sim_cfg)
        settings_meta = {
            "scene_config": dataclasses.asdict(sim_cfg.scene),
            "camera": dataclasses.asdict(sim_cfg.camera),
            "nav": {
                "cell_size": sim_cfg.cell_size,
                "agent_radius": sim_cfg.agent_radius,
                "agent_height": sim_cfg.agent_height,
            },
        }
        scenes: dict[int, Any] = {}
        index = start_index
        while True:
            for attempt in range(attempts):
                scene_seed = seed * 100003 + index // per_scene + 7919 * attempt
                if scene_seed not in scenes:
                    scenes.clear()  # keep one scene: episodes of a scene are consecutive
                    scenes[scene_seed] = generate_scene(scene_seed, sim_cfg.scene)
                rng = np.random.default_rng([seed, zlib.crc32(name.encode()), index, attempt])
                try:
                    traj = make(sim, scenes[scene_seed], rng, ep_cfg, episode_id(name, index))
                except _RECOVERABLE as err:
                    _log.info("%s episode %d attempt %d: %s", name, index, attempt, err)
                    continue
                # The scene and camera configs let an evaluator regenerate the scene from meta["scene_seed"].
                traj.meta = {**traj.meta, "collect_source": name, "attempt": attempt, **settings_meta}
                yield traj
                break
            else:
                raise RuntimeError(
                    f"{name}: episode {index} failed {attempts} attempts (config.embodied.max_attempts)"
                )
            index += 1

    return gen


def _objectnav(sim, scene, rng, cfg, eid):
    return emb.objectnav_trajectory(sim, emb.sample_objectnav(sim, scene, rng, cfg), cfg, eid)


SOURCES["embodied_objectnav"] = _embodied_source("embodied_objectnav", _objectnav)
SOURCES["embodied_waypoints"] = _embodied_source("embodied_waypoints", emb.waypoint_trajectory)
SOURCES["embodied_affordance"] = _embodied_source("embodied_affordance", emb.affordance_trajectory)
SOURCES["gui_sim"] = gui_sources.gui_sim_source
SOURCES["gui_grounding"] = gui_sources.gui_grounding_source
SOURCES["gui_odyssey"] = gui_sources.gui_odyssey_source
SOURCES["android_control"] = gui_sources.android_control_source


@dataclasses.dataclass
class CollectSummary:
    """What `collect` did, and the dataset's step counts per action type afterwards."""

    written: dict[str, int]  # source name -> trajectories written now
    present: dict[str, int]  # source name -> trajectories already there before
    by_action: dict[str, int]  # action name -> steps in the whole dataset
    trajectories: int  # in the whole dataset
    seconds: float
    by_domain: dict[str, dict[str, int]] = dataclasses.field(
        default_factory=dict
    )  # domain -> action -> steps

    def table(self) -> str:
        """A plain-text table of the step counts per action type, per domain and in all."""
        total = sum(self.by_action.values()) or 1
        domains = sorted(self.by_domain)
        lines = [f"{'action':<14}" + "".join(f"{d:>10}" for d in domains) + f"{'steps':>8}{'share':>8}"]
        for a, n in sorted(self.by_action.items(), key=lambda kv: -kv[1]):
            per = "".join(f"{self.by_domain[d].get(a, 0):>10}" for d in domains)
            lines.append(f"{a:<14}{per}{n:>8}{n / total:>8.1%}")
        per = "".join(f"{sum(self.by_domain[d].values()):>10}" for d in domains)
        lines.append(f"{'total':<14}{per}{sum(self.by_action.values()):>8}")
        return "\n".join(lines)


def _present_index(keys: set[tuple[str, str]], name: str) -> set[int]:
    out = set()
    prefix = name + "-"
    for _, eid in keys:
        if eid.startswith(prefix) and eid[len(prefix) :].isdigit():
            out.add(int(eid[len(prefix) :]))
    return out


def collect(config: Any, out_dir: str, *, progress: bool = True) -> CollectSummary:
    """Collects `config.sources` (name → episode count) into the dataset at `out_dir`, resuming.

    Args:
      config: a CollectConfig, or a ConfigDict / (partial) mapping validated into one (missing keys take the
        schema's defaults).
      out_dir: dataset directory (created if missing).
      progress: show a tqdm bar and print the action table at the end.

    Returns:
      A CollectSummary.

    Raises:
      schema.ConfigError (a ValueError): for an unknown key or source name, or a bad value, before any work.
    """
    cfg = collect_config.validate(config)
    sources, seed = cfg.sources, cfg.seed
    thinker = gui_sources.make_thought_generator(cfg)
    t0 = time.time()
    written, present = collections.Counter(), {}
    with ds.DatasetWriter(out_dir) as writer:
        have = {name: _present_index(writer.keys(), name) for name in sources}
        present = {name: len(have[name] & set(range(int(n)))) for name, n in sources.items()}
        todo = sum(int(n) - present[name] for name, n in sources.items())
        bar = tqdm(total=todo, disable=not progress, desc="collect", unit="traj")
        for name, n in sources.items():
            missing = sorted(set(range(int(n))) - have[name])
            if not missing:
                continue
            for traj in SOURCES[name](cfg, seed, missing[0]):
                idx = _index_of(traj.episode_id, name)
                if idx >= int(n):
                    break
                if (traj.source, traj.episode_id) in writer or idx in have[name]:
                    continue  # collected by an earlier run
                if thinker is not None:
                    traj = thinker.annotate([traj])[0]
                writer.append(traj)
                have[name].add(idx)
                written[name] += 1
                bar.update(1)
                if len(have[name] & set(range(int(n)))) >= int(n):
                    break
        bar.close()
    s = ds.summary(out_dir)
    by_action: collections.Counter[str] = collections.Counter()
    for counts in s.by_action.values():
        by_action.update(counts)
    by_domain = {str(d): dict(v) for d, v in s.by_action.items()}
    out = CollectSummary(dict(written), present, dict(by_action), s.trajectories, time.time() - t0, by_domain)
    if progress:
        print(
            f"collected {sum(written.values())} new trajectories in {out.seconds:.1f}s into {out_dir} ({s.trajectories} total)"
        )
        print(out.table())
    return out


def _index_of(eid: str, name: str) -> int:
    prefix = name + "-"
    if not (eid.startswith(prefix) and eid[len(prefix) :].isdigit()):
        raise ValueError(f"source {name!r} yielded episode_id {eid!r}; use collect.episode_id(name, index)")
    return int(eid[len(prefix) :])
