"""Per-device memory plan of a GRPO config, from shapes only (`jax.eval_shape`: nothing is allocated).

Counts, per device of a (data, fsdp) mesh with the sharding rules of sharding.py:
  params      master params (config.param_dtype), sharded by the param rules;
  compute     one compute-dtype copy of the params (config.dtype) when it differs from the master dtype
              (the cast inside the loss; XLA frees it layer by layer only in the best case, counted whole);
  reference   π_ref in the compute dtype (0 when β = 0);
  grads       the float32 gradient accumulator;
  optimizer   the Adam moments of the trainable leaves;
  activations one micro-batch's decoder activations in the trainer's packed layout (models/scoring.py:
              a row = the prompt once + its G responses, N = P·(L + G·T) tokens for P prompts): with
              remat, each layer's input (N × D) is kept plus one layer's working set recomputed in the
              backward pass; without remat every layer's working set is kept. Working set per layer ≈
              N·(6·D + 3·I)·bytes + the attention scores of the blocks that are computed,
              P·H·(L² + G·T·(L + T))·(4 + 2) bytes (float32 scores, compute-dtype probabilities), unless
              `fused_attention`; the chunked vocabulary projection adds chunk·V·4 bytes per sequence.
  kv_cache    the sampler's cache for one rollout micro-batch: prefix (B, L) + suffix (B·G, T) slots.

With optim.trainable = "lora" (train/lora_state.py) the trained leaves are the adapters: params = the frozen
base in the compute dtype + the adapters' masters; compute = the sampler's merged copy of the whole model
(W + A B · α / r, sampler dtype; the loss casts only the adapters); reference = a compute copy of the
initial adapters (the base is shared); grads and optimizer count the adapters only.

It is an estimate for planning (which knobs make 7B fit 80 GB), not a measurement.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from navimaster_jax.models import lora
from navimaster_jax.models.config import ModelConfig, from_hf_dict
from navimaster_jax.models.qwen2_5_vl import QwenVL
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.train.state import trainable_mask

#: Qwen2.5-VL-7B-Instruct's config.json (flat hub layout; facts in reference/qwen2_5_vl.md §1).
QWEN2_5_VL_7B = {
    "model_type": "qwen2_5_vl", "vocab_size": 152064, "hidden_size": 3584, "intermediate_size": 18944,
    "num_hidden_layers": 28, "num_attention_heads": 28, "num_key_value_heads": 4, "rms_norm_eps": 1e-6,
    "rope_theta": 1000000.0, "max_position_embeddings": 128000, "tie_word_embeddings": False,
    "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}, "hidden_act": "silu",
    "image_token_id": 151655, "video_token_id": 151656, "vision_start_token_id": 151652,
    "vision_end_token_id": 151653,
    "vision_config": {"depth": 32, "hidden_size": 1280, "num_heads": 16, "intermediate_size": 3420,
                      "out_hidden_size": 3584, "patch_size": 14, "temporal_patch_size": 2, "spatial_merge_size": 2,
                      "window_size": 112, "fullatt_block_indexes": [7, 15, 23, 31], "in_chans": 3,
                      "hidden_act": "silu", "tokens_per_second": 2},
}  # fmt: skip

GIB = 1024**3
_BYTES = {"float32": 4, "bfloat16": 2}


def _per_device_bytes(tree: Any, specs: Any, mesh_shape: dict[str, int], itemsize: int | None = None) -> int:
    total = 0
    spec_leaves = jax.tree.leaves(specs, is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec))
    for leaf, spec in zip(jax.tree.leaves(tree), spec_leaves):
        n = int(np.prod(leaf.shape, dtype=np.int64))
        div = int(np.prod([mesh_shape[a] for a in spec if a is not None], dtype=np.int64)) if spec else 1
        total += n * (itemsize or leaf.dtype.itemsize) // div
    return total


@functools.lru_cache(maxsize=4)
def _abstract_params(mc: ModelConfig) -> Any:
    """ShapeDtypeStructs of the model's params (eval_shape: nothing allocated); cached per architecture."""
    return nnx.state(nnx.eval_shape(lambda: QwenVL(mc, dtype=jnp.float32, rngs=nnx.Rngs(0))))


def _abstract_adapters(params: Any, config: lora.LoraConfig) -> dict[str, jax.ShapeDtypeStruct]:
    """ShapeDtypeStructs of the LoRA adapters that `config` attaches (lora.adapter_shapes), by path."""
    return {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in lora.adapter_shapes(params, config).items()}


