"""Sharding rules, and one update step (full, and LoRA) on an 8-device CPU mesh equal to the same step on one device."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import MeshConfig

TESTS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(TESTS)


def test_param_spec_rules():
    big = shd.MIN_SHARD_ELEMENTS
    assert shd.param_spec("language_model/embed_tokens", (152064, 3584), 8) == P("fsdp", None)
    assert shd.param_spec("lm_head/kernel", (3584, 152064), 8) == P(None, "fsdp")
    # Largest divisible dim; ties go to the first.
    assert shd.param_spec("x/kernel", (3584, 18944), 8) == P(None, "fsdp")
    assert shd.param_spec("x/kernel", (18944, 3584), 8) == P("fsdp", None)
    assert shd.param_spec("x/kernel", (1176, 1280), 8) == P(None, "fsdp")
    # 5 × big: only the second dim divides by 4.
    assert shd.param_spec("x/kernel", (5, big), 4) == P(None, "fsdp")
    assert shd.param_spec("x/kernel", (big + 1, 3), 2) == P()  # nothing divides
    assert shd.param_spec("norm/weight", (3584,), 8) == P()  # small tensors are replicated
    assert shd.param_spec("x/kernel", (4096, 4096), 1) == P()
    # LoRA adapters split their layer's side, never the rank (16 divides by 8 too).
    assert shd.param_spec("l/0/mlp/down_proj/lora/a", (18944, 16), 8) == P("fsdp", None)
    assert shd.param_spec("l/0/mlp/gate_proj/lora/b", (16, 18944), 8) == P(None, "fsdp")
    assert shd.param_spec("l/0/self_attn/k_proj/lora/b", (16, 512), 8) == P()  # small: replicated


def test_make_mesh_errors():
    import jax

    n = len(jax.devices())
    mesh = shd.make_mesh(MeshConfig(data=None, fsdp=1, distributed="off"))
    assert mesh.shape == {"data": n, "fsdp": 1}
    with pytest.raises(ValueError, match=r"config.mesh.data × config.mesh.fsdp"):
        shd.make_mesh(MeshConfig(data=n + 1, fsdp=1, distributed="off"))
    assert not shd.maybe_initialize_distributed("off")


SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np, optax
from flax import nnx
sys.path.insert(0, TESTS)
from batches import make_batch, norms_of
from navimaster_jax.models import load_pretrained
from navimaster_jax.models.standin import write_standin
from navimaster_jax.objective import ObjectiveConfig
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import MeshConfig
from navimaster_jax.train.loop import put_batch
from navimaster_jax.train.state import create_state, trainable_mask
from navimaster_jax.train.update import Updater

assert len(jax.devices()) == 8
shd.MIN_SHARD_ELEMENTS = 512  # shard the tiny model's matrices too
m, cfg = load_pretrained(write_standin(OUT + "/m", preset="tiny", seed=2))
graphdef, params = nnx.split(m)
mask = trainable_mask(params, "full")
# Plain SGD: Adam's first step (≈ lr·g/|g|) would blow reduction-order noise of near-zero gradients up to
# lr-sized differences; with SGD the updated params compare the gradients themselves.
tx = optax.sgd(1.0)
# Two micro-batches of 8 prompts (one per device on the 8-device mesh), each prompt with an image.
batches = [make_batch(cfg, list(range(8)), seed=3), make_batch(cfg, list(range(8)), seed=4)]
results = {}
for name, devices, mesh_cfg in [("one", jax.devices()[:1], MeshConfig(data=1, fsdp=1, distributed="off")),
                                ("eight", jax.devices(), MeshConfig(data=2, fsdp=4, distributed="off"))]:
    mesh = shd.make_mesh(mesh_cfg, devices)
    state = create_state(jax.tree.map(jnp.array, params), tx, seed=0)
    sharding = shd.state_shardings(state, mesh)
    state = jax.device_put(state, sharding)
    up = Updater(graphdef, tx, ObjectiveConfig(beta=0.01), mask, state_sharding=sharding)
    state, metrics = up.step(state, [put_batch(b, mesh) for b in batches], norms_of(batches))
    results[name] = dict(
        loss=float(metrics["loss"]), grad_norm=float(metrics["grad_norm"]),
        sharded=sum(1 for x in jax.tree.leaves(state.params) if x.sharding.spec != jax.sharding.PartitionSpec()),
        devices=len({d for x in jax.tree.leaves(state.params) for d in x.devices()}),
        params=[np.asarray(x).tolist() for x in jax.tree.leaves(state.params)])
# LoRA: the adapters (the whole state) sharded by their rules and the frozen base beside it; the same step
# on one and eight devices, and the sampler's merged weights laid out like the base.
from navimaster_jax.models.lora import LoraConfig
from navimaster_jax.train.config import OptimConfig, TrainConfig
from navimaster_jax.train.lora_state import split_policy
lora_run = TrainConfig(dtype="float32", param_dtype="float32",
                       optim=OptimConfig(trainable="lora", lora=LoraConfig(rank=8)))
for name, devices, mesh_cfg in [("one", jax.devices()[:1], MeshConfig(data=1, fsdp=1, distributed="off")),
                                ("eight", jax.devices(), MeshConfig(data=2, fsdp=4, distributed="off"))]:
    mesh = shd.make_mesh(mesh_cfg, devices)
    w = split_policy(lora_run, graphdef, m, mesh)
    state = create_state(jax.tree.map(lambda x: x + 0.05, w.trained), tx, seed=0)  # B ≠ 0: A gets gradients
    sharding = shd.state_shardings(state, mesh)
    state = jax.device_put(state, sharding)
    up = Updater(w.graphdef, tx, ObjectiveConfig(beta=0.01), trainable_mask(state.params, "lora"),
                 state_sharding=sharding, frozen=w.frozen)
    state, metrics = up.step(state, [put_batch(b, mesh) for b in batches], norms_of(batches))
    merged = w.full(state.params, jnp.float32)
    results[name]["lora"] = dict(
        loss=float(metrics["loss"]), grad_norm=float(metrics["grad_norm"]),
        sharded=sum(1 for x in jax.tree.leaves(state.params) if x.sharding.spec != jax.sharding.PartitionSpec()),
        merged_layout=all(a.sharding == b.sharding for a, b in zip(jax.tree.leaves(merged), jax.tree.leaves(w.frozen))),
        params=[np.asarray(x).tolist() for x in jax.tree.leaves(state.params)],
        merged=[np.asarray(x).tolist() for x in jax.tree.leaves(merged)])
# Rollouts: the sampler splits its prompts over the mesh and decodes the same tokens as on one device.
from navimaster_jax.models.sampling import PrefillInputs, Sampler
from navimaster_jax.models.positions import get_rope_index
rng = np.random.default_rng(5)
ids = rng.integers(10, 900, (8, 12)).astype(np.int32)
amask = np.ones((8, 12), np.int32)
amask[2, :3] = 0
pos, deltas = get_rope_index(ids, image_token_id=cfg.image_token_id, video_token_id=cfg.video_token_id,
                             attention_mask=amask, spatial_merge_size=2)
inputs = PrefillInputs(input_ids=ids, positions=np.asarray(pos, np.int32), attention_mask=amask,
                       n_valid=amask.sum(1).astype(np.int32), rope_deltas=np.asarray(deltas).reshape(-1).astype(np.int32),
                       pixel_values=None, vision=None, grid_thw=np.zeros((0, 3), np.int64),
                       images_per_prompt=np.zeros(8, np.int64), image_rows=np.zeros(8, np.int64))
for name, devices in [("one", jax.devices()[:1]), ("eight", jax.devices())]:
    mesh = shd.make_mesh(MeshConfig(data=None, fsdp=1, distributed="off"), devices)
    place = lambda x, axis: jax.device_put(x, shd.batch_sharding(mesh, np.ndim(x), axis))
    sampler = Sampler(graphdef, cfg, [5], 0, batch_placement=place, num_shards=shd.num_batch_shards(mesh))
    st = jax.device_put(params, shd.replicated(mesh))
    out = sampler.generate(st, inputs, group_size=2, max_new_tokens=6, greedy=True)
    samp = sampler.generate(st, inputs, group_size=2, max_new_tokens=6, temperature=1.0, seed=3)
    results[name]["rollout"] = dict(tokens=out.tokens.tolist(), logp=out.logprobs.tolist(),
                                    sampled=samp.tokens.tolist(), split=sampler.prefill_split)
json.dump(results, open(OUT + "/result.json", "w"))
"""


