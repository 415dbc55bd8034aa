"""Trainer config validation (dotted-field errors, None not sentinels), the shipped trainer configs, the memory
plan, and input errors. Typos in every shipped config are covered by test_configs.py."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest
from toy import TOY_PARSER, write_toy_dataset

from navimaster_jax.data.pools import DataError
from navimaster_jax.train.config import TrainConfig, default_config, validate
from navimaster_jax.train.logger import steady_throughput
from navimaster_jax.train.loop import train_and_evaluate
from navimaster_jax.workflows import memory_plan as mp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(name: str, arg: str = ""):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "configs", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config(arg)


def test_defaults_validate_and_derive():
    t = validate(default_config())
    assert t.rollout.group_size == 5 and t.reward.theta_d == 200.0 and t.reward.lambdas == (0.1, 1.0, 1.0)
    assert t.updates_per_rollout == 1 and t.needs_reference and not t.recompute_old_logprobs
    assert t.objective.kl_clamp == 10.0 and t.data.ratio == (5.0, 5.0) and t.reward.theta_h == 1.0
    # Optional settings default to None (placeholders in the ConfigDict), never sentinel values.
    assert t.total_steps is None and t.data.total_samples is None and t.rollout.micro_batch_prompts is None
    assert t.rollout.sampler_dtype is None and t.sampler_dtype == t.dtype and t.mesh.data is None


def test_none_switches_off_and_sentinels_are_refused():
    c = default_config()
    c.reward.theta_h, c.objective.kl_clamp, c.optim.max_grad_norm = None, None, None
    c.checkpoint.every_steps, c.log.text_every_steps = None, None
    t = validate(c)
    assert t.reward.theta_h is None and t.objective.kl_clamp is None and t.optim.max_grad_norm is None
    assert t.checkpoint.every_steps is None and t.log.text_every_steps is None
    for field, old_sentinel in (
        ("reward.theta_h", -1.0),
        ("objective.kl_clamp", 0.0),
        ("optim.max_grad_norm", 0.0),
        ("checkpoint.every_steps", 0),
        ("total_steps", 0),
        ("mesh.data", -1),
    ):
        c = default_config()
        *parents, leaf = field.split(".")
        node = c
        for p in parents:
            node = node[p]
        node[leaf] = old_sentinel
        with pytest.raises(ValueError, match=rf"config\.{field}"):
            validate(c)


def test_config_round_trip_and_field_docs():
    """default_config() is the schema's defaults; every schema field carries a one-line doc."""
    import dataclasses

    from navimaster_jax import schema

    assert validate(schema.to_config_dict(validate(default_config()))) == validate(default_config())
    todo = [TrainConfig()]
    while todo:
        block = todo.pop()
        docs = schema.field_docs(type(block))
        for f in dataclasses.fields(block):
            assert docs.get(f.name), (
                f"{type(block).__name__}.{f.name} has no doc line in its Attributes section"
            )
            if dataclasses.is_dataclass(getattr(block, f.name)):
                todo.append(getattr(block, f.name))


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("rollout.group_size", 1, "config.rollout.group_size must be ≥ 2, got 1"),
        ("rollout.temperature", 0.0, "config.rollout.temperature must be > 0.0"),
        ("rollout.top_p", 1.5, "config.rollout.top_p must be ≤ 1.0"),
        ("rollout.old_logprobs", "guess", "config.rollout.old_logprobs must be one of"),
        ("reward.theta_d", 0.0, "config.reward.theta_d must be a finite number > 0"),
        ("reward.variant", "linear", "config.reward.variant='linear' is unknown"),
        ("advantage.mode", "batch", "config.advantage.mode='batch' is unknown"),
        ("objective.kl_estimator", "k4", "config.objective.kl_estimator='k4' is unknown"),
        ("objective.beta", -0.1, "config.objective.beta must be finite and ≥ 0"),
        ("optim.trainable", "vision", "config.optim.trainable must be one of"),
        ("optim.learning_rate", float("nan"), "config.optim.learning_rate must be a finite number"),
        ("rollout.group_size", "5", "config.rollout.group_size must be an integer, got '5'"),
        ("rollout.parser", "toy", "config.rollout.parser must be one of"),
        ("train.micro_batch_size", 7, "config.train.micro_batch_size must be a divisor of"),
        (
            "train.micro_batch_size",
            128,
            "config.train.micro_batch_size must be a multiple of rollout.group_size=5",
        ),
        ("rollout.prompts_per_rollout", 100, "config.rollout.prompts_per_rollout must be a multiple of"),
        ("data.mix_ratio", "5-5", "config.data.mix_ratio must be 'GUI:embodied' weights"),
        ("data.stages", "random", "config.data.stages must be one of"),
        ("data.prompt_buckets", (256, 512), "config.data.prompt_buckets must have a largest bucket ≥"),
        ("mesh.data", 0, "config.mesh.data must be ≥ 1"),
        ("dtype", "float16", "config.dtype must be one of"),
    ],
)
def test_bad_fields_are_named(field, value, message):
    c = default_config()
    node = c
    *parents, leaf = field.split(".")
    for p in parents:
        node = node[p]
    with node.ignore_type():
        node[leaf] = value
    with pytest.raises(ValueError) as e:
        validate(c)
    assert message in str(e.value)


