"""The one table between HF safetensors keys and NNX parameter paths, with the layout transforms.

Each row is (HF key template, NNX path template, transform). Templates are anchored; ``{i}`` matches an
integer index and ``{a|b}`` one of the listed names; both sides capture the same placeholders in the same
order, so the table converts either way. Keys are matched in the hub/saved layout (``model.layers.*``,
``visual.*``); :func:`normalize_key` first maps the transformers-5 in-memory layout
(``model.language_model.*``, ``model.visual.*``) onto it.

Transforms (torch → JAX; each has an exact inverse):
* ``none``: unchanged (norm scales, biases, the embedding table);
* ``T``: 2-D transpose, torch Linear (out, in) → Dense kernel (in, out);
* ``patch``: Conv3d weight (D, C, T, P, P) → linear kernel (C·T·P·P, D), since the stride equals the kernel.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import numpy as np

from navimaster_jax.models.config import ModelConfig

KEY_TABLE: tuple[tuple[str, str, str], ...] = (
    # vision tower (both architectures; fc1/fc2 and the LayerNorm biases only exist in Qwen2-VL)
    ("visual.patch_embed.proj.weight", "visual.patch_embed.kernel", "patch"),
    (
        "visual.blocks.{i}.{norm1|norm2}.{weight|bias}",
        "visual.blocks.{i}.{norm1|norm2}.{weight|bias}",
        "none",
    ),
    ("visual.blocks.{i}.attn.{qkv|proj}.weight", "visual.blocks.{i}.attn.{qkv|proj}.kernel", "T"),
    ("visual.blocks.{i}.attn.{qkv|proj}.bias", "visual.blocks.{i}.attn.{qkv|proj}.bias", "none"),
    (
        "visual.blocks.{i}.mlp.{gate_proj|up_proj|down_proj|fc1|fc2}.weight",
        "visual.blocks.{i}.mlp.{gate_proj|up_proj|down_proj|fc1|fc2}.kernel",
        "T",
    ),
    (
        "visual.blocks.{i}.mlp.{gate_proj|up_proj|down_proj|fc1|fc2}.bias",
        "visual.blocks.{i}.mlp.{gate_proj|up_proj|down_proj|fc1|fc2}.bias",
        "none",
    ),
    ("visual.merger.ln_q.{weight|bias}", "visual.merger.ln_q.{weight|bias}", "none"),
    ("visual.merger.mlp.{0|2}.weight", "visual.merger.mlp_{0|2}.kernel", "T"),
    ("visual.merger.mlp.{0|2}.bias", "visual.merger.mlp_{0|2}.bias", "none"),
    # language model
    ("model.embed_tokens.weight", "language_model.embed_tokens", "none"),
    (
        "model.layers.{i}.self_attn.{q_proj|k_proj|v_proj|o_proj}.weight",
        "language_model.layers.{i}.self_attn.{q_proj|k_proj|v_proj|o_proj}.kernel",
        "T",
    ),
    (
        "model.layers.{i}.self_attn.{q_proj|k_proj|v_proj}.bias",
        "language_model.layers.{i}.self_attn.{q_proj|k_proj|v_proj}.bias",
        "none",
    ),
    (
        "model.layers.{i}.mlp.{gate_proj|up_proj|down_proj}.weight",
        "language_model.layers.{i}.mlp.{gate_proj|up_proj|down_proj}.kernel",
        "T",
    ),
    (
        "model.layers.{i}.{input_layernorm|post_attention_layernorm}.weight",
        "language_model.layers.{i}.{input_layernorm|post_attention_layernorm}.weight",
        "none",
    ),
    ("model.norm.weight", "language_model.norm.weight", "none"),
    ("lm_head.weight", "lm_head.kernel", "T"),
)

_PLACEHOLDER = re.compile(r"\{([^}]*)\}")


def _compile(template: str) -> re.Pattern:
    parts, last = [], 0
    for m in _PLACEHOLDER.finditer(template):
        parts.append(re.escape(template[last : m.start()]))
        body = m.group(1)
        parts.append(r"(\d+)" if body == "i" else "(" + "|".join(map(re.escape, body.split("|"))) + ")")
        last = m.end()
    parts.append(re.escape(template[last:]))
    return re.compile("^" + "".join(parts) + "$")


def _fill(template: str, groups: tuple[str, ...]) -> str:
    it = iter(groups)
    return _PLACEHOLDER.sub(lambda _: next(it), template)


class _Rule(NamedTuple):
    hf: str
    jax: str
    transform: str
    hf_re: re.Pattern
    jax_re: re.Pattern


_RULES = tuple(_Rule(h, j, t, _compile(h), _compile(j)) for h, j, t in KEY_TABLE)


def normalize_key(key: str) -> str:
    """Map the transformers-5 in-memory layout onto the saved layout; other keys pass unchanged."""
    if key.startswith("model.language_model."):
        return "model." + key[len("model.language_model.") :]
    if key.startswith("model.visual."):
        return key[len("model.") :]
    return key


def hf_to_path(key: str) -> tuple[tuple[str | int, ...], str] | None:
    """(NNX path tuple, transform) for a saved-layout HF key, or None when no rule matches."""
    for r in _RULES:
        m = r.hf_re.match(key)
        if m:
            dotted = _fill(r.jax, m.groups())
            return tuple(int(p) if p.isdigit() else p for p in dotted.split(".")), r.transform
    return None


def path_to_hf(path: tuple[str | int, ...]) -> tuple[str, str]:
    """(saved-layout HF key, transform) for an NNX parameter path; KeyError when no rule matches."""
    dotted = ".".join(str(p) for p in path)
    for r in _RULES:
        m = r.jax_re.match(dotted)
        if m:
            return _fill(r.hf, m.groups()), r.transform
    raise KeyError(f"no HF key rule for parameter path {dotted}")


def jax_shape(hf_shape: tuple[int, ...], transform: str) -> tuple[int, ...] | None:
    """Shape after the forward transform, or None when the transform does not apply to that rank."""
    if transform == "none":
        return tuple(hf_shape)
    if transform == "T":
        return tuple(hf_shape[::-1]) if len(hf_shape) == 2 else None
    if len(hf_shape) != 5:
        return None
    return (int(np.prod(hf_shape[1:])), hf_shape[0])


def hf_shape(shape: tuple[int, ...], transform: str, cfg: ModelConfig) -> tuple[int, ...]:
    """The torch-layout shape of a parameter with JAX shape ``shape`` (for error messages and export)."""
    if transform == "none":
        return tuple(shape)
    if transform == "T":
        return tuple(shape[::-1])
    v = cfg.vision
    return (shape[1], v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size)


def to_jax(a: np.ndarray, transform: str) -> np.ndarray:
    """torch layout → JAX layout."""
    if transform == "none":
        return a
    if transform == "T":
        return a.T
    return a.reshape(a.shape[0], -1).T


def to_hf(a: np.ndarray, transform: str, cfg: ModelConfig) -> np.ndarray:
    """JAX layout → torch layout (contiguous)."""
    if transform == "none":
        out = a
    elif transform == "T":
        out = a.T
    else:
        out = a.T.reshape(hf_shape(a.shape, transform, cfg))
    return np.ascontiguousarray(out)
