r"""The two settings the GRPO-step and rollout benches run (``--setting=bench|science``), their samples and
the Python reward of the baseline sides.

* ``bench`` (the default; the benches' figures since 2026-12-14): the random ``standin`` preset, ONE
  affordance prompt in the paper's prompt style with a 224×224 (rollout: 224² and 448²) noise image, the
  hyper-parameters of each bench's own constants.
* ``science`` (issue #14's "[science] baseline setting"): the GRPO regime of ``configs/standin.py:base``, the
  one the baseline study trains: the shipped pretrained stand-in ``assets/base_standin`` (its own compact
  prompt style), 4 prompts per step × G = 5, 32 new tokens (forced to exactly 32 on every side so the token
  budgets match; the base's answers are an empty think block plus a JSON action, ≈25–28 tokens), temperature
  1, β = 0, lr 1e-4 constant, weight decay 0, grad clip 1.0, clip ε 0.2, float32, prompt buckets (256, 384),
  micro_batch_size 20, remat off. Every value is read from the config itself (:func:`science_hparams`).
  Its prompts are real samples of the base preset's task families, collected by the project's own
  simulators the way ``workflows.standin.prepare`` collects them (:func:`write_science_data`): 2 GUI
  element-grounding screens (216×480) and 2 embodied affordance frames (448×252), ≈230 prompt tokens each.

The main process of a bench writes the science data set once (``<dir>/data``, plus ``<dir>/setting.json``
with the hyper-parameters) and passes the directory to every side's subprocess, so the torch and TRL sides
never import the workflow or the trainer.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import statistics
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETTINGS = ("bench", "science")
SCIENCE_CONFIG = os.path.join(ROOT, "configs", "standin.py")  # its "base" preset
SCIENCE_SOURCES = {"gui_grounding": 2, "embodied_affordance": 2}  # 2 GUI 216×480 + 2 embodied 448×252
SETTING_FILE = "setting.json"
# The bench setting's GRPO-step constants (unchanged since 2026-12-15): one 224² affordance prompt.
BENCH_SIZE = 224
BENCH_STEP = {"beta": 0.01, "clip": 0.2, "lr": 1e-6, "weight_decay": 0.01, "max_grad_norm": 1.0}
BENCH_REWARD = {"theta_d": 70.0, "lambdas": (0.1, 1.0, 1.0)}


def science_config() -> Any:
    """The validated StandinConfig of ``configs/standin.py:base``."""
    from navimaster_jax.workflows.standin import load_config

    spec = importlib.util.spec_from_file_location("_bench_standin_config", SCIENCE_CONFIG)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return load_config(module.get_config("base"))


def science_model_dir() -> str:
    """The science setting's weights: the base preset's ``pipeline.base_model`` (assets/base_standin)."""
    return science_config().pipeline.base_model


def science_train_config(model_dir: str, data_dir: str) -> Any:
    """The trainer config the base preset hands to the GRPO loop (``workflows.config.train_config``) on
    ``data_dir``, as a ConfigDict (the bench then turns checkpoints, progress bar and text logs off)."""
    from navimaster_jax import schema
    from navimaster_jax.workflows.config import train_config

    return schema.to_config_dict(train_config(science_config(), model_dir, data_dir))


def science_hparams() -> dict:
    """The science setting's step as plain data, read from ``configs/standin.py:base``."""
    c = science_config()
    o, r = c.objective, c.reward
    return {
        "prompts": c.rollout.prompts_per_rollout,
        "group": c.rollout.group_size,
        "new_tokens": c.rollout.max_new_tokens,
        "temperature": c.rollout.temperature,
        "beta": o.beta,
        "clip": o.clip_eps_low,
        "lr": c.optim.learning_rate,
        "schedule": c.optim.schedule,
        "weight_decay": c.optim.weight_decay,
        "max_grad_norm": c.optim.max_grad_norm,
        "dtype": c.dtype,
        "buckets": list(c.data.prompt_buckets),
        "max_prompt_length": c.data.max_prompt_length,
        "micro_batch_size": c.train.micro_batch_size,
        "remat": c.train.remat,
        "theta_d": r.theta_d,
        "lambdas": list(r.lambdas),
    }


def write_science_data(root: str, seed: int = 0) -> str:
    """Collects the science prompts into ``root/data`` (``SCIENCE_SOURCES`` of the base preset's simulators,
    annotated with its empty thoughts, as ``workflows.standin.ensure_datasets`` does) and writes
    ``root/setting.json``; returns ``root`` (reused when both are already there)."""
    from navimaster_jax.data import collect as collect_mod
    from navimaster_jax.data.thoughts import annotate_dataset
    from navimaster_jax.workflows.standin import PipelineThoughts

    setting = os.path.join(root, SETTING_FILE)
    if os.path.isfile(setting):
        return root
    pc = science_config().pipeline
    raw, final = os.path.join(root, "raw"), os.path.join(root, "data")
    spec = {"seed": seed, "sources": dict(SCIENCE_SOURCES), "embodied": pc.embodied, "gui": pc.gui}
    collect_mod.collect(spec, raw, progress=False)
    annotate_dataset(PipelineThoughts(seed, pc.thought_words), raw, final)
    with open(setting, "w") as f:
        json.dump(science_hparams(), f, indent=2)
    return root