def memory_plan(
    config: TrainConfig,
    num_devices: int,
    model_config: ModelConfig | None = None,
    *,
    fused_attention: bool = False,
) -> dict[str, float]:
    """GiB per device of each memory item (module docstring) and their sum.

    Args:
      config: the validated run config.
      num_devices: devices of the mesh (data × fsdp, data = -1 resolved against it).
      model_config: the architecture; default Qwen2.5-VL-7B.
      fused_attention: attention that never materialises the scores (a flash kernel); False counts them,
        as models/text.py's attention (jax.nn.dot_product_attention, implementation "xla") does.

    Returns:
      {"params", "compute", "reference", "grads", "optimizer", "activations", "kv_cache", "total"} in GiB,
      plus "num_params" (the model's), "num_trained" (the adapters' with LoRA) and the mesh sizes.
    """
    mc = model_config or from_hf_dict(QWEN2_5_VL_7B)
    fsdp = config.mesh.fsdp
    data = num_devices // fsdp if config.mesh.data is None else config.mesh.data
    if data * fsdp != num_devices:
        raise ValueError(f"config.mesh data×fsdp = {data}×{fsdp} ≠ {num_devices} devices")
    params = _abstract_params(mc)
    mesh_shape = {shd.DATA: data, shd.FSDP: fsdp}
    p_bytes, c_bytes = _BYTES[config.param_dtype], _BYTES[config.dtype]
    if config.optim.trainable == "lora":
        out, trained = _lora_items(config, params, mesh_shape)
    else:
        trained = params
        specs = _specs(params, fsdp)
        nbytes = functools.partial(_per_device_bytes, params, specs, mesh_shape)
        mask = trainable_mask(params, config.optim.trainable)
        trainable = jax.tree.map(lambda x, m: x if m else jax.ShapeDtypeStruct((0,), x.dtype), params, mask)
        out = {
            "params": nbytes(p_bytes),
            "compute": 0 if config.param_dtype == config.dtype else nbytes(c_bytes),
            "reference": nbytes(c_bytes) if config.needs_reference else 0,
            "grads": nbytes(4),
            "optimizer": 2 * _per_device_bytes(trainable, specs, mesh_shape, p_bytes),
        }
    t = mc.text
    seqs = config.train.micro_batch_size // (data * fsdp) or 1  # sequences per device per micro-batch
    g = config.rollout.group_size
    prompts_mb = max(
        seqs // g, 1
    )  # whole prompts per device per micro-batch (micro-batches are whole prompts)
    length, t_new = config.data.max_prompt_length, config.rollout.max_new_tokens
    d, inter, v = t.hidden_size, t.intermediate_size, t.vocab_size
    # The packed layout (models/scoring.py): a row is the prompt once + its G responses, attention per block.
    tokens = prompts_mb * (length + g * t_new)
    score_entries = prompts_mb * t.num_heads * (length * length + g * t_new * (length + t_new))
    scores = 0 if fused_attention else score_entries * (4 + c_bytes)  # f32 logits + probs
    layer_ws = tokens * (6 * d + 3 * inter) * c_bytes + scores
    kept = tokens * d * c_bytes * t.num_layers if config.train.remat else layer_ws * t.num_layers
    out["activations"] = kept + layer_ws + seqs * 256 * v * 4
    prompts = max(config.rollout.micro_batch_prompts or config.rollout.prompts_per_rollout, 1)
    prompts_dev = max(prompts // (data * fsdp), 1)
    kv_slot = 2 * t.num_layers * t.num_kv_heads * t.head_dim * c_bytes
    out["kv_cache"] = (
        prompts_dev
        * kv_slot
        * (config.data.max_prompt_length + config.rollout.group_size * config.rollout.max_new_tokens)
    )
    gib = {k: v / GIB for k, v in out.items()}
    gib["total"] = sum(gib.values())
    gib["num_params"] = float(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params)))
    gib["num_trained"] = float(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(trained)))
    gib["mesh_data"], gib["mesh_fsdp"] = float(data), float(fsdp)
    return gib


def _specs(tree: Any, fsdp: int) -> Any:
    return jax.tree_util.tree_map_with_path(
        lambda p, x: shd.param_spec(shd.path_str(p), tuple(x.shape), fsdp), tree
    )


def _lora_items(config: TrainConfig, params: Any, mesh_shape: dict[str, int]) -> tuple[dict[str, int], Any]:
    """Bytes per device of the weight items with LoRA (module docstring), and the adapters' shapes."""
    adapters = _abstract_adapters(params, config.optim.lora)
    fsdp = mesh_shape[shd.FSDP]
    base = functools.partial(_per_device_bytes, params, _specs(params, fsdp), mesh_shape)
    adapter = functools.partial(_per_device_bytes, adapters, _specs(adapters, fsdp), mesh_shape)
    p_bytes, c_bytes = _BYTES[config.param_dtype], _BYTES[config.dtype]
    out = {
        "params": base(c_bytes) + adapter(p_bytes),
        "compute": base(_BYTES[config.sampler_dtype]) + (adapter(c_bytes) if p_bytes != c_bytes else 0),
        "reference": adapter(c_bytes) if config.needs_reference else 0,
        "grads": adapter(4),
        "optimizer": 2 * adapter(p_bytes),
    }
    return out, adapters


def format_plan(plan: dict[str, float]) -> str:
    """A Markdown table of a memory plan."""
    rows = ["| item | GiB / device |", "| --- | ---: |"]
    for k in ("params", "compute", "reference", "grads", "optimizer", "activations", "kv_cache", "total"):
        rows.append(f"| {k} | {plan[k]:.2f} |")
    trained = (
        "" if plan["num_trained"] == plan["num_params"] else f" ({plan['num_trained'] / 1e6:.1f} M trained)"
    )
    rows.append(
        f"\n{plan['num_params'] / 1e9:.2f} B parameters{trained}; mesh data={plan['mesh_data']:.0f} "
        f"fsdp={plan['mesh_fsdp']:.0f}"
    )
    return "\n".join(rows)
