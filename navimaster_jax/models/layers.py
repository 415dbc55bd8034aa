"""Small NNX building blocks shared by both towers: Dense, RMSNorm, LayerNorm, rotate_half.

Written here rather than taken from ``nnx.Linear`` so the parameter names, layouts and dtype rules are
exactly the ones the HF key table (keymap.py) and the parity tests assume:

* ``Dense.kernel`` is (in, out) (= torch ``weight.T``), ``Dense.bias`` (out,) or absent; ``Dense.lora`` is
  None or a LoRA adapter (models/lora.py) whose output is added after the bias;
* norms compute their statistics in float32 and cast back to the activation dtype before the affine
  step, as HF's Qwen RMSNorm does.

Parameters are created from an explicit ``rngs``; the loader never runs the initialisers (it builds an
abstract model with ``nnx.eval_shape`` and fills it), so init only matters for random stand-ins.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx


class Dense(nnx.Module):
    """y = x @ kernel (+ bias) (+ lora(x)). kernel (in, out)."""

    def __init__(self, din: int, dout: int, *, bias: bool, dtype: jnp.dtype, rngs: nnx.Rngs):
        self.kernel = nnx.Param(
            jax.random.normal(rngs.params(), (din, dout), jnp.float32).astype(dtype) * 0.02
        )
        self.bias = nnx.Param(jnp.zeros((dout,), dtype)) if bias else None
        self.lora = nnx.data(None)  # lora.attach sets a LoRA here

    def __call__(self, x: jax.Array) -> jax.Array:
        y = jnp.einsum("...i,io->...o", x, self.kernel[...])
        if self.bias is not None:
            y = y + self.bias[...]
        if self.lora is not None:  # added last: a zero B leaves y bit-identical
            y = y + self.lora(x)
        return y

    def weight(self) -> jax.Array:
        """The effective (in, out) kernel: the kernel, plus A B · α / r with an adapter (fused decode paths)."""
        if self.lora is None:
            return self.kernel[...]
        w = self.kernel[...]
        return (w.astype(jnp.float32) + self.lora.delta()).astype(w.dtype)


class RMSNorm(nnx.Module):
    """Qwen RMSNorm: float32 statistics, cast back to the input dtype, then scale."""

    def __init__(self, dim: int, *, eps: float, dtype: jnp.dtype):
        self.weight = nnx.Param(jnp.ones((dim,), dtype))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        xf = x.astype(jnp.float32)
        y = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + self.eps)
        return self.weight[...] * y.astype(x.dtype)


class LayerNorm(nnx.Module):
    """torch.nn.LayerNorm (Qwen2-VL vision): float32 statistics and affine, cast to the input dtype."""

    def __init__(self, dim: int, *, eps: float, dtype: jnp.dtype):
        self.weight = nnx.Param(jnp.ones((dim,), dtype))
        self.bias = nnx.Param(jnp.zeros((dim,), dtype))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        xf = x.astype(jnp.float32)
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps)
        y = y * self.weight[...].astype(jnp.float32) + self.bias[...].astype(jnp.float32)
        return y.astype(x.dtype)


def rotate_half(x: jax.Array) -> jax.Array:
    """concat(-x2, x1) over the last axis, where x = concat(x1, x2)."""
    h = x.shape[-1] // 2
    return jnp.concatenate([-x[..., h:], x[..., :h]], axis=-1)


def masked_softmax(scores: jax.Array, mask: jax.Array) -> jax.Array:
    """Softmax over the last axis in float32 with masked entries removed.

    A fully masked row (a left-pad query) gets a uniform distribution rather than NaN, like HF's additive
    ``finfo.min`` mask; those rows are garbage by construction and are ignored downstream.
    """
    s = jnp.where(mask, scores.astype(jnp.float32), jnp.finfo(jnp.float32).min)
    return jax.nn.softmax(s, axis=-1)
