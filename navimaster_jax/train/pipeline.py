"""The CPU stand-in main job: stand-in model → data → split → SFT warm start → GRPO → held-out before/after.

``run_standin(config, workdir)`` (what ``experiments/grpo.py`` runs when ``config.pipeline.enabled``):

1. **model**: ``write_standin(preset)`` into ``workdir/standin`` unless a complete one is there;
2. **data**: ``collect`` the ``config.pipeline.train_sources`` (GUI simulator expert trajectories through
   the ``gui_sim`` source registered here, plus the embodied sources) into ``workdir/data/raw_train``, and
   the held-out sources with ``seed + heldout_seed_offset`` (so other GUI worlds and other embodied scenes)
   into ``workdir/data/raw_heldout``; template thoughts are added into ``workdir/data/{train,heldout}``.
   Collection and annotation resume: episodes already on disk are skipped;
3. **SFT** (``config.sft.enabled``) into ``workdir/sft`` unless ``workdir/sft/model/config.json`` exists;
4. **GRPO**: ``train.loop.train_and_evaluate`` in ``workdir/grpo`` starting from the SFT model (it resumes
   from its own checkpoints and exports to ``workdir/grpo/export``);
5. **held-out eval** (heldout.py, greedy) of the SFT model ("before"), the GRPO export ("after") and
   optionally the random stand-in ("init"); each is cached in ``workdir/eval/<name>.json``;
6. ``workdir/results.json``: ``{"before": {...}, "after": {...}, "init": {...}, "improvement": {...},
   "paths": {...}, "seconds": {...}}`` and a printed before/after table.

Every stage is skipped when its output exists, so a rerun after a crash continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
import zlib
from collections.abc import Callable
from typing import Any

import ml_collections
import numpy as np

from navimaster_jax.data import collect as collect_mod
from navimaster_jax.data.dataset import DatasetWriter, read_dataset
from navimaster_jax.data.samples import Sample
from navimaster_jax.data.thoughts import TemplateThoughtGenerator
from navimaster_jax.data.trajectory import Trajectory
from navimaster_jax.rewards import RewardConfig

# The "gui_sim" collection source is data/gui_sources.py's (registered by data/collect.py).


class PipelineThoughts(TemplateThoughtGenerator):
    """Template thoughts (optionally cut to their first ``max_words`` words), plus the prompt-template kind
    of embodied episodes in ``meta["task"]``.

    The embodied sources label episodes "objectnav" / "waypoints" while samples.task_kind accepts only
    "navigation" / "affordance"; the episode's own label is kept in ``meta["episode_task"]``. Short thoughts
    are a CPU stand-in choice: a 1.9 M-parameter model learns the answer format within minutes only when
    the free text before it is short.

    Args:
      seed: phrasing seed of the template generator.
      max_words: keep the first N words of each thought; 0 keeps them whole.
    """

    def __init__(self, seed: int = 0, max_words: int = 0):
        super().__init__(seed)
        if max_words < 0:
            raise ValueError(f"config.pipeline.thought_words must be >= 0, got {max_words}")
        self.max_words = int(max_words)

    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        text = super().generate(trajectory, step_index)
        return " ".join(text.split()[:self.max_words]) if self.max_words else text

    def iter_annotate(self, trajectories):
        for traj in super().iter_annotate(trajectories):
            task = traj.meta.get("task")
            if traj.domain.name == "EMBODIED" and task not in ("navigation", "affordance"):
                traj.meta = {**traj.meta, "episode_task": task, "task": "navigation"}
            yield traj


# ---- paths and stages ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Paths:
    """Where each stage writes, under one workdir."""

    workdir: str

    def __getattr__(self, name: str) -> str:
        rel = {"standin": "standin", "raw_train": "data/raw_train", "raw_heldout": "data/raw_heldout",
               "train": "data/train", "heldout": "data/heldout", "sft": "sft", "warm": "sft/model",
               "grpo": "grpo", "export": "grpo/export", "eval": "eval", "results": "results.json"}
        if name not in rel:
            raise AttributeError(name)
        return os.path.join(self.workdir, rel[name])


def _complete_model(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "config.json")) and os.path.isfile(os.path.join(path, "model.safetensors"))


def ensure_standin(paths: Paths, preset: str, seed: int, log: Callable[[str], None] = print) -> str:
    """Writes the stand-in model unless a complete one exists; returns its directory."""
    from navimaster_jax.models.standin import write_standin

    if _complete_model(paths.standin):
        log(f"[model] reusing stand-in {paths.standin}")
        return paths.standin
    tmp = paths.standin + ".tmp"
    write_standin(tmp, preset=preset, seed=seed)
    os.replace(tmp, paths.standin)
    log(f"[model] wrote stand-in preset {preset!r} to {paths.standin}")
    return paths.standin


def _collect_config(pc: Any, sources: Any, seed: int) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = seed
    c.sources = dict(sources)
    c.embodied = pc.embodied.to_dict() if hasattr(pc.embodied, "to_dict") else dict(pc.embodied)
    c.gui = pc.gui.to_dict() if hasattr(pc.gui, "to_dict") else dict(pc.gui)
    return c


def _annotate(raw: str, out: str, seed: int, max_words: int) -> int:
    """Raw trajectories → trajectories with template thoughts, skipping those already written."""
    gen = PipelineThoughts(seed, max_words)
    n = 0
    with DatasetWriter(out) as writer:
        done = writer.keys()
        todo = (t for t in read_dataset(raw) if (t.source, t.episode_id) not in done)
        for traj in gen.iter_annotate(todo):
            writer.append(traj)
            n += 1
    return n


def prep_seed(config: Any) -> int:
    """The seed of data collection, the held-out subset and the SFT selection: `pipeline.prep_seed`, or
    `config.seed` when that is negative / absent. A fixed prep seed lets sweep seeds vary GRPO only."""
    s = int(config.pipeline.get("prep_seed", -1))
    return int(config.seed) if s < 0 else s


def ensure_datasets(config: Any, paths: Paths, log: Callable[[str], None] = print) -> dict[str, int]:
    """Collects and annotates the train and held-out datasets (resumable); returns trajectories written."""
    pc = config.pipeline
    out = {}
    seed0 = prep_seed(config)
    for split, sources, seed in (("train", pc.train_sources, seed0),
                                 ("heldout", pc.heldout_sources, seed0 + pc.heldout_seed_offset)):
        raw, final = getattr(paths, f"raw_{split}"), getattr(paths, split)
        t0 = time.time()
        collect_mod.collect(_collect_config(pc, sources, seed), raw, progress=False)
        out[split] = _annotate(raw, final, seed0, pc.thought_words)
        log(f"[data] {split}: {out[split]} new annotated trajectories in {time.time() - t0:.1f}s -> {final}")
    return out


def grpo_config(config: Any, model_path: str, train_dir: str) -> ml_collections.ConfigDict:
    """The GRPO loop's config: this one with the model and dataset set and the pipeline block removed."""
    c = ml_collections.ConfigDict(config.to_dict())
    c.model_path = model_path
    c.data.dataset_dirs = train_dir
    del c["pipeline"]
    return c


