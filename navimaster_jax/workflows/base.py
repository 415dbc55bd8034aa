"""Base pretraining: the stand-in's analogue of Qwen2.5-VL's pretraining (``make base``).

A random stand-in cannot see: SFT on a few hundred trajectory steps teaches it the answer format, and GRPO
then has almost no grounding to sharpen. ``build_base(config, root)`` trains a base with real grounding
skill on a large corpus drawn from our own simulators, then every later stage (SFT, GRPO, the sweeps)
starts from it (``pipeline.base_model``):

1. **init**: the random stand-in (``preset``, ``weight_seed``) with the base's prompt style
   (``navimaster_prompt.json``, data/prompts.py: "compact" for stand-ins);
2. **corpus**: one collection per *shard*: every GUI scale × the GUI sources (``gui_grounding``: 'Click
   "<label>".' on random screens of random phones; ``gui_sim``: expert next actions) and every embodied
   camera size × the embodied sources (affordance pointing "Point at the X." / free floor; ObjectNav and
   waypoint moveto steps), so image sizes and aspect ratios vary. Answers are the trajectories' own
   `<think>t</think><answer>[…]</answer>` with ``thought_words`` words of template thought (0: empty);
   the held-out corpus comes from other seeds (other phones, other scenes);
3. **pretrain**: the SFT loop (sft/trainer.py) over the whole prompt (``pretrain.prompt_gradient``: the
   vision tower and the image tokens' keys must learn, which a stop-gradient prompt never trains);
4. **report**: greedy held-out grounding success per task family (gui, navigation, affordance) at θd, and
   the corpus sizes, in ``report.json``.

The result lives in ``ROOT/<preset>-<fingerprint>/`` (``model/`` is an HF directory, ``fingerprint.json``
holds the config it was built from). The fingerprint is a hash of the whole BaseConfig and
BASE_FORMAT_VERSION, so a changed setting builds a new base and an unchanged one is reused; every stage
resumes (collection skips episodes on disk, an interrupted pretraining continues from its latest checkpoint,
a finished one is not rerun).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from navimaster_jax import schema
from navimaster_jax.data import collect as collect_mod
from navimaster_jax.data.collect_config import EmbodiedConfig, GuiSimSourceConfig
from navimaster_jax.data.pools import load_pools
from navimaster_jax.data.trajectory import Sample
from navimaster_jax.rewards import RewardConfig
from navimaster_jax.sft.config import SFTConfig

Log = Callable[[str], None]
#: Bump when the corpus or the training changes meaning without a config change (a new base then builds).
BASE_FORMAT_VERSION = 1
GUI_SOURCES = ("gui_grounding", "gui_sim")
EMBODIED_SOURCES = ("embodied_affordance", "embodied_objectnav", "embodied_waypoints")
TASK_FAMILIES = ("gui", "navigation", "affordance")


@dataclasses.dataclass(frozen=True, kw_only=True)
class BaseConfig:
    """What base pretraining builds (`configs/base.py`).

    Attributes:
      preset: models/standin.py preset of the random initialisation (standin | tiny | …).
      weight_seed: its weight seed.
      prompt_style: the prompt style written into the base ("compact" | "paper"; data/prompts.py).
      seed: corpus seed (train split); the held-out split uses seed + heldout_seed_offset.
      heldout_seed_offset: other phones, other scenes for the held-out split.
      gui: the GUI simulator settings (resolutions, kinds); its scale is replaced by each of gui_scales.
      gui_scales: one corpus shard per screenshot scale (0.2 of 1080×2400 is 216×480).
      embodied: the embodied settings (data/collect_config.EmbodiedConfig); its camera size is replaced by
        each of embodied_sizes.
      embodied_sizes: one corpus shard per (width, height) camera frame.
      train_sources: episodes per source in the train corpus, split evenly over that domain's shards.
      heldout_sources: episodes per source in the held-out corpus, split the same way.
      thought_words: words of template thought in each answer (0: an empty <think></think>).
      max_prompt_length: prompts longer than this are dropped (the corpus has no history beyond the
        trajectories' own).
      prompt_buckets: padded prompt lengths (one compile each).
      pretrain: the SFT loop's settings.
      theta_d: θd in pixels for the reported grounding success (the stand-in's 70 px, configs/standin.py).
      eval_samples: held-out samples per task family in the report (None: all).
      eval_batch_size: prompts per greedy sampler call.
      eval_max_new_tokens: greedy response budget.
    """

    preset: str = "standin"
    weight_seed: int = 0
    prompt_style: str = "compact"
    seed: int = 0
    heldout_seed_offset: int = 1000
    gui: GuiSimSourceConfig = schema.block(GuiSimSourceConfig)
    gui_scales: tuple[float, ...] = (0.2,)
    embodied: EmbodiedConfig = schema.block(EmbodiedConfig)
    embodied_sizes: tuple[tuple[int, int], ...] = ((448, 252),)
    train_sources: dict[str, int] = dataclasses.field(default_factory=dict)
    heldout_sources: dict[str, int] = dataclasses.field(default_factory=dict)
    thought_words: int = 0
    max_prompt_length: int = 384
    prompt_buckets: tuple[int, ...] = (256, 384)
    pretrain: SFTConfig = schema.block(SFTConfig)
    theta_d: float = 70.0
    eval_samples: int | None = None
    eval_batch_size: int = 16
    eval_max_new_tokens: int = 40

    def __post_init__(self):
        from navimaster_jax.models.standin import PRESETS
        from navimaster_jax.models.tokenizer import KNOWN_PROMPT_STYLES

        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.prompt_style not in KNOWN_PROMPT_STYLES:
            raise ValueError(f"prompt_style must be one of {KNOWN_PROMPT_STYLES}, got {self.prompt_style!r}")
        if not self.gui_scales or not all(0.0 < s <= 1.0 for s in self.gui_scales):
            raise ValueError(f"gui_scales must be non-empty, each in (0, 1], got {self.gui_scales!r}")
        if not self.embodied_sizes or not all(len(s) == 2 and min(s) >= 56 for s in self.embodied_sizes):
            raise ValueError(
                f"embodied_sizes must be (width, height) pairs ≥ 56, got {self.embodied_sizes!r}"
            )
        for name in ("train_sources", "heldout_sources"):
            for source, n in getattr(self, name).items():
                if source not in GUI_SOURCES + EMBODIED_SOURCES:
                    raise schema.unknown_key_error(
                        f"config.{name}.{source}", source, [*GUI_SOURCES, *EMBODIED_SOURCES]
                    )
                if n < 0:
                    raise ValueError(f"{name}.{source} must be ≥ 0 episodes, got {n!r}")
        if self.thought_words < 0:
            raise ValueError(f"thought_words must be ≥ 0, got {self.thought_words!r}")
        if self.eval_samples is not None and self.eval_samples < 1:
            raise ValueError(f"eval_samples must be None (all) or ≥ 1, got {self.eval_samples!r}")
        if not (schema.is_finite_number(self.theta_d) and self.theta_d > 0):
            raise ValueError(f"theta_d must be > 0, got {self.theta_d!r}")


def fingerprint(cfg: BaseConfig) -> str:
    """A stable hash of the config (and BASE_FORMAT_VERSION): equal settings give an equal base. The
    checkpoint interval is left out: a resumed pretraining ends with the same weights (sft/trainer.py)."""
    config = schema.to_dict(cfg)
    config["pretrain"].pop("checkpoint_every")
    payload = json.dumps({"version": BASE_FORMAT_VERSION, "config": config}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


CORPUS_FIELDS = (
    "seed", "heldout_seed_offset", "gui", "gui_scales", "embodied", "embodied_sizes", "train_sources",
    "heldout_sources", "thought_words",
)  # fmt: skip


def corpus_fingerprint(cfg: BaseConfig) -> str:
    """A hash of the corpus fields only: bases that differ in model or training share one corpus."""
    fields = {k: v for k, v in schema.to_dict(cfg).items() if k in CORPUS_FIELDS}
    payload = json.dumps({"version": BASE_FORMAT_VERSION, "corpus": fields}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def corpus_dir(cfg: BaseConfig, root: str) -> str:
    """ROOT/corpus-<corpus fingerprint>: the corpus of this config, shared by every base that uses it."""
    return os.path.join(root, f"corpus-{corpus_fingerprint(cfg)}")


def base_dir(cfg: BaseConfig, root: str) -> str:
    """ROOT/<preset>-<fingerprint>: where this config's base is (or will be) built."""
    return os.path.join(root, f"{cfg.preset}-{fingerprint(cfg)}")


def _shards(cfg: BaseConfig, sources: dict[str, int], seed: int) -> list[tuple[str, dict[str, Any]]]:
    """(name, collection config) per shard, the episodes of each source split evenly over its shards."""
    out = []
    gui = {s: n for s, n in sources.items() if s in GUI_SOURCES and n}
    emb = {s: n for s, n in sources.items() if s in EMBODIED_SOURCES and n}
    gui_cfg = schema.to_dict(cfg.gui)
    for k, scale in enumerate(cfg.gui_scales):
        part = {s: _share(n, k, len(cfg.gui_scales)) for s, n in gui.items()}
        if any(part.values()):
            conf = {"seed": seed + 7 * k, "sources": part, "gui": {**gui_cfg, "scale": scale}}
            out.append((f"gui_{scale:g}", conf))
    emb_cfg = schema.to_dict(cfg.embodied)
    for k, (w, h) in enumerate(cfg.embodied_sizes):
        part = {s: _share(n, k, len(cfg.embodied_sizes)) for s, n in emb.items()}
        if any(part.values()):
            camera = {**emb_cfg["camera"], "width": int(w), "height": int(h)}
            conf = {"seed": seed + 7 * k, "sources": part, "embodied": {**emb_cfg, "camera": camera}}
            out.append((f"embodied_{w}x{h}", conf))
    return out


def _share(n: int, k: int, parts: int) -> int:
    return n // parts + (1 if k < n % parts else 0)


def collect_corpus(cfg: BaseConfig, out: str, split: str, log: Log = print) -> list[str]:
    """Collects (resumably) and annotates one split of the corpus under `out` (`corpus_dir`); returns its
    annotated dataset dirs."""
    from navimaster_jax.data.thoughts import annotate_dataset
    from navimaster_jax.workflows.standin import PipelineThoughts

    sources = cfg.train_sources if split == "train" else cfg.heldout_sources
    seed = cfg.seed if split == "train" else cfg.seed + cfg.heldout_seed_offset
    dirs = []
    for name, conf in _shards(cfg, sources, seed):
        raw, final = (os.path.join(out, kind, split, name) for kind in ("raw", "annotated"))
        t0 = time.time()
        collect_mod.collect(conf, raw, progress=True)
        n = annotate_dataset(PipelineThoughts(cfg.seed, cfg.thought_words), raw, final)["written"]
        log(f"[base] {split}/{name}: {n} new annotated trajectories in {time.time() - t0:.0f}s")
        dirs.append(final)
    return dirs


def corpus_samples(cfg: BaseConfig, model_path: str, dirs: list[str]) -> list[Sample]:
    """The corpus' samples as the trainer builds them (prompt style and buckets of the model)."""
    from navimaster_jax.models.tokenizer import PromptEncoder

    encoder = PromptEncoder.from_pretrained(model_path, buckets=cfg.prompt_buckets)
    pools, _ = load_pools(tuple(dirs), encoder, max_prompt_length=cfg.max_prompt_length)
    return pools["gui"] + pools["embodied"]


def family_subset(samples: list[Sample], n: int | None, seed: int) -> list[Sample]:
    """Up to n samples of each task family (fixed by seed), families in TASK_FAMILIES order."""
    rng = np.random.default_rng(seed)
    out = []
    for fam in TASK_FAMILIES:
        idx = [i for i, s in enumerate(samples) if s.task == fam]
        if n is not None and len(idx) > n:
            idx = sorted(rng.choice(idx, n, replace=False).tolist())
        out += [samples[i] for i in idx]
    return out


def mean_point_baseline(train: list[Sample], heldout: list[Sample], theta_d: float) -> dict[str, float]:
    """Held-out grounding success of a policy that always answers the ground-truth action type at the mean
    training target of the sample's task family (in image-relative coordinates): the score of pointing
    without looking, which a base's grounding must beat to mean it sees."""
    from navimaster_jax.actions import Action
    from navimaster_jax.eval.agents import Response
    from navimaster_jax.eval.heldout_reward import score

    def rel(s: Sample) -> np.ndarray:
        h, w = s.image.shape[:2]
        return np.asarray(s.action.point, np.float64) / (w, h)

    out = {}
    for fam in TASK_FAMILIES:
        pts = [rel(s) for s in train if s.task == fam and s.action.point is not None]
        hs = [s for s in heldout if s.task == fam and s.action.point is not None]
        if not pts or not hs:
            continue
        mx, my = np.mean(pts, axis=0)
        answers = []
        for s in hs:
            h, w = s.image.shape[:2]
            guess = Action(s.action.type, point=(round(mx * w), round(my * h)), text=s.action.text)
            answers.append(Response(f"<think></think><answer>{guess.to_answer()}</answer>"))
        recs = score(hs, answers, RewardConfig(theta_d=theta_d))
        out[fam] = float(np.mean([r.grounding > 0 for r in recs]))
    return out


def grounding_report(
    model_path: str, samples: list[Sample], cfg: BaseConfig, log: Log = print, policy: Any = None
) -> dict[str, Any]:
    """Greedy held-out metrics of a model, overall and per task family (gui, navigation, affordance).

    Args:
      policy: a `models.policy.Policy` of the same architecture to load the weights into (its compiled
        sampler is reused); None builds one.
    """
    from navimaster_jax.eval.agents import PolicyAgent
    from navimaster_jax.eval.heldout_reward import evaluate_heldout
    from navimaster_jax.models.policy import Policy
    from navimaster_jax.workflows.standin import task_metrics

    if policy is None:
        policy = Policy.from_pretrained(model_path, jnp.float32, buckets=cfg.prompt_buckets)
    else:
        policy.load_weights(model_path)
    agent = PolicyAgent(
        policy, batch_size=cfg.eval_batch_size, max_new_tokens=cfg.eval_max_new_tokens, greedy=True
    )
    t0 = time.time()
    metrics, records = evaluate_heldout(samples, agent, RewardConfig(theta_d=cfg.theta_d), progress=True)
    fams = task_metrics(records, samples, TASK_FAMILIES)
    out: dict[str, Any] = {"all": metrics, "families": fams}
    out["grounding_success"] = {
        f: fams[f"grounding_success_rate/{f}"] for f in TASK_FAMILIES if f"grounding_success_rate/{f}" in fams
    }
    log(f"[base] held-out grounding success {out['grounding_success']} ({time.time() - t0:.0f}s)")
    return out


def build_base(cfg: BaseConfig, root: str, log: Log = print) -> dict[str, Any]:
    """Builds (or reuses) the base of `cfg` under `root`; returns its report (module docstring)."""
    from navimaster_jax.models.loading import load_pretrained
    from navimaster_jax.models.standin import write_standin
    from navimaster_jax.models.tokenizer import PromptEncoder, write_prompt_style
    from navimaster_jax.sft.trainer import train_sft

    if not any(cfg.train_sources.values()):
        raise ValueError("config.train_sources has no episodes: the corpus would be empty")
    out = base_dir(cfg, root)
    report_file = os.path.join(out, "report.json")
    if os.path.isfile(report_file):
        log(f"[base] reusing {out}")
        with open(report_file) as f:
            return json.load(f)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "fingerprint.json"), "w") as f:
        json.dump(
            {
                "fingerprint": fingerprint(cfg),
                "corpus_fingerprint": corpus_fingerprint(cfg),
                "version": BASE_FORMAT_VERSION,
                "config": schema.to_dict(cfg),
            },
            f,
            indent=1,
        )
    init = os.path.join(out, "init")
    if not os.path.isfile(os.path.join(init, "model.safetensors")):
        write_standin(init + ".tmp", preset=cfg.preset, seed=cfg.weight_seed)
        write_prompt_style(init + ".tmp", cfg.prompt_style)
        shutil.rmtree(init, ignore_errors=True)
        os.replace(init + ".tmp", init)
    seconds: dict[str, float] = {}
    t0 = time.time()
    corpus = corpus_dir(cfg, root)
    train_dirs = collect_corpus(cfg, corpus, "train", log)
    heldout_dirs = collect_corpus(cfg, corpus, "heldout", log) if any(cfg.heldout_sources.values()) else []
    seconds["corpus"] = time.time() - t0
    train = corpus_samples(cfg, init, train_dirs)
    heldout = (
        family_subset(corpus_samples(cfg, init, heldout_dirs), cfg.eval_samples, cfg.seed)
        if heldout_dirs
        else []
    )
    counts = {fam: sum(s.task == fam for s in train) for fam in TASK_FAMILIES}
    log(f"[base] corpus: {len(train)} train samples {counts}, {len(heldout)} held-out")
    model_dir = os.path.join(out, "model")
    t0 = time.time()
    history: list[dict[str, Any]] = []
    if not os.path.isfile(os.path.join(model_dir, "model.safetensors")):
        model, mcfg = load_pretrained(init, dtype=jnp.float32)
        encoder = PromptEncoder.from_pretrained(init, buckets=cfg.prompt_buckets)
        _, history = train_sft(
            model,
            mcfg,
            encoder,
            train,
            cfg.pretrain,
            out_dir=os.path.join(out, "pretrain"),
            source_dir=init,
            log=log,
        )
        shutil.rmtree(model_dir, ignore_errors=True)
        os.replace(os.path.join(out, "pretrain", "model"), model_dir)
    seconds["pretrain"] = time.time() - t0
    report: dict[str, Any] = {
        "fingerprint": fingerprint(cfg),
        "corpus": corpus,
        "model": model_dir,
        "train_samples": counts,
        "heldout_samples": {fam: sum(s.task == fam for s in heldout) for fam in TASK_FAMILIES},
        "loss_first": history[0]["loss"] if history else None,
        "loss_last": float(np.mean([h["loss"] for h in history[-20:]])) if history else None,
    }
    t0 = time.time()
    if heldout:
        report["mean_point_baseline"] = mean_point_baseline(train, heldout, cfg.theta_d)
        log(f"[base] pointing without looking (mean training target): {report['mean_point_baseline']}")
        from navimaster_jax.models.policy import Policy

        policy = Policy.from_pretrained(init, jnp.float32, buckets=cfg.prompt_buckets)
        report["init"] = grounding_report(init, heldout, cfg, log, policy)
        report["base"] = grounding_report(model_dir, heldout, cfg, log, policy)
        report["base_grounding"] = report["base"]["grounding_success"]  # read by make report (summary.json)
    seconds["eval"] = time.time() - t0
    report["seconds"] = seconds
    with open(report_file + ".tmp", "w") as f:
        json.dump(report, f, indent=1)
    os.replace(report_file + ".tmp", report_file)
    return report


