"""The trainer's split of the policy's weights for config.optim.trainable: what the TrainState trains, what
stays frozen beside it, and the full weights that the sampler and the export read.

full | language_only | frozen_vision_tower: the state holds the whole nnx.State (frozen subsets are masked by
  state.trainable_mask, as before); nothing is held beside it; the sampler gets a cast copy.
lora: adapters (models/lora.py) are attached to the trainer's compute graph, A drawn from config.seed and
  B = 0. The state holds the adapters only, in param_dtype: they, their gradients and their Adam moments are
  all that is trained, and all that a checkpoint stores (a resumed run re-reads the base from model_path).
  The base is held frozen in the compute dtype (it is never updated, so float32 masters would only cost
  memory), sharded by the param rules, and merged with the adapters inside every forward pass of the scorer
  and the update (gradients through A and B only). Each rollout the sampler gets the merged weights
  W + A B · α / r in the sampler dtype (one jit) on the plain graph, so the KV-cache decode and its fused
  projections run unchanged. π_ref = the initial adapters (B = 0) over the same base = the base model.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax.sharding import Mesh

from navimaster_jax.models import lora
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.train.update import cast


class PolicyWeights:
    """The trained params' graph, the frozen params and the sampler's view (module docstring).

    Args:
      graphdef: the graph the scorer and the update merge `frozen` and the state's params into.
      trained: the initial params of the TrainState.
      frozen: params held beside the state (the LoRA base, placed on the mesh), or None.
      sample_graphdef: the sampler's graph (the plain model), `graphdef` by default.
      frozen_sharding: the NamedShardings of `frozen` (the sampler's merged weights keep them).
    """

    def __init__(
        self,
        graphdef: Any,
        trained: Any,
        frozen: Any = None,
        sample_graphdef: Any = None,
        frozen_sharding: Any = None,
    ):
        self.graphdef, self.trained, self.frozen = graphdef, trained, frozen
        self.sample_graphdef = graphdef if sample_graphdef is None else sample_graphdef
        self._fold = jax.jit(self._fold_impl, static_argnames=("dtype",), out_shardings=frozen_sharding)

    def _fold_impl(self, frozen, params, dtype):
        return nnx.state(lora.merged(nnx.merge(self.graphdef, cast(frozen, dtype), params)))

    def full(self, params: Any, dtype: Any) -> Any:
        """The whole model's params for `sample_graphdef` in `dtype`: the state's params cast, or (LoRA) the
        base with every adapter merged in (summed in float32)."""
        if self.frozen is None:
            return cast(params, dtype)
        return self._fold(self.frozen, params, jnp.dtype(dtype))

    def model(self, params: Any, dtype: Any) -> nnx.Module:
        """The policy as a module in `dtype` (LoRA: with its adapters, kept in their own dtype, which
        models.loading.export_hf merges into the kernels)."""
        if self.frozen is None:
            return nnx.merge(self.graphdef, cast(params, dtype))
        return nnx.merge(self.graphdef, cast(self.frozen, dtype), params)


def split_policy(cfg: TrainConfig, graphdef: Any, model: nnx.Module, mesh: Mesh) -> PolicyWeights:
    """The PolicyWeights of a loaded model for cfg.optim.trainable.

    Args:
      cfg: the run config (optim.trainable, optim.lora, seed, dtype).
      graphdef: the trainer's compute graph of the plain model (loop.build_graphdef).
      model: the loaded model (param_dtype).
      mesh: where the frozen base is placed (sharded like params).

    Returns:
      PolicyWeights; with LoRA its `trained` are the adapters, its `frozen` the base.
    """
    if cfg.optim.trainable != "lora":
        return PolicyWeights(graphdef, nnx.state(model))
    adapted = nnx.merge(graphdef, nnx.state(model))  # the compute graph (remat, dtype) over the loaded arrays
    lora.attach(adapted, cfg.optim.lora, nnx.Rngs(cfg.seed))  # adapters in the param dtype
    lora_graphdef, adapters, base = nnx.split(adapted, lora.LoraParam, ...)
    sharding = shd.param_shardings(base, mesh)
    # Placed first, then cast: the compute-dtype copy is made shard by shard, never whole on one device.
    base = cast(shd.put_tree(base, sharding), jnp.dtype(cfg.dtype))
    return PolicyWeights(lora_graphdef, adapters, base, graphdef, sharding)


def lora_config_of(run_config: dict[str, Any]) -> lora.LoraConfig | None:
    """The LoraConfig of a workdir's config.json (a LoRA run), or None for the other trainable modes."""
    optim = run_config.get("optim") or {}
    if optim.get("trainable") != "lora":
        return None
    fields = dict(optim.get("lora") or {})
    if "target_modules" in fields:
        fields["target_modules"] = tuple(fields["target_modules"])
    return lora.LoraConfig(**fields)