@functools.lru_cache(maxsize=4)
def _encoder(model_path: str, buckets: tuple[int, ...]):
    from navimaster_jax.models.tokenizer import PromptEncoder

    return PromptEncoder.from_pretrained(model_path, buckets=buckets)


def encoder_for(config: Any, model_path: str):
    """The PromptEncoder of a model directory with the run's prompt buckets (cached)."""
    return _encoder(model_path, tuple(int(b) for b in config.data.prompt_buckets))


def load_samples(config: Any, model_path: str, dataset_dir: str) -> list[Sample]:
    """The samples of a dataset exactly as the GRPO loop builds them (history truncated), GUI first."""
    from navimaster_jax.train.config import validate
    from navimaster_jax.train.rollout import load_pools

    cfg = validate(grpo_config(config, model_path, dataset_dir))
    pools, _ = load_pools(cfg, encoder_for(config, model_path))
    return pools["gui"] + pools["embodied"]


def mix_selection(config: Any, model_path: str, dataset_dir: str) -> list[Sample]:
    """The samples the GRPO data schedule selects (config.data.mix_ratio / total_samples), GUI first.

    What the SFT warm start trains on with `config.sft.follow_mix_ratio`: a data-ratio ablation then
    changes the data of both stages (a "without GUI" run has seen no GUI sample at all), not GRPO alone.
    """
    from navimaster_jax.train.config import validate
    from navimaster_jax.train.loop import make_mixer
    from navimaster_jax.train.rollout import load_pools

    c = grpo_config(config, model_path, dataset_dir)
    c.seed = prep_seed(config)
    cfg = validate(c)
    pools, _ = load_pools(cfg, encoder_for(config, model_path))
    mixer = make_mixer(cfg, pools)
    return [pools[name][i] for name in ("gui", "embodied") for i in sorted(mixer.selected.get(name, ()))]


