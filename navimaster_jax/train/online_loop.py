"""The online rollout step of the trainer (issue #16): tasks drawn from the simulators, run as online groups.

With `config.online.enabled`, each rollout step r of `train.loop` runs B = online.groups_per_rollout groups
instead of sampling the offline data schedule:

  b = 0 … B−1:  draw_group_task(config, r, b) → (domain, task, world seed)   (the first ⌊B·f + ½⌋ GUI)
  OnlineRolloutEngine.run_many(the B groups, each in its own EnvBatch, current params): every turn ONE
                sampler call answers the live episodes of all B groups (padded to B·G prompts)
  to_rollout_batch(all B groups, padded to a multiple of train.micro_batch_size turn rows)

and the loop trains on that RolloutBatch as on an offline one (finite check, π_old / π_ref, the update),
but with ONE optimizer step over all its rows (`config.updates_per_rollout` is 1 online): the number of
turns varies from step to step, so there are no fixed slices to split it into.

Seeds. Everything a group does is a pure function of (config.seed, r, b) and the params:
  * GUI group: rng = default_rng([seed, GUI_TAG, r, b]) draws the resolution, the phone's world seed
    (31 bits) and the task (`envs.gui.sample_task` on that world);
  * embodied group: its index e = r·(B − n_gui) + (b − n_gui) among the run's embodied groups; consecutive
    `embodied.episodes_per_scene` groups share a scene, attempt k of e uses the scene seed
    seed31(seed, EMB_TAG, e // episodes_per_scene, k) and rng = default_rng([seed, EMB_TAG, e, k]) for
    `sample_objectnav` (a scene without a valid episode moves to attempt k + 1, up to max_attempts);
  * sampler: the step's joint calls use group_sampler_seed(rollout_seed(state.rng, r), 0) (turn t then
    folds in t, `train.online.turn_seed`); a row's noise follows its place in the call (group-major).
So a run resumed from a checkpoint (which holds r = meta["rollout_step"] and state.rng) draws exactly the
groups the killed run would have: no task-schedule state is checkpointed. Every world and scene seed has
31 bits, below the evaluation range (eval/heldout.py: ≥ 2³¹), so training never meets a held-out world.

Filmstrips: every online.filmstrip_every_steps rollout steps, episode 0 of the step's first group of each
domain is written as a PNG strip (`filmstrip`) to workdir/filmstrips/rollout_<r>_<domain>.png.

Several processes (`mesh` given and jax.process_count() > 1): every process draws the same tasks and steps
every environment (the parsed answers come from the sampler's outputs, whole on every process), so the
groups, rewards, advantages and metrics are the whole step's; only the prompts are split: each sampler call
and the update's rows are `train.local_rows.LocalPrompts`, each process encoding its own rows' prompts.

Environments: one EnvBatch per (domain, phone resolution, group slot b), reused across steps. The embodied
envs and the episode sampler share one scene cache (`_SceneCache`), so a scene is generated once,
not once per copy.
"""

from __future__ import annotations

import collections
import os
import time
from typing import Any, NamedTuple

import jax
import numpy as np
from PIL import Image

from navimaster_jax.actions import Domain
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data.online_envs import ObjectNavEnv
from navimaster_jax.envs.batch import EnvBatch
from navimaster_jax.envs.embodied.scene import Scene, generate_scene
from navimaster_jax.envs.embodied.simulator import ProceduralSimulator
from navimaster_jax.envs.gui.tasks import sample_task
from navimaster_jax.envs.gui.world import make_world
from navimaster_jax.envs.protocol import GuiEnv
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.train.online import OnlineRollout, OnlineRolloutEngine, PolicyTurns, to_rollout_batch
from navimaster_jax.train.rollout import RolloutBatch, rollout_seed

__all__ = ["GroupTask", "OnlineRollouts", "draw_group_task", "filmstrip", "group_sampler_seed"]

GUI_TAG, EMB_TAG = 0x6F6E6775, 0x6F6E656D  # "ongu", "onem": online task streams, apart from collection's


class GroupTask(NamedTuple):
    """What one online group runs.

    Attributes:
      domain: Domain.GUI or Domain.EMBODIED.
      task: an envs.gui.Task or a data.embodied_episodes.ObjectNavEpisode.
      seed: the world seed (GUI: the phone's world; embodied: the scene seed, = task.scene_seed).
      resolution: the phone's (width, height) (GUI), None (embodied).
      attempt: the embodied scene attempt that gave a valid episode (0 for GUI).
    """

    domain: Domain
    task: Any
    seed: int
    resolution: tuple[int, int] | None = None
    attempt: int = 0


def _seed31(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] >> 1)


