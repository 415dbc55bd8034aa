"""LoRA adapters (Hu et al. 2021, arXiv 2106.09685) on the policy's linear layers: config, module, merge.

A targeted ``layers.Dense`` (y = x W + b) gets ``dense.lora = LoRA(...)`` and computes

    y = x W + b + (dropout(x) A) B · α / r,     A (in, r) random, B (r, out) zeros,

so a fresh adapter changes nothing (the added term is exactly 0). In the param tree an adapter sits under
its layer: ``language_model/layers/3/self_attn/q_proj/lora/{a,b}``, as :class:`LoraParam` leaves (a
``nnx.Param`` subclass, so ``nnx.split(model, LoraParam, ...)`` separates adapters from the base).
:func:`merged` folds every adapter into its kernel, W' = W + A B · α / r, for the sampler and the HF
export; the scorer keeps the factorised form, so gradients reach only A and B.

Dropout acts on the adapter's input only while a key is set (:func:`set_dropout_keys`, the update step);
scoring, sampling and export never drop.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import re
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from navimaster_jax.models.layers import Dense

#: Target name → regex over the "/"-joined module path. The text decoder's seven projections, and the
#: vision merger's two linears ("merger"); vision blocks have their own gate/up/down and are never targets.
TARGETS: dict[str, str] = {
    **{n: rf"^language_model/layers/\d+/self_attn/{n}$" for n in ("q_proj", "k_proj", "v_proj", "o_proj")},
    **{n: rf"^language_model/layers/\d+/mlp/{n}$" for n in ("gate_proj", "up_proj", "down_proj")},
    "merger": r"^visual/merger/mlp_[02]$",
}
TEXT_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
#: fold_in constant of the dropout keys' stream (apart from the sampler seeds, fold_in(rng, rollout step)).
DROPOUT_STREAM = 0x4C6F5241


@dataclasses.dataclass(frozen=True, kw_only=True)
class LoraConfig:
    """LoRA's adapters (`config.optim.lora`; used only with optim.trainable = "lora").

    Attributes:
      rank: r, the adapters' inner dimension (≥ 1).
      alpha: α; the adapter's output is scaled by α / r.
      dropout: dropout rate on the adapter's input in the update's forward pass, in [0, 1); the sampler, the
        π_old / π_ref scorer and the export never drop.
      target_modules: layers that get adapters, names of TARGETS: q_proj, k_proj, v_proj, o_proj, gate_proj,
        up_proj, down_proj (every text decoder layer's) and merger (the vision merger's two linears).
    """

    rank: int = 16
    alpha: float = 32.0
    dropout: float = 0.0
    target_modules: tuple[str, ...] = TEXT_TARGETS

    def __post_init__(self):
        if isinstance(self.rank, bool) or not isinstance(self.rank, int) or self.rank < 1:
            raise ValueError(f"rank must be an integer ≥ 1, got {self.rank!r}")
        if not _finite(self.alpha) or self.alpha <= 0:
            raise ValueError(f"alpha must be a finite number > 0, got {self.alpha!r}")
        if not _finite(self.dropout) or not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        names = tuple(self.target_modules)
        if not names:
            raise ValueError("target_modules must name at least one module, got ()")
        for n in names:
            if n not in TARGETS:
                close = difflib.get_close_matches(str(n), list(TARGETS), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ValueError(
                    f"target_modules names an unknown module {n!r}{hint} (known: {', '.join(TARGETS)})"
                )
        if len(set(names)) != len(names):
            raise ValueError(f"target_modules names a module twice: {names!r}")
        object.__setattr__(self, "target_modules", names)

    @property
    def scale(self) -> float:
        """α / r."""
        return self.alpha / self.rank


def _finite(x: Any) -> bool:
    """A real, finite number that is not a bool (schema.is_finite_number; models/ does not import schema)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def check_unused(lora: LoraConfig, trainable: str) -> None:
    """A ValueError naming the first `lora` field set away from its default while trainable != "lora"
    (OptimConfig's check: adapters that would silently not exist)."""
    if trainable == "lora":
        return
    default = LoraConfig()
    for f in dataclasses.fields(LoraConfig):
        value = getattr(lora, f.name)
        if value != getattr(default, f.name):
            raise ValueError(
                f"lora.{f.name} is set to {value!r} but trainable={trainable!r}: the lora block is used "
                "only with trainable='lora'"
            )


class LoraParam(nnx.Param):
    """An adapter weight (A or B): with optim.trainable = "lora" the only trained leaves."""


class DropoutKey(nnx.Variable):
    """The PRNG key of one adapter's dropout during an update step (never stored in the train state)."""