def heldout_subset(samples: list[Sample], n: int, seed: int) -> list[Sample]:
    """n held-out samples, the domains in proportion (fixed by seed), in a stable order."""
    if n <= 0 or n >= len(samples):
        return list(samples)
    rng = np.random.default_rng([seed, zlib.crc32(b"heldout")])
    idx = sorted(rng.choice(len(samples), n, replace=False).tolist())
    return [samples[i] for i in idx]


def reward_config(config: Any) -> RewardConfig:
    """The validated reward block (θd in original-frame pixels)."""
    from navimaster_jax.train.config import validate

    return validate(grpo_config(config, "", "")).reward


def ensure_sft(config: Any, paths: Paths, model_path: str, train: list[Sample],
               log: Callable[[str], None] = print) -> str:
    """SFT from ``model_path`` into ``paths.warm`` unless it exists; returns the model to start GRPO from."""
    from navimaster_jax.models.loading import load_pretrained
    from navimaster_jax.train.sft import SFTConfig, train_sft

    if not config.sft.enabled:
        log("[sft] disabled (config.sft.enabled=False): GRPO starts from the stand-in")
        return model_path
    if _complete_model(paths.warm):
        log(f"[sft] reusing warm start {paths.warm}")
        return paths.warm
    cfg = SFTConfig.from_config(config.sft)
    model, mcfg = load_pretrained(model_path)
    encoder = encoder_for(config, model_path)
    log(f"[sft] {cfg.steps} steps × {cfg.batch_size} sequences on {len(train)} samples")
    train_sft(model, mcfg, encoder, train, cfg, out_dir=paths.sft, source_dir=model_path, log=log)
    return paths.warm


def evaluate_model(config: Any, model_path: str, samples: list[Sample], cache: str | None,
                   log: Callable[[str], None] = print, reward: RewardConfig | None = None) -> dict[str, float]:
    """Held-out metrics of one model directory (cached as JSON when ``cache`` is given).

    Greedy decoding (the paper's evaluation) gives the plain metric names. With
    ``pipeline.eval.sampled_per_sample = k > 0`` every sample is also answered k times at the rollout
    temperature (fixed seeds), the quantity GRPO itself raises, under ``sampled/<metric>``. ``reward``
    scores the answers (default: the config's own reward block; sweeps pass their base config's).
    """
    from navimaster_jax.models.loading import load_pretrained
    from navimaster_jax.train.heldout import evaluate, sampler_generate_fn

    ec = config.pipeline.eval
    k = int(ec.get("sampled_per_sample", 0))
    reward = reward or reward_config(config)
    temperature = float(config.rollout.temperature)
    key = {"model_path": model_path, "n": len(samples), "k": k, "reward": repr(reward), "temperature": temperature}
    if cache and os.path.isfile(cache):
        with open(cache) as f:
            stored = json.load(f)
        if all(stored.get(name) == value for name, value in key.items()):
            log(f"[eval] reusing {cache}")
            return stored["metrics"]
    t0 = time.time()
    model, mcfg = load_pretrained(model_path)
    encoder = encoder_for(config, model_path)
    gen = sampler_generate_fn(model, mcfg, encoder, max_new_tokens=ec.max_new_tokens, batch_size=ec.batch_size)
    metrics, records = evaluate(samples, gen, reward, batch_size=ec.batch_size)
    if k > 0:
        sampled = sampler_generate_fn(model, mcfg, encoder, max_new_tokens=ec.max_new_tokens,
                                      batch_size=ec.batch_size, temperature=temperature,
                                      seed=int(config.seed) * 100_003 + 17)
        repeated = [s for s in samples for _ in range(k)]
        s_metrics, _ = evaluate(repeated, sampled, reward, batch_size=ec.batch_size)
        metrics.update({f"sampled/{name}": v for name, v in s_metrics.items()})
    metrics["seconds"] = time.time() - t0
    if cache:
        os.makedirs(os.path.dirname(cache), exist_ok=True)
        examples = [{"key": list(r.key), "text": r.text, "reward": r.reward} for r in records[:8]]
        with open(cache + ".tmp", "w") as f:
            json.dump({**key, "metrics": metrics, "examples": examples}, f, indent=2)
        os.replace(cache + ".tmp", cache)
    extra = f"  sampled ×{k} {metrics['sampled/mean_reward']:.4f}" if k > 0 else ""
    log(f"[eval] {model_path}: mean_reward {metrics['mean_reward']:.4f}  format {metrics['format_rate']:.3f}{extra}  "
        f"({metrics['seconds']:.0f}s)")
    return metrics


