"""GUI collection sources for `data/collect.py`: the GUI simulator and dataset directories on disk.

Registered in `collect.SOURCES` (the table of `data/sources.py`) by collect.py, which imports this module.
Each reads its block of the collection config (data/collect_config.py; a plain mapping is validated first,
missing keys taking the schema's defaults):
  * ``gui_sim``: expert trajectories of the synthetic phone simulator (`envs/gui`); episode i is expert
    trajectory 0 of a seed derived from (seed, i), so episode i never depends on episodes < i. Reads
    `config.gui` (scale, resolutions, kinds).
  * ``gui_odyssey``: episodes of a GUI-Odyssey root (`config.gui_odyssey.root`, optional `.split`).
  * ``android_control``: episodes of an AndroidControl JSON export (`config.android_control.path`,
    `.mode` = high | low).
Dataset sources are re-keyed as `sources.episode_id(name, i)` in the loader's order (the loaders stream in a
deterministic order); the original id is kept in `meta["source_episode_id"]`, so a resumed run skips what is
already there. Missing screenshots follow `on_missing` (raise by default; `skip` counts them in the log).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import numpy as np

from navimaster_jax.data import collect_config
from navimaster_jax.data.sources import episode_id
from navimaster_jax.data.trajectory import Trajectory

_log = logging.getLogger(__name__)


def gui_sim_source(config: Any, seed: int, start_index: int) -> Iterator[Trajectory]:
    """Episodes start_index, start_index + 1, … of the GUI simulator (see the module docstring)."""
    from navimaster_jax.envs.gui import generate_expert_trajectories

    c = collect_config.validate(config).gui
    index = start_index
    while True:
        episode_seed = int(np.random.SeedSequence([seed, 0x6755, index]).generate_state(1)[0] & 0x7FFFFFFF)
        traj = next(
            generate_expert_trajectories(
                1, episode_seed, resolutions=c.resolutions, scale=c.scale, kinds=c.kinds
            )
        )
        traj.episode_id = episode_id("gui_sim", index)
        traj.meta = {**traj.meta, "collect_source": "gui_sim", "episode_seed": episode_seed}
        yield traj
        index += 1


def _rekeyed(name: str, trajs: Iterator[Trajectory], start_index: int) -> Iterator[Trajectory]:
    for index, traj in enumerate(trajs):
        if index < start_index:
            continue
        traj.meta = {**traj.meta, "source_episode_id": traj.episode_id, "collect_source": name}
        traj.source, traj.episode_id = name, episode_id(name, index)
        yield traj


def gui_odyssey_source(config: Any, seed: int, start_index: int) -> Iterator[Trajectory]:
    """GUI-Odyssey episodes from `config.gui_odyssey` (root, split, on_missing, appselect)."""
    del seed  # the order is the dataset's
    from navimaster_jax.data.loaders import load_gui_odyssey

    c = collect_config.validate(config).gui_odyssey
    if c.root is None:
        raise ValueError("config.gui_odyssey.root is required for the gui_odyssey source")
    trajs = load_gui_odyssey(c.root, c.split, on_missing=c.on_missing, appselect=c.appselect)
    yield from _rekeyed("gui_odyssey", trajs, start_index)


def android_control_source(config: Any, seed: int, start_index: int) -> Iterator[Trajectory]:
    """AndroidControl episodes from `config.android_control` (path, mode, on_missing)."""
    del seed
    from navimaster_jax.data.loaders import load_android_control

    c = collect_config.validate(config).android_control
    if c.path is None:
        raise ValueError("config.android_control.path is required for the android_control source")
    trajs = load_android_control(c.path, c.mode, on_missing=c.on_missing)
    yield from _rekeyed("android_control", trajs, start_index)


def make_thought_generator(config: Any):
    """The ThoughtGenerator named by `config.thoughts.generator` (template | openai), or None (no thoughts).

    `openai` reads `config.thoughts.openai` (OpenAIChatConfig: base_url, model, api_key_env, cache_dir, …);
    GUI-simulator episodes get their final "after" screenshot by replay.
    """
    from navimaster_jax.data import thoughts as th

    c = collect_config.validate(config).thoughts
    if c.generator is None:
        return None
    if c.generator == "template":
        return th.TemplateThoughtGenerator(seed=c.seed)
    from navimaster_jax.data import thought_client  # imports the openai package only when asked for

    return thought_client.OpenAIChatThoughtGenerator(c.openai, final_frame_fn=th.gui_sim_final_frame)