@pytest.mark.slow
def test_eight_device_step_equals_one_device(tmp_path):
    script = f"TESTS = {TESTS!r}\nOUT = {str(tmp_path)!r}\n" + SCRIPT
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    r = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.load(open(tmp_path / "result.json"))
    one, eight = res["one"], res["eight"]
    # The params really are sharded (and the state keeps its layout through the donated update).
    assert eight["sharded"] > 10 and one["sharded"] == 0 and eight["devices"] == 8
    assert eight["loss"] == pytest.approx(one["loss"], rel=1e-5, abs=1e-7)
    assert eight["grad_norm"] == pytest.approx(one["grad_norm"], rel=1e-4)
    for a, b in zip(eight["params"], one["params"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    # LoRA: the adapters sharded too, the same step, and merged sampler weights laid out like the base.
    l1, l8 = one["lora"], eight["lora"]
    assert l8["sharded"] > 10 and l1["sharded"] == 0 and l8["merged_layout"] and l1["merged_layout"]
    assert l8["loss"] == pytest.approx(l1["loss"], rel=1e-5, abs=1e-7)
    assert l8["grad_norm"] == pytest.approx(l1["grad_norm"], rel=1e-4)
    for a, b in zip(l8["params"] + l8["merged"], l1["params"] + l1["merged"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # Rollouts split over the 8 devices (one prompt each), with the single device's greedy tokens and
    # log-probs, and the same sampled tokens for the same seed.
    r1, r8 = one["rollout"], eight["rollout"]
    assert r8["split"] == [True, True] and r1["split"] == [False, False]
    assert r8["tokens"] == r1["tokens"] and r8["sampled"] == r1["sampled"]
    np.testing.assert_allclose(np.asarray(r8["logp"]), np.asarray(r1["logp"]), rtol=1e-4, atol=1e-5)
