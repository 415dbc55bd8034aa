"""LoRA (optim.trainable = "lora", models/lora.py, train/lora_state.py) on the tiny stand-in: a fresh adapter is
bit-identical to the base, the adapter forward equals the merged kernels, the HF export loads in transformers
with the same logits, the sampler's log-probs of its own tokens equal the adapter scorer's, the update trains
only the adapters (exact micro-batch accumulation), the trainer checkpoints adapters only and resumes exactly,
the 7B memory plan counts the adapters only, and bad configs name their field."""

from __future__ import annotations

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from batches import make_batch, norms_of, optim
from flax import nnx
from toy import tiny_assets

from navimaster_jax.models import lora
from navimaster_jax.models.loading import export_hf, load_pretrained
from navimaster_jax.models.policy import Policy
from navimaster_jax.models.sampling import prepare_prompts
from navimaster_jax.models.scoring import score_inputs
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import MeshConfig, OptimConfig, TrainConfig, default_config, validate
from navimaster_jax.train.lora_state import split_policy
from navimaster_jax.train.state import create_state, make_optimizer, path_str, trainable_mask
from navimaster_jax.train.update import Updater

LORA = lora.LoraConfig(rank=4, alpha=8.0, target_modules=(*lora.TEXT_TARGETS, "merger"))
G, T = 2, 6


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """The tiny stand-in and the toy dataset (tests/toy.py), shared by every test here."""
    return tiny_assets(tmp_path_factory.mktemp("lora_assets"))


@pytest.fixture(scope="module")
def tiny(assets):
    """(stand-in dir, the loaded policy, its prompts: one text-only row, one with an image)."""
    path = assets[0]
    policy = Policy.from_pretrained(path, buckets=(64,))
    img = np.random.default_rng(0).integers(0, 256, (84, 56, 3), dtype=np.uint8)
    msgs = [
        [{"role": "user", "content": "open the calculator app and type twelve"}],
        [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "where is wifi"}]}],
    ]
    return path, policy, prepare_prompts(policy.encode(msgs, [[], [img]]), policy.config)


@pytest.fixture(scope="module")
def weights(tiny):
    """The trainer's split (lora_state.split_policy) of the stand-in, and nonzero adapters for it."""
    _, policy, _ = tiny
    cfg = TrainConfig(dtype="float32", param_dtype="float32", optim=OptimConfig(trainable="lora", lora=LORA))
    mesh = shd.make_mesh(MeshConfig(data=1, fsdp=1, distributed="off"), jax.devices()[:1])
    w = split_policy(cfg, policy.graphdef, policy.model, mesh)
    keys = iter(jax.random.split(jax.random.PRNGKey(3), 2 * len(jax.tree.leaves(w.trained))))
    trained = jax.tree.map(lambda x: x + 0.2 * jax.random.normal(next(keys), x.shape, x.dtype), w.trained)
    w.mesh = mesh
    return w, trained


@pytest.fixture(scope="module")
def forward(tiny):
    """A jitted logits function of (graphdef) over the module's prompts: one compile per graph."""
    p = tiny[2]

    def make(graphdef):
        @jax.jit
        def logits(*states):
            model = nnx.merge(graphdef, *states)
            return model(p.input_ids, p.positions, p.attention_mask, model.visual(p.pixel_values, p.vision))[
                0
            ]

        return lambda *states: np.asarray(logits(*states))

    return make


@pytest.mark.slow
def test_fresh_adapters_leave_the_logits_bit_identical(tiny, weights, forward):
    _, policy, _ = tiny
    w, _ = weights
    leaves = {path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(w.trained)[0]}
    assert len({k.rsplit("/lora/", 1)[0] for k in leaves}) == 2 * 7 + 2  # 7 × 2 layers + the merger's two
    assert all(np.all(x == 0) for k, x in leaves.items() if k.endswith("lora/b"))
    base = forward(policy.graphdef)(policy.state)
    adapted = forward(w.graphdef)(w.frozen, w.trained)
    assert base.tobytes() == adapted.tobytes()
    # The memory plan's shapes-only count (lora.adapter_shapes) is the attached adapters' tree.
    attached = {path_str(p): x.shape for p, x in jax.tree_util.tree_flatten_with_path(w.trained)[0]}
    assert lora.adapter_shapes(policy.state, LORA) == attached