def test_mesh_data_must_hold_whole_prompts():
    c = default_config()
    c.mesh.data = 4
    c.train.micro_batch_size = 10  # 2 prompts over 4 data shards
    with pytest.raises(
        ValueError, match=r"config.train.micro_batch_size must be G × a multiple of mesh.data=4"
    ):
        validate(c)


def test_shipped_configs():
    t = validate(load_config("navimaster_7b"))
    assert (t.rollout.group_size, t.rollout.temperature, t.optim.learning_rate) == (5, 1.0, 1e-6)
    assert t.optim.schedule == "linear" and t.optim.end_learning_rate == 0.0 and t.optim.weight_decay == 0.01
    assert t.objective.beta == 0.01 and t.objective.clip_eps_low == 0.2 and t.train.prompts_per_update == 128
    assert (t.data.max_prompt_length, t.rollout.max_new_tokens, t.data.total_samples) == (7000, 1024, 20000)
    assert t.dtype == "bfloat16" and t.updates_per_rollout == 1
    pub = validate(load_config("navimaster_7b", "public_layout"))
    assert pub.rollout.prompts_per_rollout == 512 and pub.updates_per_rollout == 4
    assert pub.recompute_old_logprobs
    tiny = validate(load_config("tiny"))
    assert tiny.rollout.parser == "answer" and tiny.data.prompt_buckets == (1024,)
    with pytest.raises(ValueError, match="unknown config argument 'fast'"):
        load_config("navimaster_7b", "fast")
    pairs = validate(load_config("navimaster_7b", "public_layout,reward.theta_d=100,reward.theta_h=None"))
    assert (
        pairs.reward.theta_d == 100.0
        and pairs.reward.theta_h is None
        and pairs.rollout.prompts_per_rollout == 512
    )


@pytest.mark.slow
def test_memory_plan_7b_from_shapes_only():
    import dataclasses

    t = validate(load_config("navimaster_7b"))
    plan = mp.memory_plan(t, 8, fused_attention=True)
    assert 8.2e9 < plan["num_params"] < 8.4e9  # Qwen2.5-VL-7B: 7.6 B text + 0.67 B vision
    # float32 master params over 8 devices, Adam moments twice that, gradient accumulator like params.
    assert plan["params"] == pytest.approx(plan["num_params"] * 4 / 8 / mp.GIB, rel=0.02)
    assert plan["optimizer"] == pytest.approx(2 * plan["params"], rel=1e-6)
    assert plan["total"] < 80
    no_kl = dataclasses.replace(t, objective=dataclasses.replace(t.objective, beta=0.0))
    assert mp.memory_plan(no_kl, 8, fused_attention=True)["reference"] == 0
    materialised = mp.memory_plan(t, 8)
    assert materialised["activations"] > plan["activations"]  # materialised attention scores
    # The packed layout (prompt once per group, attention per block) fits 80 GB even without a flash kernel:
    # with G = 5 separate 8024-token sequences the materialised scores alone were ≈ 50 GiB per device.
    assert materialised["total"] < 80