def group_sampler_seed(step_seed: int, group: int) -> int:
    """The sampler seed of group `group` of a rollout step whose seed is `step_seed` (31 bits)."""
    return _seed31(step_seed, group)


class _SceneCache:
    """seed → Scene for the last few scenes, shared by the episode sampler and every embodied env."""

    def __init__(self, config: Any, size: int = 4):
        self.config, self.size = config, size
        self._scenes: collections.OrderedDict[int, Scene] = collections.OrderedDict()
        self.generated = 0

    def __call__(self, seed: int) -> Scene:
        if seed not in self._scenes:
            self._scenes[seed] = generate_scene(seed, self.config)
            self.generated += 1
            while len(self._scenes) > self.size:
                self._scenes.popitem(last=False)
        self._scenes.move_to_end(seed)
        return self._scenes[seed]


def draw_group_task(
    config: TrainConfig,
    rollout_step: int,
    group: int,
    *,
    scenes: Any = None,
    sim: ProceduralSimulator | None = None,
) -> GroupTask:
    """The task of group `group` of rollout step `rollout_step`: a pure function of (config.seed, both).

    Args:
      config: the run config (seed, online.groups_per_rollout / gui_fraction / gui / embodied).
      rollout_step, group: r and b (module docstring).
      scenes: scene seed → Scene (a cache; default generate_scene with online.embodied.scene).
      sim: a ProceduralSimulator of online.embodied.sim_config() to sample episodes in (default: a new one).

    Returns:
      GroupTask.

    Raises:
      ValueError: group outside [0, groups_per_rollout).
      RuntimeError: no scene of max_attempts gave a valid ObjectNav episode (names the group).
    """
    oc = config.online
    b_n, n_gui = oc.groups_per_rollout, oc.gui_groups
    if not 0 <= group < b_n:
        raise ValueError(f"group must be in [0, online.groups_per_rollout={b_n}), got {group}")
    if group < n_gui:
        gc = oc.gui
        rng = np.random.default_rng([config.seed, GUI_TAG, rollout_step, group])
        res = gc.resolutions[int(rng.integers(len(gc.resolutions)))]
        world_seed = int(rng.integers(2**31 - 1))
        task = sample_task(rng, make_world(world_seed), gc.kinds, gc.p_start_in_app)
        return GroupTask(Domain.GUI, task, world_seed, res)
    ec = oc.embodied
    scenes = scenes or (lambda s: generate_scene(s, ec.scene))
    sim = sim or ProceduralSimulator(ec.sim_config())
    index = rollout_step * (b_n - n_gui) + (group - n_gui)  # among the run's embodied groups
    for attempt in range(ec.max_attempts):
        scene_seed = _seed31(config.seed, EMB_TAG, index // ec.episodes_per_scene, attempt)
        rng = np.random.default_rng([config.seed, EMB_TAG, index, attempt])
        try:
            ep = emb.sample_objectnav(sim, scenes(scene_seed), rng, ec.episode_config())
        except emb.EpisodeSamplingError:
            continue
        return GroupTask(Domain.EMBODIED, ep, int(ep.scene_seed), None, attempt)
    raise RuntimeError(
        f"online rollout step {rollout_step}, group {group}: no ObjectNav episode in "
        f"{ec.max_attempts} scenes (config.online.embodied.max_attempts)"
    )


def filmstrip(rollout: OnlineRollout, episode: int = 0, height: int = 240) -> np.ndarray:
    """Episode `episode` of a group as one image: the frames the policy saw, left to right, each scaled to
    `height` px, 4 px apart, over a bar that is green where the episode succeeded and red where it did not.

    Returns:
      (height + 8, W, 3) uint8.
    """
    frames = [s.image for s in rollout.samples[episode] if s is not None]
    if not frames:
        raise ValueError(f"filmstrip: episode {episode} took no turn")
    scaled = [
        np.asarray(Image.fromarray(f).resize((max(1, round(f.shape[1] * height / f.shape[0])), height)))
        for f in frames
    ]
    gap = np.zeros((height, 4, 3), np.uint8)
    strip = np.concatenate([x for f in scaled for x in (f, gap)][:-1], axis=1)  # (height, W, 3)
    bar = np.zeros((8, strip.shape[1], 3), np.uint8)
    bar[..., 1 if rollout.success[episode] else 0] = 200
    return np.concatenate([strip, bar], axis=0)


class OnlineRollouts:
    """The trainer's online rollout step (module docstring): draws, runs and batches B groups.

    Args:
      policy: the trainer's `models.policy.Policy` (its params are passed per call).
      config: the run config (online.enabled).
      rows_per_micro: the RolloutBatch's rows are padded to a multiple of this (the update's micro-batch).
      filmstrip_dir: where filmstrips go (online.filmstrip_every_steps); None = nowhere.
      mesh: the trainer's mesh: the sampler calls' row buckets are multiples of G rounded up to its batch
        shards, and with several processes each builds only its own rows' prompts (train/online_turns.py,
        `to_rollout_batch`); None = one device.
    """

    def __init__(
        self,
        policy: Any,
        config: TrainConfig,
        rows_per_micro: int,
        filmstrip_dir: str | None = None,
        mesh: Any = None,
    ):
        oc, rc = config.online, config.rollout
        self.policy, self.config, self.rows_per_micro = policy, config, rows_per_micro
        self.filmstrip_dir = filmstrip_dir
        self.mesh = mesh if mesh is not None and jax.process_count() > 1 else None
        shards = 1 if mesh is None else shd.num_batch_shards(mesh)
        # One call for every group's live episodes, padded to a multiple of G (and of the batch shards): the
        # call shrinks as episodes end (experiments/bench_online.py).
        buckets = sorted(
            {-(-oc.group_size * k // shards) * shards for k in range(1, oc.groups_per_rollout + 1)}
        )
        self.turns = turns = PolicyTurns(
            policy,
            batch_size=buckets[-1],
            row_buckets=buckets,
            max_new_tokens=rc.max_new_tokens,
            temperature=rc.temperature,
            top_p=rc.top_p,
            max_prompt_length=config.data.max_prompt_length,
            mesh=self.mesh,
        )
        self.engine = OnlineRolloutEngine(turns, oc, config.reward, parser=rc.parser)
        self.scenes = _SceneCache(oc.embodied.scene)
        self._sim = ProceduralSimulator(oc.embodied.sim_config())  # the episode sampler's
        self._batches: dict[Any, EnvBatch] = {}

    def batch(self, group: GroupTask, slot: int = 0) -> EnvBatch:
        """The EnvBatch of the group's domain (and phone resolution) for group slot `slot`, built on first use."""
        key = (group.domain, group.resolution, slot)
        if key not in self._batches:
            oc = self.config.online
            t_n = oc.max_turns
            if group.domain is Domain.GUI:
                res, gc = group.resolution, oc.gui
                make = lambda: GuiEnv(res, gc.scale, max_steps=t_n, use_open_app=gc.use_open_app)  # noqa: E731
            else:
                ec = oc.embodied
                make = lambda: ObjectNavEnv(  # noqa: E731
                    ec.sim_config(), episode=ec.episode_config(), max_steps=t_n,
                    success_radius=oc.success_radius, scene_fn=self.scenes,
                )  # fmt: skip
            self._batches[key] = self.engine.make_batch(make)
        return self._batches[key]

    def run(self, params: Any, rollout_step: int, rng: jax.Array) -> RolloutBatch:
        """The rollout step's B groups with `params` (sampler dtype), as one RolloutBatch of turn rows.

        Args:
          params: the sampler params.
          rollout_step: r (draws the tasks).
          rng: the train state's rng (draws the sampler seeds, as offline: `rollout.rollout_seed`).

        Returns:
          RolloutBatch (R rows × 1 response); timings: rollout_s (the whole step), tasks_s (drawing).
        """
        t0 = time.perf_counter()
        step_seed, draw_s, specs = rollout_seed(rng, rollout_step), 0.0, []
        for b in range(self.config.online.groups_per_rollout):
            t1 = time.perf_counter()
            g = draw_group_task(self.config, rollout_step, b, scenes=self.scenes, sim=self._sim)
            draw_s += time.perf_counter() - t1
            specs.append((self.batch(g, b), g.task, g.seed, f"online_{g.domain.name.lower()}"))
        groups = self.engine.run_many(specs, sampler_seed=group_sampler_seed(step_seed, 0), state=params)
        every = self.config.online.filmstrip_every_steps
        if self.filmstrip_dir is not None and every is not None and rollout_step % every == 0:
            self._write_filmstrips(groups, rollout_step)
        ro = to_rollout_batch(
            groups, self.policy, pad_rows_to=self.rows_per_micro, mesh=self.mesh, encode=self.turns.encode
        )
        return ro._replace(timings={"rollout_s": time.perf_counter() - t0, "tasks_s": draw_s})

    def _write_filmstrips(self, groups: list[OnlineRollout], rollout_step: int) -> None:
        os.makedirs(self.filmstrip_dir, exist_ok=True)
        for domain in Domain:
            first = next((g for g in groups if g.domain is domain), None)
            if first is not None:
                name = f"rollout_{rollout_step}_{domain.name.lower()}.png"
                Image.fromarray(filmstrip(first)).save(os.path.join(self.filmstrip_dir, name))