@pytest.mark.slow
def test_adapter_forward_equals_the_merged_kernels(tiny, weights, forward):
    _, policy, _ = tiny
    w, trained = weights
    adapted_model = nnx.merge(w.graphdef, w.frozen, trained)
    merged = lora.merged(adapted_model)
    assert not lora.adapted(merged) and lora.adapted(adapted_model)  # a copy: the original keeps its adapters
    base = forward(policy.graphdef)(policy.state)
    got = forward(w.graphdef)(w.frozen, trained)
    want = forward(policy.graphdef)(nnx.state(merged))
    assert np.abs(got - base).max() > 0.05 * np.abs(base).max()  # the adapters do change the policy
    assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()  # float32 rounding of x A B vs x (A B)
    # The trainer's sampler weights (one jit) are the same merged kernels; so are the fused decode weights of
    # an adapted layer (Dense.weight).
    full = w.full(trained, jnp.float32)
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(nnx.state(merged))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    layer, plain = adapted_model.language_model.layers[1], merged.language_model.layers[1]
    np.testing.assert_allclose(layer.self_attn.fused_qkv()[0], plain.self_attn.fused_qkv()[0], rtol=1e-6)
    np.testing.assert_allclose(layer.mlp.fused_gate_up(), plain.mlp.fused_gate_up(), rtol=1e-6)


@pytest.mark.slow
def test_hf_export_is_merged_and_transformers_gives_the_same_logits(tiny, weights, forward, tmp_path):
    import torch
    from safetensors.numpy import load_file
    from transformers import Qwen2_5_VLForConditionalGeneration

    path, policy, p = tiny
    w, trained = weights
    out = export_hf(nnx.merge(w.graphdef, w.frozen, trained), policy.config, tmp_path / "hf", source_dir=path)
    new, old = load_file(out / "model.safetensors"), load_file(os.path.join(path, "model.safetensors"))
    assert set(new) == set(old)  # full HF weights, no adapter tensors
    changed = {k for k in new if not np.array_equal(new[k], old[k])}
    assert len(changed) == 2 * 7 + 2 and all(k.endswith(".weight") for k in changed)
    reloaded, _ = load_pretrained(out)
    for a, b in zip(jax.tree.leaves(nnx.state(reloaded)), jax.tree.leaves(w.full(trained, jnp.float32))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # exactly W + A B · α / r
    hf = Qwen2_5_VLForConditionalGeneration.from_pretrained(out).eval()
    ids = np.asarray(p.input_ids, np.int64)
    with torch.no_grad():
        ref = hf(
            input_ids=torch.from_numpy(ids),
            attention_mask=torch.from_numpy(np.asarray(p.attention_mask, np.int64)),
            pixel_values=torch.from_numpy(np.asarray(p.pixel_values)),
            image_grid_thw=torch.from_numpy(np.asarray(p.grid_thw, np.int64)),
            mm_token_type_ids=torch.from_numpy((ids == policy.config.image_token_id).astype(np.int64)),
        ).logits.numpy()
    ours = forward(w.graphdef)(w.frozen, trained)  # the factorised adapters, not the merged kernels
    valid = np.asarray(p.attention_mask, bool)
    assert np.abs(ours[valid] - ref[valid]).max() <= 1e-4 * np.abs(ref[valid]).max()


@pytest.fixture(scope="module")
def updater(weights):
    """The trainer's Updater over the adapters (laid out as the loop does), and their initial TrainState."""
    w, _ = weights
    mask = trainable_mask(w.trained, "lora")
    tx, _ = make_optimizer(optim(trainable="lora"), mask, 10)
    state = create_state(jax.tree.map(jnp.array, w.trained), tx, seed=0)
    sharding = shd.state_shardings(state, w.mesh)
    up = Updater(w.graphdef, tx, ObjectiveConfig(beta=0.01), mask, state_sharding=sharding, frozen=w.frozen)
    return up, shd.put_tree(state, sharding)


@pytest.mark.slow
def test_sampler_logprobs_equal_the_adapter_scorer(tiny, weights, updater):
    """π_old from the sampler (merged kernels, KV cache, fused projections) = the scorer's (A and B apart)."""
    _, policy, p = tiny
    w, trained = weights
    out = policy.sampler.generate(
        w.full(trained, jnp.float32), p, group_size=G, max_new_tokens=T, temperature=1.0, seed=7
    )
    lp = np.asarray(updater[0].score(trained, score_inputs(p, out.tokens, out.mask))).reshape(
        out.tokens.shape
    )
    live = out.mask > 0
    assert live.sum() > 4
    np.testing.assert_allclose(lp[live], out.logprobs[live], atol=1e-5)
    base_lp = np.asarray(updater[0].score(w.trained, score_inputs(p, out.tokens, out.mask)))
    assert np.abs(base_lp.reshape(lp.shape)[live] - lp[live]).max() > 1e-3  # the adapters are in the scorer


@pytest.mark.slow
def test_update_trains_the_adapters_only_with_exact_accumulation(tiny, weights, updater):
    _, policy, _ = tiny
    w, _ = weights
    up, state = updater
    full_mask = trainable_mask(nnx.state(nnx.merge(w.graphdef, w.frozen, w.trained)), "lora")
    trained_paths = [path_str(p) for p, m in jax.tree_util.tree_flatten_with_path(full_mask)[0] if m]
    assert len(trained_paths) == len(jax.tree.leaves(w.trained))
    assert all(s.endswith(("lora/a", "lora/b")) for s in trained_paths)
    frozen_before = [np.asarray(x).tobytes() for x in jax.tree.leaves(w.frozen)]
    whole = make_batch(policy.config, [0, 1])
    halves = [_only(whole, 0), _only(whole, 1)]
    norms = jnp.asarray(norms_of([whole]))
    key = (state.rng, state.step, 0)
    acc_w = up._grad(state.params, up.zeros_like_acc(state.params), whole, norms, up.frozen, key)
    acc_s = up.zeros_like_acc(state.params)
    for b in halves:
        acc_s = up._grad(state.params, acc_s, b, norms, up.frozen, key)
    assert jax.tree.structure(acc_w["grads"]) == jax.tree.structure(w.trained)  # adapter-sized gradients
    for a, b in zip(jax.tree.leaves(acc_s["grads"]), jax.tree.leaves(acc_w["grads"])):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-7)
    # Adam moments for the adapters only: the optimizer state's arrays are the adapters' shapes, twice.
    sizes = [x.size for x in jax.tree.leaves(state.opt_state) if np.ndim(x)]
    assert sum(sizes) == 2 * sum(x.size for x in jax.tree.leaves(w.trained))
    before = jax.tree.map(np.asarray, state.params)
    for _ in range(2):
        state, m = up.step(state, halves, norms_of(halves))
        assert int(m["finite"]) == 1
    moved = [
        not np.array_equal(np.asarray(a), b)
        for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(before))
    ]
    assert all(moved)  # every A and B trained (B from zero)
    assert [np.asarray(x).tobytes() for x in jax.tree.leaves(w.frozen)] == frozen_before
    assert up.trace_counts["grad"] == 1 and up.trace_counts["apply"] == 1