@pytest.mark.slow
def test_missing_model_dir_and_dataset(tmp_path):
    c = load_config("tiny")
    c.model_path = str(tmp_path / "nope")
    c.data.dataset_dirs = str(tmp_path / "data")
    with pytest.raises(FileNotFoundError, match=r"config.model_path: model directory not found: .*nope"):
        train_and_evaluate(c, str(tmp_path / "wd"))
    from navimaster_jax.models.standin import write_standin

    c.model_path = write_standin(str(tmp_path / "m"), preset="tiny")
    with pytest.raises(DataError, match=r"config.data.dataset_dirs: dataset directory not found: .*data"):
        train_and_evaluate(c, str(tmp_path / "wd"))
    c.data.dataset_dirs = ""
    with pytest.raises(DataError, match=r"config\.data\.dataset_dirs is empty"):
        train_and_evaluate(c, str(tmp_path / "wd"))


@pytest.mark.e2e
def test_cli_prints_one_line(tmp_path):
    cmd = [
        sys.executable,
        os.path.join(ROOT, "experiments", "grpo.py"),
        f"--config={os.path.join(ROOT, 'configs', 'tiny.py')}",
        f"--workdir={tmp_path / 'wd'}",
        f"--config.model_path={tmp_path / 'missing'}",
        "--config.rollout.group_size=2",
    ]
    r = subprocess.run(
        cmd, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu")
    )
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert (
        last.startswith("error: config.model_path: model directory not found") and "Traceback" not in r.stderr
    )
    # The stand-in workflow's config is refused by the GRPO-only entry point, pointing at its own.
    cmd = [
        sys.executable,
        os.path.join(ROOT, "experiments", "grpo.py"),
        f"--config={os.path.join(ROOT, 'configs', 'standin.py')}:tiny",
        f"--workdir={tmp_path / 'wd2'}",
    ]
    r = subprocess.run(
        cmd, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu")
    )
    assert r.returncode == 1 and "experiments/standin.py" in r.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "wd2").exists()


@pytest.mark.slow
def test_reference_only_with_kl(tmp_path):
    """β = 0: the reference policy is never built; β > 0: it is a separate copy (the state is donated)."""
    import jax

    from navimaster_jax.models.standin import write_standin
    from navimaster_jax.train.config import validate as _validate
    from navimaster_jax.train.loop import _Run

    model = write_standin(str(tmp_path / "m"), preset="tiny")
    data = write_toy_dataset(str(tmp_path / "d"), n_embodied=2, n_gui=1)
    for arg, has_ref in (("nokl", False), ("", True)):
        c = load_config("tiny", arg)
        c.model_path, c.data.dataset_dirs, c.rollout.parser = model, data, TOY_PARSER
        run = _Run(_validate(c), str(tmp_path / f"wd_{arg}"))
        try:
            assert (run.ref_params is not None) == has_ref
            if has_ref:
                for a, b in zip(jax.tree.leaves(run.ref_params), jax.tree.leaves(run.state.params)):
                    assert a.unsafe_buffer_pointer() != b.unsafe_buffer_pointer()
            assert run.total_steps == 2 and len(run.mixer) == 4  # 2 embodied + 1 GUI trajectory × 2 steps
        finally:
            run.logger.close()
            run.ckpt.close()


def test_steady_throughput_hand_case():
    """Rows as the loop logs them: 10 samples per rollout step of 2 optimizer steps; rollout steps start at
    t = 0, 5, 7, 9, 11 s. From the start of step 2 (t = 7) to the last start (t = 11): 20 samples in 4 s,
    4 optimizer steps (those of rollout steps 2 and 3) → 5 samples/s, 1 s per optimizer step."""
    starts = [0.0, 5.0, 7.0, 9.0, 11.0]
    rows = []
    for i, t in enumerate(starts):
        r = {"step": 2 * (i + 1), "perf/rollout_samples": 10.0}
        if i:
            r["perf/samples_per_s_end_to_end"] = 10.0 * i / t
        rows.append(r)
    rate, per_step = steady_throughput(rows, skip=2)
    assert rate == pytest.approx(5.0) and per_step == pytest.approx(1.0)
    with pytest.raises(ValueError, match="need ≥ 4 rows"):
        steady_throughput(rows[:3], skip=2)
    del rows[3]["perf/samples_per_s_end_to_end"]
    with pytest.raises(ValueError, match="metrics row 3 \\(step 8\\) lacks"):
        steady_throughput(rows, skip=2)
