"""The CPU stand-in main job: stand-in model → data → split → SFT warm start → GRPO → held-out before/after.

``run_standin(config, workdir)`` (``experiments/standin.py``, ``make run``):

1. **model**: ``write_standin(preset)`` into ``workdir/standin`` unless a complete one is there;
2. **data**: ``collect`` the ``config.pipeline.train_sources`` (GUI simulator expert trajectories plus the
   embodied sources) into ``workdir/data/raw_train``, and the held-out sources with
   ``prep seed + heldout_seed_offset`` (other GUI worlds, other embodied scenes) into
   ``workdir/data/raw_heldout``; template thoughts are added into ``workdir/data/{train,heldout}``.
   Collection and annotation resume: episodes already on disk are skipped;
3. **SFT** (``config.sft.enabled``) into ``workdir/sft`` unless ``workdir/sft/model/config.json`` exists;
4. **GRPO**: ``train.loop.train_and_evaluate`` in ``workdir/grpo`` starting from the SFT model (it resumes
   from its own checkpoints and exports to ``workdir/grpo/export``);
5. **held-out eval** (eval/heldout_reward.py through the evaluation PolicyAgent, greedy, plus sampled
   answers) of the SFT model ("before"), the GRPO export ("after") and optionally the random stand-in
   ("init"); each is cached in ``workdir/eval/<name>.json``;
6. ``workdir/results.json``: ``{"before": {...}, "after": {...}, "init": {...}, "improvement": {...},
   "evidence": {...}, "paths": {...}, "seconds": {...}}`` and a printed before/after table; "evidence"
   (workflows/evidence.py) = the paired held-out grounding gain and the training reward's slope, each with
   its 95 % interval.

Every stage is skipped when its output exists, so a rerun after a crash continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import zlib
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import ml_collections
import numpy as np

from navimaster_jax.data import collect as collect_mod
from navimaster_jax.data.pools import load_pools, make_mixer
from navimaster_jax.data.samples import Sample
from navimaster_jax.data.thoughts import TemplateThoughtGenerator, annotate_dataset
from navimaster_jax.data.trajectory import Trajectory
from navimaster_jax.rewards import RewardConfig
from navimaster_jax.train.config import validate
from navimaster_jax.workflows.config import PipelineConfig, StandinConfig, train_config
from navimaster_jax.workflows.evidence import learning_evidence

Log = Callable[[str], None]


class PipelineThoughts(TemplateThoughtGenerator):
    """Template thoughts (optionally cut to their first ``max_words`` words), plus the prompt-template kind
    of embodied episodes in ``meta["task"]``.

    The embodied sources label episodes "objectnav" / "waypoints" while samples.task_kind accepts only
    "navigation" / "affordance"; the episode's own label is kept in ``meta["episode_task"]``. Short thoughts
    are a CPU stand-in choice: a 1.9 M-parameter model learns the answer format within minutes only when
    the free text before it is short.

    Args:
      seed: phrasing seed of the template generator.
      max_words: keep the first N words of each thought (0: empty thoughts, ``<think></think>``, which the
        format reward accepts); None keeps them whole.
    """

    def __init__(self, seed: int = 0, max_words: int | None = None):
        super().__init__(seed)
        if max_words is not None and max_words < 0:
            raise ValueError(f"config.pipeline.thought_words must be None or >= 0, got {max_words}")
        self.max_words = max_words

    def generate(self, trajectory: Trajectory, step_index: int) -> str:
        text = super().generate(trajectory, step_index)
        return text if self.max_words is None else " ".join(text.split()[: self.max_words])

    def iter_annotate(self, trajectories):
        for traj in super().iter_annotate(trajectories):
            task = traj.meta.get("task")
            if traj.domain.name == "EMBODIED" and task not in ("navigation", "affordance"):
                traj.meta = {**traj.meta, "episode_task": task, "task": "navigation"}
            yield traj


def load_config(config: ml_collections.ConfigDict | StandinConfig | Any) -> StandinConfig:
    """The validated StandinConfig of a ConfigDict (unknown keys and bad values fail, named)."""
    return config if isinstance(config, StandinConfig) else validate(config, StandinConfig)


# ---- paths and stages ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Paths:
    """Where each stage writes, under one workdir."""

    workdir: str

    def __getattr__(self, name: str) -> str:
        rel = {
            "standin": "standin",
            "raw_train": "data/raw_train",
            "raw_heldout": "data/raw_heldout",
            "train": "data/train",
            "heldout": "data/heldout",
            "sft": "sft",
            "warm": "sft/model",
            "grpo": "grpo",
            "export": "grpo/export",
            "eval": "eval",
            "results": "results.json",
        }
        if name not in rel:
            raise AttributeError(name)
        return os.path.join(self.workdir, rel[name])


def _complete_model(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "config.json")) and os.path.isfile(
        os.path.join(path, "model.safetensors")
    )


BASE_FINGERPRINT_FILE = "fingerprint.json"  # workflows/base.py writes it beside a base's model/


def _base_fingerprint(model_dir: str) -> str | None:
    f = os.path.join(os.path.dirname(os.path.abspath(model_dir)), BASE_FINGERPRINT_FILE)
    if not os.path.isfile(f):
        f = os.path.join(model_dir, BASE_FINGERPRINT_FILE)
    if not os.path.isfile(f):
        return None
    with open(f) as fh:
        return json.load(fh).get("fingerprint")


def ensure_standin(paths: Paths, pc: PipelineConfig, log: Log = print) -> str:
    """The model the workflow starts from, in ``paths.standin``: a copy of ``pc.base_model`` (a base
    from workflows/base.py), or a random stand-in of ``pc.preset``; an existing complete one is reused (a
    copy of another base is refused, naming both fingerprints)."""
    from navimaster_jax.models.standin import write_standin
    from navimaster_jax.models.tokenizer import write_prompt_style

    base = pc.base_model
    if base is not None and not _complete_model(base):
        raise FileNotFoundError(
            f"config.pipeline.base_model: no model in {base} (build it: make base, or see configs/base.py)"
        )
    if _complete_model(paths.standin):
        if base is not None and _base_fingerprint(base) != _base_fingerprint(paths.standin):
            raise ValueError(
                f"{paths.standin} holds base {_base_fingerprint(paths.standin)}, but config.pipeline."
                f"base_model {base} is base {_base_fingerprint(base)}: use a fresh workdir"
            )
        log(f"[model] reusing {paths.standin}")
        return paths.standin
    tmp = paths.standin + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    if base is not None:
        shutil.copytree(base, tmp)
        fp = _base_fingerprint(base)
        if fp is not None:
            with open(os.path.join(tmp, BASE_FINGERPRINT_FILE), "w") as f:
                json.dump({"fingerprint": fp, "source": os.path.abspath(base)}, f)
        what = f"base {base} (fingerprint {fp})"
    else:
        write_standin(tmp, preset=pc.preset, seed=pc.standin_seed)
        if pc.prompt_style != "paper":  # no file means "paper": the default directory is write_standin's
            write_prompt_style(tmp, pc.prompt_style)
        what = f"random stand-in preset {pc.preset!r} ({pc.prompt_style} prompts)"
    os.replace(tmp, paths.standin)
    log(f"[model] {what} -> {paths.standin}")
    return paths.standin


def ensure_datasets(cfg: StandinConfig, paths: Paths, log: Log = print) -> dict[str, int]:
    """Collects and annotates the train and held-out datasets (resumable); returns trajectories written."""
    pc = cfg.pipeline
    out = {}
    seed0 = cfg.prep_seed
    for split, sources, seed in (
        ("train", pc.train_sources, seed0),
        ("heldout", pc.heldout_sources, seed0 + pc.heldout_seed_offset),
    ):
        raw, final = getattr(paths, f"raw_{split}"), getattr(paths, split)
        t0 = time.time()
        collect_mod.collect(
            {"seed": seed, "sources": dict(sources), "embodied": pc.embodied, "gui": pc.gui},
            raw,
            progress=False,
        )
        out[split] = annotate_dataset(PipelineThoughts(seed0, pc.thought_words), raw, final)["written"]
        log(f"[data] {split}: {out[split]} new annotated trajectories in {time.time() - t0:.1f}s -> {final}")
    return out


def _encoder(cfg: StandinConfig, model_path: str):
    from navimaster_jax.models.tokenizer import PromptEncoder

    return PromptEncoder.from_pretrained(model_path, buckets=cfg.data.prompt_buckets)


def load_samples(cfg: StandinConfig, model_path: str, dataset_dir: str) -> list[Sample]:
    """The samples of a dataset exactly as the GRPO loop builds them (history truncated), GUI first."""
    pools, _ = load_pools(
        (dataset_dir,),
        _encoder(cfg, model_path),
        max_prompt_length=cfg.data.max_prompt_length,
        instruction_mode=cfg.data.instruction_mode,
    )
    return pools["gui"] + pools["embodied"]


def mix_selection(cfg: StandinConfig, model_path: str, dataset_dir: str) -> list[Sample]:
    """The samples the GRPO data schedule selects (config.data.mix_ratio / total_samples), GUI first.

    What the SFT warm start trains on with `config.sft.follow_mix_ratio`: a data-ratio ablation then
    changes the data of both stages (a "without GUI" run has seen no GUI sample at all), not GRPO alone.
    """
    pools, _ = load_pools(
        (dataset_dir,),
        _encoder(cfg, model_path),
        max_prompt_length=cfg.data.max_prompt_length,
        instruction_mode=cfg.data.instruction_mode,
    )
    d = cfg.data
    mixer = make_mixer(
        pools, d.ratio, total=d.total_samples, stages=d.stages, epochs=d.num_epochs, seed=cfg.prep_seed
    )
    return [pools[name][i] for name in ("gui", "embodied") for i in sorted(mixer.selected.get(name, ()))]


def heldout_subset(samples: list[Sample], n: int | None, seed: int) -> list[Sample]:
    """n held-out samples, the domains in proportion (fixed by seed), in a stable order; None = all."""
    if n is None or n >= len(samples):
        return list(samples)
    rng = np.random.default_rng([seed, zlib.crc32(b"heldout")])
    idx = sorted(rng.choice(len(samples), n, replace=False).tolist())
    return [samples[i] for i in idx]


def ensure_sft(
    cfg: StandinConfig, paths: Paths, model_path: str, train: list[Sample], log: Log = print
) -> str:
    """SFT from ``model_path`` into ``paths.warm`` unless it exists; returns the model to start GRPO from."""
    from navimaster_jax.models.loading import load_pretrained
    from navimaster_jax.sft import train_sft

    if not cfg.sft.enabled:
        start = "the base" if cfg.pipeline.base_model else "the stand-in"
        log(f"[sft] disabled (config.sft.enabled=False): GRPO starts from {start} ({model_path})")
        return model_path
    if _complete_model(paths.warm):
        log(f"[sft] reusing warm start {paths.warm}")
        return paths.warm
    model, mcfg = load_pretrained(model_path)
    log(f"[sft] {cfg.sft.steps} steps × {cfg.sft.batch_size} sequences on {len(train)} samples")
    train_sft(
        model,
        mcfg,
        _encoder(cfg, model_path),
        train,
        cfg.sft.sft(),
        out_dir=paths.sft,
        source_dir=model_path,
        log=log,
    )
    return paths.warm


TASK_METRICS = ("n", "mean_reward", "grounding_success_rate", "mean_distance", "step_success_rate")


def task_metrics(
    records: list, samples: list[Sample], families: tuple[str, ...] = ("navigation", "affordance")
) -> dict[str, float]:
    """Held-out metrics split by prompt family (Sample.task): ``<metric>/navigation`` and
    ``<metric>/affordance`` by default (the domain split already gives ``/gui`` and ``/embodied``)."""
    from navimaster_jax.eval.heldout_reward import summarize

    out = {}
    for fam in families:
        rs = [r for r, s in zip(records, samples, strict=True) if s.task == fam]
        if rs:
            m = summarize(rs)
            out.update({f"{k}/{fam}": m[k] for k in TASK_METRICS if k in m})
    return out


class HeldoutEvaluator:
    """Held-out metrics of model directories, one compiled sampler for all of them (cached as JSON).

    Greedy decoding (the paper's evaluation) gives the plain metric names. With
    ``pipeline.eval.sampled_per_sample = k > 0`` every sample is also answered k times at the rollout
    temperature (fixed seeds), the quantity GRPO itself raises, under ``sampled/<metric>``.

    Args:
      cfg: the workflow config (pipeline.eval, data.prompt_buckets, rollout.temperature, seed).
      samples: the held-out samples.
      reward: scores the answers (default: the config's own reward block; sweeps pass their base config's).
      log: progress printer.
    """

    def __init__(
        self, cfg: StandinConfig, samples: list[Sample], reward: RewardConfig | None = None, log: Log = print
    ):
        self.cfg, self.samples, self.reward, self.log = cfg, samples, reward or cfg.reward, log
        self.policy = None

    def __call__(self, model_path: str, cache: str | None = None) -> dict[str, float]:
        from navimaster_jax.eval.agents import PolicyAgent
        from navimaster_jax.eval.heldout_reward import evaluate_heldout
        from navimaster_jax.models.policy import Policy

        ec, cfg = self.cfg.pipeline.eval, self.cfg
        k, temperature = ec.sampled_per_sample, cfg.rollout.temperature
        key = {
            "model_path": model_path,
            "n": len(self.samples),
            "k": k,
            "reward": repr(self.reward),
            "temperature": temperature,
            "max_new_tokens": ec.max_new_tokens,
        }
        if cache and os.path.isfile(cache):
            with open(cache) as f:
                stored = json.load(f)
            if all(stored.get(name) == value for name, value in key.items()):
                self.log(f"[eval] reusing {cache}")
                return stored["metrics"]
        t0 = time.time()
        if self.policy is None:
            self.policy = Policy.from_pretrained(model_path, jnp.float32, buckets=cfg.data.prompt_buckets)
        else:
            self.policy.load_weights(model_path)  # the same architecture: nothing recompiles
        greedy = PolicyAgent(
            self.policy, batch_size=ec.batch_size, max_new_tokens=ec.max_new_tokens, greedy=True
        )
        metrics, records = evaluate_heldout(self.samples, greedy, self.reward)
        metrics.update(task_metrics(records, self.samples))
        if k > 0:
            sampled = PolicyAgent(
                self.policy,
                batch_size=ec.batch_size,
                max_new_tokens=ec.max_new_tokens,
                greedy=False,
                temperature=temperature,
                seed=cfg.seed * 100_003 + 17,
            )
            s_metrics, _ = evaluate_heldout(self.samples, sampled, self.reward, repeats=k)
            metrics.update({f"sampled/{name}": v for name, v in s_metrics.items()})
        metrics["seconds"] = time.time() - t0
        if cache:
            os.makedirs(os.path.dirname(cache), exist_ok=True)
            examples = [{"key": list(r.key), "text": r.text, "reward": r.reward} for r in records[:8]]
            # Every greedy answer's scores, so comparisons can pair variants sample by sample.
            per_sample = [
                {
                    "key": list(r.key),
                    "domain": r.domain.name.lower(),
                    "task": s.task,
                    "reward": r.reward,
                    "type": r.type,
                    "grounding": r.grounding,
                    "located": r.located,
                }
                for r, s in zip(records, self.samples, strict=True)
            ]
            with open(cache + ".tmp", "w") as f:
                json.dump(
                    {**key, "metrics": metrics, "examples": examples, "records": per_sample}, f, indent=1
                )
            os.replace(cache + ".tmp", cache)
        extra = f"  sampled ×{k} {metrics['sampled/mean_reward']:.4f}" if k > 0 else ""
        self.log(
            f"[eval] {model_path}: mean_reward {metrics['mean_reward']:.4f}  format "
            f"{metrics['format_rate']:.3f}{extra}  ({metrics['seconds']:.0f}s)"
        )
        return metrics


def run_grpo(cfg: StandinConfig, paths: Paths, model_path: str, log: Log = print) -> str:
    """The GRPO loop from ``model_path`` on the train split; returns the exported policy directory."""
    from navimaster_jax.train.loop import train_and_evaluate

    t0 = time.time()
    last = train_and_evaluate(train_config(cfg, model_path, paths.train), paths.grpo)
    log(f"[grpo] step {last.get('step')} in {time.time() - t0:.0f}s -> {paths.grpo}")
    return last.get("export_dir") or paths.export


def prepare(config: Any, workdir: str, log: Log = print) -> dict[str, Any]:
    """Stand-in model, datasets and the SFT warm start (each skipped when present).

    Returns:
      {"paths": Paths, "standin": dir, "warm": dir GRPO starts from, "train": samples, "heldout": samples}.
    """
    cfg = load_config(config)
    pc = cfg.pipeline
    paths = Paths(os.path.abspath(os.fspath(workdir)))
    os.makedirs(paths.workdir, exist_ok=True)
    standin = ensure_standin(paths, pc, log)
    ensure_datasets(cfg, paths, log)
    train = load_samples(cfg, standin, paths.train)
    heldout = heldout_subset(load_samples(cfg, standin, paths.heldout), pc.eval.num_samples, cfg.prep_seed)
    log(f"[data] {len(train)} train samples, {len(heldout)} held-out samples")
    sft_samples = train
    if cfg.sft.follow_mix_ratio:
        sft_samples = mix_selection(cfg, standin, paths.train)
        log(
            f"[sft] follows data.mix_ratio={cfg.data.mix_ratio}: {len(sft_samples)} of the {len(train)} samples"
        )
    warm = ensure_sft(cfg, paths, standin, sft_samples, log)
    return {"paths": paths, "standin": standin, "warm": warm, "train": train, "heldout": heldout}


def _improvement(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    return {
        k: after[k] - before[k]
        for k in before
        if k in after and isinstance(before[k], float) and not k.startswith(("seconds", "n"))
    }


def run_standin(config: Any, workdir: str, log: Log = print) -> dict[str, Any]:
    """The whole stand-in job (module docstring); writes and returns results.json's content."""
    from navimaster_jax.eval.heldout_reward import table

    t0 = time.time()
    cfg = load_config(config)
    prep = prepare(cfg, workdir, log)
    paths, heldout = prep["paths"], prep["heldout"]
    t_prep = time.time() - t0
    evaluator = HeldoutEvaluator(cfg, heldout, log=log)
    init = (
        evaluator(prep["standin"], os.path.join(paths.eval, "init.json"))
        if cfg.pipeline.eval.random_init
        else None
    )
    before = evaluator(prep["warm"], os.path.join(paths.eval, "before.json"))
    t1 = time.time()
    export = run_grpo(cfg, paths, prep["warm"], log)
    t_grpo = time.time() - t1
    after = evaluator(export, os.path.join(paths.eval, "after.json"))
    results: dict[str, Any] = {
        "before": before,
        "after": after,
        "improvement": _improvement(before, after),
        "improved": bool(after["mean_reward"] > before["mean_reward"]),
        "theta_d": cfg.reward.theta_d,
        "paths": {
            "workdir": paths.workdir,
            "standin": prep["standin"],
            "sft": paths.sft,
            "grpo": paths.grpo,
            "export": export,
            "train_data": paths.train,
            "heldout_data": paths.heldout,
            "tensorboard": paths.grpo,
            "metrics": os.path.join(paths.grpo, "metrics.jsonl"),
        },
        "seconds": {"prepare": t_prep, "grpo": t_grpo, "total": time.time() - t0},
        "num_train_samples": len(prep["train"]),
        # held-out grounding gain with its 95 % CI over samples, and the training reward's slope with its CI
        "evidence": learning_evidence(
            os.path.join(paths.eval, "before.json"),
            os.path.join(paths.eval, "after.json"),
            os.path.join(paths.grpo, "metrics.jsonl"),
        ),
    }
    if init is not None:
        results["init"] = init
    with open(paths.results + ".tmp", "w") as f:
        json.dump(results, f, indent=2, sort_keys=True)
    os.replace(paths.results + ".tmp", paths.results)
    extra = {"init": init} if init is not None else None
    start = (
        "SFT warm start"
        if config.sft.enabled
        else ("the base" if config.pipeline.base_model else "the stand-in")
    )
    log(f"\nheld-out (greedy), before = {start}, after = GRPO:\n" + table(before, after, extra=extra))
    g, sl = results["evidence"]["grounding_gain"], results["evidence"].get("train_reward_slope") or {}
    if g["n"] and g["ci_low"] is not None:
        log(
            f"grounding gain {g['mean']:+.3f} (95 % CI {g['ci_low']:+.3f} … {g['ci_high']:+.3f}, n = {g['n']})"
        )
    if sl.get("ci_low") is not None:
        log(
            f"training reward slope {sl['slope']:+.2e}/step (95 % CI {sl['ci_low']:+.2e} … {sl['ci_high']:+.2e})"
        )
    log(
        f"\nresults: {paths.results}\nlogs: {paths.grpo} (metrics.jsonl, TensorBoard events)"
        + (f", SFT: {paths.sft}" if config.sft.enabled else "")
    )
    return results