def _only(batch, keep: int):
    """The batch with every prompt's responses masked out except prompt `keep` (same shapes: one compile)."""
    m = np.zeros_like(np.asarray(batch.score.mask))
    m[keep] = np.asarray(batch.score.mask)[keep]
    return batch._replace(score=batch.score._replace(mask=m))


def test_dropout_acts_only_with_a_key():
    cfg = lora.LoraConfig(rank=2, alpha=2.0, dropout=0.5)
    module = lora.LoRA(8, 3, cfg, dtype=jnp.float32, rngs=nnx.Rngs(0))
    module.b.set_value(jnp.ones((2, 3)))
    x = jnp.arange(1.0, 17.0).reshape(2, 8)
    plain = module(x)
    np.testing.assert_allclose(plain, x @ module.a[...] @ module.b[...] * 1.0, rtol=1e-6)
    key = jax.random.PRNGKey(4)
    module.key = lora.DropoutKey(key)
    dropped = module(x)
    keep = jax.random.bernoulli(key, 0.5, x.shape)
    np.testing.assert_allclose(dropped, jnp.where(keep, 2 * x, 0) @ module.a[...] @ module.b[...], rtol=1e-6)
    assert not np.allclose(dropped, plain)
    np.testing.assert_array_equal(module(x), dropped)  # the same key drops the same units
    k0 = lora.dropout_key(jax.random.PRNGKey(0), jnp.asarray(3), 1)
    assert not np.array_equal(k0, lora.dropout_key(jax.random.PRNGKey(0), jnp.asarray(3), 0))