def run_grpo(config: Any, paths: Paths, model_path: str, log: Callable[[str], None] = print) -> str:
    """T1's GRPO loop from ``model_path`` on the train split; returns the exported policy directory."""
    from navimaster_jax.train.loop import train_and_evaluate

    t0 = time.time()
    last = train_and_evaluate(grpo_config(config, model_path, paths.train), paths.grpo)
    log(f"[grpo] step {last.get('step')} in {time.time() - t0:.0f}s -> {paths.grpo}")
    return last.get("export_dir") or paths.export


def prepare(config: Any, workdir: str, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Stand-in model, datasets and the SFT warm start (each skipped when present).

    Returns:
      {"paths": Paths, "standin": dir, "warm": dir GRPO starts from, "train": samples, "heldout": samples}.
    """
    pc = config.pipeline
    paths = Paths(os.path.abspath(os.fspath(workdir)))
    os.makedirs(paths.workdir, exist_ok=True)
    standin = ensure_standin(paths, pc.preset, pc.standin_seed, log)
    ensure_datasets(config, paths, log)
    train = load_samples(config, standin, paths.train)
    heldout = heldout_subset(load_samples(config, standin, paths.heldout), pc.eval.num_samples, prep_seed(config))
    log(f"[data] {len(train)} train samples, {len(heldout)} held-out samples")
    sft_samples = train
    if config.sft.get("follow_mix_ratio", False):
        sft_samples = mix_selection(config, standin, paths.train)
        log(f"[sft] follows data.mix_ratio={config.data.mix_ratio}: {len(sft_samples)} of the {len(train)} samples")
    warm = ensure_sft(config, paths, standin, sft_samples, log)
    return {"paths": paths, "standin": standin, "warm": warm, "train": train, "heldout": heldout}


def _improvement(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    return {k: after[k] - before[k] for k in before
            if k in after and isinstance(before[k], float) and not k.startswith(("seconds", "n"))}


def run_standin(config: Any, workdir: str, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The whole stand-in job (module docstring); writes and returns results.json's content."""
    from navimaster_jax.train.heldout import table

    t0 = time.time()
    prep = prepare(config, workdir, log)
    paths, heldout = prep["paths"], prep["heldout"]
    t_prep = time.time() - t0
    init = (evaluate_model(config, prep["standin"], heldout, os.path.join(paths.eval, "init.json"), log)
            if config.pipeline.eval.random_init else None)
    before = evaluate_model(config, prep["warm"], heldout, os.path.join(paths.eval, "before.json"), log)
    t1 = time.time()
    export = run_grpo(config, paths, prep["warm"], log)
    t_grpo = time.time() - t1
    after = evaluate_model(config, export, heldout, os.path.join(paths.eval, "after.json"), log)
    results: dict[str, Any] = {
        "before": before,
        "after": after,
        "improvement": _improvement(before, after),
        "improved": bool(after["mean_reward"] > before["mean_reward"]),
        "theta_d": reward_config(config).theta_d,
        "paths": {"workdir": paths.workdir, "standin": prep["standin"], "sft": paths.sft, "grpo": paths.grpo,
                  "export": export, "train_data": paths.train, "heldout_data": paths.heldout,
                  "tensorboard": paths.grpo, "metrics": os.path.join(paths.grpo, "metrics.jsonl")},
        "seconds": {"prepare": t_prep, "grpo": t_grpo, "total": time.time() - t0},
        "num_train_samples": len(prep["train"]),
    }
    if init is not None:
        results["init"] = init
    with open(paths.results + ".tmp", "w") as f:
        json.dump(results, f, indent=2, sort_keys=True)
    os.replace(paths.results + ".tmp", paths.results)
    extra = {"init": init} if init is not None else None
    log("\nheld-out (greedy), before = SFT warm start, after = GRPO:\n" + table(before, after, extra=extra))
    log(f"\nresults: {paths.results}\nlogs: {paths.grpo} (metrics.jsonl, TensorBoard events), SFT: {paths.sft}")
    return results