def ship_base(report: dict[str, Any], dest: str, command: str | None = None) -> str:
    """Copies a built base (its HF model directory, fingerprint.json and report.json) to ``dest``, the
    directory a config's ``pipeline.base_model`` names (the repo ships ``assets/base_standin``), with a
    REBUILD.md that names the fingerprint, the command that rebuilds it and its held-out grounding."""
    src = os.path.dirname(report["model"])
    tmp = dest.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(report["model"], tmp)
    for name in ("fingerprint.json", "report.json"):
        shutil.copyfile(os.path.join(src, name), os.path.join(tmp, name))
    with open(os.path.join(tmp, "REBUILD.md"), "w") as f:
        f.write(rebuild_note(report, command))
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp, dest)
    return dest


def rebuild_note(report: dict[str, Any], command: str | None) -> str:
    """REBUILD.md of a shipped base: what it is, how to rebuild it bit for bit, what it scores."""
    lines = [
        "# A base-pretrained stand-in (workflows/base.py)",
        "",
        f"Fingerprint: `{report['fingerprint']}` (sha256 of the whole BaseConfig; `fingerprint.json`).",
        "",
        "Rebuild (CPU, no downloads; the same config gives the same corpus, batches and weights):",
        "",
        f"    {command or 'make base'}",
        "",
        f"Corpus: train {report.get('train_samples')}, held-out {report.get('heldout_samples')} samples.",
    ]
    for name in ("init", "base"):
        if name in report:
            lines.append(f"Held-out grounding success ({name}): {report[name]['grounding_success']}")
    if "mean_point_baseline" in report:
        lines.append(f"Pointing without looking (mean training target): {report['mean_point_baseline']}")
    return "\n".join(lines) + "\n"