def read_science(root: str) -> tuple[str, dict]:
    """(dataset directory, hyper-parameters) of a directory :func:`write_science_data` wrote."""
    with open(os.path.join(root, SETTING_FILE)) as f:
        return os.path.join(root, "data"), json.load(f)


def science_samples(model_dir: str, root: str) -> list:
    """The science prompts as the GRPO loop's pools hold them (``data.pools.load_pools``), GUI first."""
    from navimaster_jax.data.pools import load_pools
    from navimaster_jax.data.samples import load_image
    from navimaster_jax.models.tokenizer import PromptEncoder

    data, hp = read_science(root)
    enc = PromptEncoder.from_pretrained(model_dir, buckets=hp["buckets"])
    pools, _ = load_pools((data,), enc, max_prompt_length=hp["max_prompt_length"])
    return [load_image(s) for s in pools["gui"] + pools["embodied"]]


def bench_trajectory() -> Any:
    """The bench setting's one-step affordance trajectory (a 224² noise image)."""
    import numpy as np

    from navimaster_jax.actions import Action, ActionType, Domain
    from navimaster_jax.data.trajectory import Step, Trajectory

    image = np.random.default_rng(0).integers(0, 256, (BENCH_SIZE, BENCH_SIZE, 3), dtype=np.uint8)
    step = Step(
        image=image, action=Action(ActionType.MOVETO, point=(120.0, 150.0)), thought="free floor ahead"
    )
    return Trajectory(
        "Point to the free space on the floor between the table and the sofa, close to the window.",
        Domain.EMBODIED,
        [step],
        "bench",
        "bench-0",
        {"task": "affordance"},
    )


def prompts_of(samples: list, image_processor: Any, style: str) -> list[tuple[list, Any]]:
    """(messages, coordinate map) of each sample, as the trainer's rollout builds them."""
    from navimaster_jax.data.prompts import policy_prompt

    return [policy_prompt(s, image_processor, style) for s in samples]


def bare_messages(messages: list) -> list:
    """The messages with each image part reduced to a bare ``{"type": "image"}`` marker (transformers' chat
    template and TRL take the image itself separately)."""
    return [
        {**m, "content": [{"type": "image"} if c["type"] == "image" else c for c in m["content"]]}
        for m in messages
    ]


def py_reward(
    text: str, sample: Any, scale: tuple[float, float], theta_d: float, lambdas: tuple[float, ...]
) -> float:
    """The dense reward of one response in plain Python: λ1·R_F + λ2·R_T + λ3·R_G (no depth gate, no target
    box): format when it parses, type when its action type is the sample's, grounding 1 − d/θd for a point
    within θd of the target's point inside the image (coordinates mapped back by ``scale``)."""
    from navimaster_jax.actions import ParseStatus, parse_response

    p = parse_response(text)
    if p.status != ParseStatus.OK:
        return 0.0
    r = lambdas[0]
    if p.action.type is not sample.action.type:
        return r
    r += lambdas[1]
    if p.action.point is not None and sample.action.point is not None:
        x, y = p.action.point[0] / scale[0], p.action.point[1] / scale[1]
        gx, gy = sample.action.point
        d = math.hypot(x - gx, y - gy)
        h, w = sample.image.shape[:2]
        if d < theta_d and 0 <= x < w and 0 <= y < h:
            r += lambdas[2] * (1 - d / theta_d)
    return r


def median_of(results: list[dict]) -> dict:
    """Per numeric field, the median over a side's subprocess runs; the peak RSS of each run is kept too."""
    out = {
        k: statistics.median(r[k] for r in results)
        for k, v in results[0].items()
        if isinstance(v, int | float) and not isinstance(v, bool)
    }
    out.update({k: v for k, v in results[0].items() if k not in out})
    out["peak_rss_mb_runs"] = [r["peak_rss_mb"] for r in results]
    return out


def paired_speedups(ours: list[dict], base: list[dict], key: str = "tokens_per_s") -> dict:
    """Per round, ours[key] / base[key] of the two processes run back to back, and their median.

    On this VM a process's speed swings by up to 2× minutes apart, and the two sides' medians over
    processes can fall in different phases; the ratio of adjacent processes shares the phase. Returns
    ``{"median": …, "runs": [...], "low": min, "high": max}``.
    """
    if len(ours) != len(base) or not ours:
        raise ValueError(
            f"paired_speedups needs one base run per run of ours, got {len(ours)} and {len(base)}"
        )
    runs = [o[key] / b[key] for o, b in zip(ours, base)]
    return {"median": statistics.median(runs), "runs": runs, "low": min(runs), "high": max(runs)}


def print_and_write(out: dict, path: str | None) -> None:
    """A bench's result: printed as indented JSON, and written to `path` (its folders made) when given."""
    print(json.dumps(out, indent=2))
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(out, f, indent=2)