class LoRA(nnx.Module):
    """The low-rank update of one (din, dout) linear layer: x ↦ (dropout(x) A) B · α / r.

    A is uniform in ±1/√din (the variance of a Kaiming-uniform init with a = √5: std 1/√(3·din)), B is zero.
    """

    def __init__(self, din: int, dout: int, config: LoraConfig, *, dtype: jnp.dtype, rngs: nnx.Rngs):
        bound = 1.0 / math.sqrt(din)
        a = jax.random.uniform(rngs.params(), (din, config.rank), jnp.float32, -bound, bound)
        self.a = LoraParam(a.astype(dtype))
        self.b = LoraParam(jnp.zeros((config.rank, dout), dtype))
        self.scale = config.scale
        self.rate = config.dropout
        self.key = nnx.data(None)  # a DropoutKey while an update step's forward pass runs

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.rate > 0 and self.key is not None:
            keep = jax.random.bernoulli(self.key[...], 1.0 - self.rate, x.shape)
            x = jnp.where(keep, x / (1.0 - self.rate), 0).astype(x.dtype)
        h = x @ self.a[...].astype(x.dtype)  # (..., r)
        return (h @ self.b[...].astype(x.dtype)) * jnp.asarray(self.scale, x.dtype)

    def delta(self) -> jax.Array:
        """A B · α / r, (din, dout), in float32."""
        a, b = self.a[...].astype(jnp.float32), self.b[...].astype(jnp.float32)
        return (a @ b) * self.scale


def target_paths(model: nnx.Module, config: LoraConfig) -> list[str]:
    """The "/"-joined paths of the Dense layers of `model` that config.target_modules selects."""
    patterns = [re.compile(TARGETS[n]) for n in config.target_modules]
    out = []
    for path, node in nnx.iter_graph(model):
        name = "/".join(str(p) for p in path)
        if isinstance(node, Dense) and any(p.search(name) for p in patterns):
            out.append(name)
    return sorted(out)


def adapter_shapes(params: Any, config: LoraConfig) -> dict[str, tuple[int, ...]]:
    """ "…/lora/a" and "…/lora/b" path → shape of the adapters `config` would attach, from a param tree's
    kernel shapes alone (the memory plan's count, without building a model)."""
    patterns = [re.compile(TARGETS[n]) for n in config.target_modules]
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(params)[0]:
        parts = [str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path]
        name = "/".join(p for p in parts if p != "value")  # a Variable's .value
        layer = name.removesuffix("/kernel")
        if name.endswith("/kernel") and any(p.search(layer) for p in patterns):
            din, dout = x.shape
            out[f"{layer}/lora/a"], out[f"{layer}/lora/b"] = (din, config.rank), (config.rank, dout)
    return out


def attach(model: nnx.Module, config: LoraConfig, rngs: nnx.Rngs) -> list[str]:
    """Adds a fresh LoRA (in its kernel's dtype) to every targeted Dense of `model`, in place.

    Args:
      model: a QwenVL (or any module of Dense layers) without adapters.
      config: the lora block.
      rngs: draws A (one draw per adapter, in path order: a seed gives the same adapters).

    Returns:
      The adapted layers' paths.
    """
    paths = target_paths(model, config)
    if not paths:
        raise ValueError(f"target_modules {config.target_modules!r}: no layer of the model matches")
    modules = dict(nnx.iter_graph(model))
    for name in paths:
        dense = modules[tuple(int(p) if p.isdigit() else p for p in name.split("/"))]
        if dense.lora is not None:
            raise ValueError(f"{name} already has an adapter")
        din, dout = dense.kernel.shape
        dense.lora = LoRA(din, dout, config, dtype=dense.kernel.dtype, rngs=rngs)
    return paths


def adapted(model: nnx.Module) -> list[tuple[Any, Dense]]:
    """(path, Dense) of every layer of `model` that carries an adapter."""
    return [(p, m) for p, m in nnx.iter_graph(model) if isinstance(m, Dense) and m.lora is not None]


def merged(model: nnx.Module) -> nnx.Module:
    """A copy of `model` without adapters whose kernels are W + A B · α / r (summed in float32, stored in
    the kernel's dtype); `model` itself is unchanged. Jittable. A model without adapters comes back as a
    copy of itself."""
    graphdef, state = nnx.split(model)
    # Fresh Variables: nnx.merge would reuse `model`'s, and set_value below would then write through to it.
    out = nnx.merge(graphdef, jax.tree.map(lambda x: x, state))
    for _, dense in adapted(out):
        dense.kernel.set_value(dense.weight())  # W + A B · α / r, summed in float32
        dense.lora = None
    return out


def set_dropout_keys(model: nnx.Module, key: jax.Array | None) -> None:
    """Gives every adapter with dropout its own key, fold_in(key, i) (i = its rank in path order), in place;
    None removes them (no dropout). A no-op for a model without adapters."""
    for i, (_, dense) in enumerate(adapted(model)):
        if dense.lora.rate > 0:
            dense.lora.key = None if key is None else DropoutKey(jax.random.fold_in(key, i))


def dropout_key(rng: jax.Array, step: jax.Array, micro: Any) -> jax.Array:
    """The dropout key of micro-batch `micro` of optimizer step `step`: a pure function of (seed, step),
    so a resumed run drops the same units."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(rng, DROPOUT_STREAM), step), micro)