def _lora_config(**lora_fields):
    c = default_config()
    c.optim.trainable = "lora"
    for k, v in lora_fields.items():
        c.optim.lora[k] = v
    return c


def test_bad_configs_name_the_field():
    ok = validate(_lora_config(rank=8, target_modules=("q_proj", "v_proj")))
    assert ok.optim.lora.rank == 8 and ok.optim.lora.target_modules == ("q_proj", "v_proj")
    for fields, match in [
        ({"rank": 0}, r"config\.optim\.lora\.rank must be an integer ≥ 1, got 0"),
        ({"rank": -2}, r"config\.optim\.lora\.rank must be"),
        ({"alpha": 0.0}, r"config\.optim\.lora\.alpha must be a finite number > 0"),
        ({"dropout": 1.0}, r"config\.optim\.lora\.dropout must be in \[0, 1\)"),
        (
            {"target_modules": ("q_proj", "qproj")},
            r"config\.optim\.lora\.target_modules names an unknown module 'qproj'; did you mean 'q_proj'\?",
        ),
        ({"target_modules": ()}, r"config\.optim\.lora\.target_modules must name at least one"),
        (
            {"target_modules": ("o_proj", "o_proj")},
            r"config\.optim\.lora\.target_modules names a module twice",
        ),
    ]:
        with pytest.raises(ValueError, match=match):
            validate(_lora_config(**fields))
    # LoRA fields set while the trainable mode is not lora: adapters that would silently not exist.
    for key, value in [("rank", 8), ("alpha", 4.0), ("dropout", 0.1), ("target_modules", ("q_proj",))]:
        c = default_config()
        c.optim.trainable = "language_only"
        c.optim.lora[key] = value
        with pytest.raises(
            ValueError, match=rf"config\.optim\.lora\.{key} is set to .* but trainable='language_only'"
        ):
            validate(c)
    with pytest.raises(ValueError, match=r"^rank must be"):
        lora.LoraConfig(rank=0)


# Qwen2.5-VL-7B's decoder: D = 3584, F = 18944, 28 heads of 128 (q, o: D×D), 4 KV heads (k, v: D×512).
_D, _F, _KV, _LAYERS, _R = 3584, 18944, 512, 28, 16


@pytest.mark.slow
def test_lora_memory_plan_counts_the_adapters_only():
    from navimaster_jax.workflows import memory_plan as mp

    def plan(trainable: str, devices: int):
        c = validate(_seven_b(trainable, fsdp=devices))
        return mp.memory_plan(c, devices, fused_attention=True)

    # Hand count of the r = 16 adapters on q, k, v, o, gate, up, down: A (in, r) + B (r, out) per layer.
    ab = dict(q=(_D, _D), k=(_D, _KV), v=(_D, _KV), o=(_D, _D), gate=(_D, _F), up=(_D, _F), down=(_F, _D))
    n = _LAYERS * sum(_R * (i + o) for i, o in ab.values())
    assert n == 40_370_176
    one, full_one = plan("lora", 1), plan("full", 1)
    assert one["num_trained"] == n and one["num_params"] == full_one["num_params"]
    assert one["grads"] == pytest.approx(4 * n / mp.GIB, rel=1e-9)  # float32 accumulator
    assert one["optimizer"] == pytest.approx(2 * 4 * n / mp.GIB, rel=1e-9)  # two float32 Adam moments
    assert one["reference"] == pytest.approx(2 * n / mp.GIB, rel=1e-9)  # bf16 initial adapters (B = 0)
    # The frozen base in bf16 plus the adapters' float32 masters; full fine-tuning keeps float32 masters.
    assert one["params"] == pytest.approx(full_one["params"] / 2 + 4 * n / mp.GIB, rel=1e-9)
    assert one["grads"] < 0.01 * full_one["grads"] and one["optimizer"] < 0.01 * full_one["optimizer"]
    assert one["total"] < 80 < full_one["total"]  # LoRA fits one 80 GB device (one prompt per micro-batch)
    eight, full_eight = plan("lora", 8), plan("full", 8)
    # fsdp = 8: every A and B splits 8 ways except k's and v's B (16 × 512 < sharding.MIN_SHARD_ELEMENTS).
    small = _LAYERS * 2 * _R * _KV
    assert eight["grads"] == pytest.approx(4 * ((n - small) / 8 + small) / mp.GIB, rel=1e-9)
    assert eight["optimizer"] == pytest.approx(2 * eight["grads"], rel=1e-9)
    assert eight["grads"] < 0.01 * full_eight["grads"] and eight["total"] < full_eight["total"]


def _seven_b(trainable: str, fsdp: int):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "cfg_7b", os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs", "navimaster_7b.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    c = mod.get_config("")
    c.optim.trainable, c.mesh.fsdp = trainable, fsdp
    c.train.micro_batch_size, c.rollout.micro_batch_prompts = 5 * fsdp, 4 * fsdp  # one prompt per device
    return c


@pytest.mark.e2e
def test_trainer_checkpoints_adapters_only_resumes_exactly_and_exports_merged(assets, tmp_path):
    import orbax.checkpoint as ocp
    from safetensors.numpy import load_file
    from toy import tiny_config

    from navimaster_jax.train.checkpoint import export_checkpoint
    from navimaster_jax.train.logger import read_metrics
    from navimaster_jax.train.loop import train_and_evaluate

    over = {
        "optim.trainable": "lora",
        "optim.learning_rate": 1e-2,
        "optim.lora.rank": 4,
        "optim.lora.dropout": 0.1,  # exact resume also checks that the dropout keys are a function of the step
        "optim.lora.target_modules": ("q_proj", "v_proj", "down_proj", "merger"),
        "train.remat": True,  # dropout keys through the rematerialised layers
    }
    run_a = tmp_path / "a"
    out_a = train_and_evaluate(tiny_config(*assets, steps=2, **over), run_a)
    assert out_a["step"] == 2

    # The checkpoint's arrays are the adapters (and their Adam moments) only.
    manager = ocp.CheckpointManager(run_a / "checkpoints", item_names=("state", "meta"))
    saved = manager.restore(2, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    manager.close()
    params = jax.tree_util.tree_flatten_with_path(saved["params"])[0]
    assert len(params) == 2 * (2 * 3 + 2)  # (q, v, down) × 2 layers + the merger's two, A and B each
    assert all("/lora/" in path_str(p) for p, _ in params)
    shapes = sorted(np.shape(x) for _, x in params)
    assert sorted(np.shape(x) for x in jax.tree.leaves(saved["opt_state"]) if np.ndim(x)) == sorted(
        2 * shapes
    )

    # Resume from the step-1 checkpoint in a fresh workdir (the base re-read from model_path): exact.
    run_b = tmp_path / "b"
    (run_b / "checkpoints").mkdir(parents=True)
    shutil.copytree(run_a / "checkpoints" / "1", run_b / "checkpoints" / "1")
    shutil.copyfile(run_a / "metrics.jsonl", run_b / "metrics.jsonl")
    out_b = train_and_evaluate(tiny_config(*assets, steps=2, **over), run_b)
    assert out_b["step"] == 2
    strip = [
        {k: v for k, v in r.items() if not k.startswith(("time/", "perf/"))} for r in read_metrics(run_b)
    ]
    assert strip == [
        {k: v for k, v in r.items() if not k.startswith(("time/", "perf/"))} for r in read_metrics(run_a)
    ]
    a, b = (
        load_file(os.path.join(out_a["export_dir"], "model.safetensors")),
        load_file(os.path.join(out_b["export_dir"], "model.safetensors")),
    )
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)

    # The export is the merged policy: targeted kernels moved, every other tensor is the base's, bit for bit.
    base = load_file(os.path.join(assets[0], "model.safetensors"))
    assert set(a) == set(base)
    moved = {k for k in a if not np.array_equal(a[k], base[k])}
    targets = ("q_proj.weight", "v_proj.weight", "down_proj.weight")
    text = {k for k in a if k.endswith(targets) and "visual" not in k}
    assert moved == text | {"visual.merger.mlp.0.weight", "visual.merger.mlp.2.weight"}
    # export_checkpoint attaches config.json's adapters to the base and merges them the same way.
    hf = load_file(os.path.join(export_checkpoint(run_a, tmp_path / "ckpt_hf"), "model.safetensors"))
    for k in a:
        np.testing.assert_allclose(hf[k], a[k], rtol=1e-6, atol=1e-7, err_msg=k)
    assert json.loads((run_a / "config.json").read_text())["optim"]["lora"]["rank"] == 4
