"""Model configuration for Qwen2.5-VL and Qwen2-VL, parsed from (and written back to) HF config.json.

Three config.json forms are accepted (qwen2_5_vl.md §1):

* flat hub layout: text fields at the root, legacy ``rope_scaling = {"type": "mrope", "mrope_section": …}``
  and a root ``rope_theta``;
* nested ``text_config`` with ``rope_parameters`` (what transformers 5 writes);
* nested ``text_config`` with legacy ``rope_scaling``.

The two vision towers spell their sizes differently; :class:`VisionConfig` normalises them:
Qwen2.5-VL ``hidden_size`` / ``intermediate_size`` / ``out_hidden_size`` and Qwen2-VL ``embed_dim`` /
``embed_dim * mlp_ratio`` / ``hidden_size`` become ``width`` / ``mlp_dim`` / ``out_dim``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

ARCHS = {"qwen2_5_vl": "Qwen2_5_VLForConditionalGeneration", "qwen2_vl": "Qwen2VLForConditionalGeneration"}


class ModelConfigError(ValueError):
    """A config.json that is malformed or inconsistent; the message names the field."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TextConfig:
    """Qwen2 decoder sizes. head_dim = hidden_size // num_heads (there is no separate field)."""

    vocab_size: int
    hidden_size: int
    intermediate_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    rms_norm_eps: float
    rope_theta: float
    mrope_section: tuple[int, ...]
    max_position_embeddings: int = 32768
    bos_token_id: int | None = None
    eos_token_id: int | list[int] | None = None
    pad_token_id: int | None = None

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads


@dataclasses.dataclass(frozen=True, kw_only=True)
class VisionConfig:
    """Vision tower sizes. ``window_size`` is None for Qwen2-VL (no window attention)."""

    depth: int
    width: int
    mlp_dim: int
    out_dim: int
    num_heads: int
    patch_size: int = 14
    temporal_patch_size: int = 2
    merge_size: int = 2
    in_channels: int = 3
    window_size: int | None = None
    fullatt_block_indexes: tuple[int, ...] = ()
    tokens_per_second: int = 2
    hidden_act: str = "silu"
    rope_theta: float = 10000.0

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def patch_dim(self) -> int:
        """Row width of pixel_values: C·T·P·P (1176 for the real models)."""
        return self.in_channels * self.temporal_patch_size * self.patch_size**2


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """The whole model: architecture name, both towers, special token ids, head tying."""

    model_type: str  # "qwen2_5_vl" or "qwen2_vl"
    text: TextConfig
    vision: VisionConfig
    tie_word_embeddings: bool = False
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653

    def __post_init__(self):
        _check(self)


def _need(d: dict, key: str, where: str) -> Any:
    if key not in d:
        raise ModelConfigError(f"config.json: missing field {where}{key}")
    return d[key]


def _int(d: dict, key: str, where: str, default: Any = dataclasses.MISSING) -> int:
    v = d.get(key, default) if default is not dataclasses.MISSING else _need(d, key, where)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ModelConfigError(f"config.json: field {where}{key} must be an integer, got {v!r}")
    return v


def _rope(text: dict, root: dict, where: str) -> tuple[float, tuple[int, ...]]:
    """rope_theta and mrope_section from rope_parameters, legacy rope_scaling, or root fields."""
    rp = text.get("rope_parameters") or text.get("rope_scaling") or root.get("rope_scaling") or {}
    if not isinstance(rp, dict):
        raise ModelConfigError(f"config.json: field {where}rope_parameters must be an object, got {rp!r}")
    rtype = rp.get("rope_type", rp.get("type", "default"))
    if rtype not in ("default", "mrope"):
        raise ModelConfigError(f"config.json: {where}rope_parameters.rope_type={rtype!r} is not supported")
    theta = rp.get("rope_theta", text.get("rope_theta", root.get("rope_theta", 1000000.0)))
    section = tuple(int(s) for s in rp.get("mrope_section", (16, 24, 24)))
    return float(theta), section


def from_hf_dict(d: dict) -> ModelConfig:
    """Parse an HF config.json dict (any of the three forms) into a :class:`ModelConfig`.

    Args:
      d: the decoded config.json.

    Returns:
      The validated config. Raises ModelConfigError naming the field on bad input.
    """
    model_type = d.get("model_type")
    if model_type not in ARCHS:
        raise ModelConfigError(
            f"config.json: field model_type must be one of {sorted(ARCHS)}, got {model_type!r}"
        )
    nested = isinstance(d.get("text_config"), dict)
    t = d["text_config"] if nested else d
    tw = "text_config." if nested else ""
    theta, section = _rope(t, d, tw)
    heads = _int(t, "num_attention_heads", tw)
    text = TextConfig(
        vocab_size=_int(t, "vocab_size", tw),
        hidden_size=_int(t, "hidden_size", tw),
        intermediate_size=_int(t, "intermediate_size", tw),
        num_layers=_int(t, "num_hidden_layers", tw),
        num_heads=heads,
        num_kv_heads=heads if t.get("num_key_value_heads") is None else _int(t, "num_key_value_heads", tw),
        rms_norm_eps=float(_need(t, "rms_norm_eps", tw)),
        rope_theta=theta,
        mrope_section=section,
        max_position_embeddings=_int(t, "max_position_embeddings", tw, 32768),
        bos_token_id=t.get("bos_token_id", d.get("bos_token_id")),
        eos_token_id=t.get("eos_token_id", d.get("eos_token_id")),
        pad_token_id=t.get("pad_token_id", d.get("pad_token_id")),
    )
    if t.get("use_sliding_window", False):
        raise ModelConfigError(
            f"config.json: {tw}use_sliding_window=true is not supported (every layer is full attention)"
        )
    if t.get("hidden_act", "silu") != "silu":
        raise ModelConfigError(
            f"config.json: field {tw}hidden_act must be 'silu', got {t.get('hidden_act')!r}"
        )
    v = d.get("vision_config")
    if not isinstance(v, dict):
        raise ModelConfigError("config.json: missing field vision_config")
    vw = "vision_config."
    vrp = v.get("rope_parameters") or {}
    common = dict(
        depth=_int(v, "depth", vw),
        num_heads=_int(v, "num_heads", vw),
        patch_size=_int(v, "patch_size", vw, 14),
        temporal_patch_size=_int(v, "temporal_patch_size", vw, 2),
        merge_size=_int(v, "spatial_merge_size", vw, 2),
        in_channels=_int(v, "in_channels", vw, v.get("in_chans", 3)),
        rope_theta=float(vrp.get("rope_theta", 10000.0)),
    )
    if model_type == "qwen2_5_vl":
        vision = VisionConfig(
            width=_int(v, "hidden_size", vw),
            mlp_dim=_int(v, "intermediate_size", vw),
            out_dim=_int(v, "out_hidden_size", vw),
            window_size=_int(v, "window_size", vw),
            fullatt_block_indexes=tuple(int(i) for i in _need(v, "fullatt_block_indexes", vw)),
            tokens_per_second=_int(v, "tokens_per_second", vw, 2),
            hidden_act=v.get("hidden_act", "silu"),
            **common,
        )
    else:
        width = _int(v, "embed_dim", vw)
        vision = VisionConfig(
            width=width,
            mlp_dim=int(width * v.get("mlp_ratio", 4)),
            out_dim=_int(v, "hidden_size", vw),
            hidden_act=v.get("hidden_act", "quick_gelu"),
            **common,
        )
    tie = bool(d.get("tie_word_embeddings", False) or (nested and t.get("tie_word_embeddings", False)))
    ids = {
        k: _int(d, k, "", default)
        for k, default in (
            ("image_token_id", 151655),
            ("video_token_id", 151656),
            ("vision_start_token_id", 151652),
            ("vision_end_token_id", 151653),
        )
    }
    return ModelConfig(model_type=model_type, text=text, vision=vision, tie_word_embeddings=tie, **ids)


def _check(c: ModelConfig) -> None:
    """Check the cross-field constraints; raise ModelConfigError naming the field."""
    t, v = c.text, c.vision
    for name in ("vocab_size", "hidden_size", "intermediate_size", "num_layers", "num_heads", "num_kv_heads"):
        if getattr(t, name) <= 0:
            raise ModelConfigError(
                f"config.json: text_config.{name} must be positive, got {getattr(t, name)}"
            )
    if t.hidden_size % t.num_heads:
        raise ModelConfigError(
            f"config.json: text_config.hidden_size={t.hidden_size} is not divisible by "
            f"num_attention_heads={t.num_heads}"
        )
    if t.num_heads % t.num_kv_heads:
        raise ModelConfigError(
            f"config.json: text_config.num_attention_heads={t.num_heads} is not divisible by "
            f"num_key_value_heads={t.num_kv_heads}"
        )
    if len(t.mrope_section) != 3 or sum(t.mrope_section) != t.head_dim // 2:
        raise ModelConfigError(
            f"config.json: text_config.rope_parameters.mrope_section={list(t.mrope_section)} must "
            f"have 3 entries summing to head_dim/2={t.head_dim // 2}"
        )
    if v.width % v.num_heads or (v.width // v.num_heads) % 4:
        raise ModelConfigError(
            f"config.json: vision_config width {v.width} / num_heads {v.num_heads} must give a "
            "head_dim divisible by 4 (2-D rotary)"
        )
    if v.out_dim != t.hidden_size:
        raise ModelConfigError(
            f"config.json: vision output size {v.out_dim} (vision_config out_hidden_size/hidden_size) "
            f"must equal text hidden_size {t.hidden_size}"
        )
    if c.model_type == "qwen2_5_vl":
        if v.hidden_act != "silu":
            raise ModelConfigError(
                f"config.json: vision_config.hidden_act must be 'silu', got {v.hidden_act!r}"
            )
        if v.window_size is None or v.window_size // v.merge_size // v.patch_size < 1:
            raise ModelConfigError(
                f"config.json: vision_config.window_size={v.window_size} is smaller than one merged "
                f"patch ({v.merge_size * v.patch_size} px)"
            )
        bad = [i for i in v.fullatt_block_indexes if not 0 <= i < v.depth]
        if bad:
            raise ModelConfigError(
                f"config.json: vision_config.fullatt_block_indexes {bad} out of range for depth {v.depth}"
            )
    elif v.hidden_act != "quick_gelu":
        raise ModelConfigError(
            f"config.json: vision_config.hidden_act must be 'quick_gelu', got {v.hidden_act!r}"
        )
    for name in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"):
        if not 0 <= getattr(c, name) < t.vocab_size:
            raise ModelConfigError(
                f"config.json: {name}={getattr(c, name)} is outside vocab_size {t.vocab_size}"
            )


def to_hf_dict(c: ModelConfig, dtype: str = "float32") -> dict:
    """The nested config.json transformers 5 writes for this model (loadable by from_pretrained).

    Args:
      c: the config.
      dtype: the torch dtype name recorded in the file ("float32" or "bfloat16").

    Returns:
      A JSON-serialisable dict.
    """
    t, v = c.text, c.vision
    text = {
        "model_type": f"{c.model_type}_text",
        "vocab_size": t.vocab_size,
        "hidden_size": t.hidden_size,
        "intermediate_size": t.intermediate_size,
        "num_hidden_layers": t.num_layers,
        "num_attention_heads": t.num_heads,
        "num_key_value_heads": t.num_kv_heads,
        "hidden_act": "silu",
        "rms_norm_eps": t.rms_norm_eps,
        "max_position_embeddings": t.max_position_embeddings,
        "rope_parameters": {
            "rope_type": "default",
            "mrope_section": list(t.mrope_section),
            "rope_theta": t.rope_theta,
        },
        "use_sliding_window": False,
        "bos_token_id": t.bos_token_id,
        "eos_token_id": t.eos_token_id,
        "pad_token_id": t.pad_token_id,
    }
    vision = {
        "model_type": f"{c.model_type}_vision",
        "depth": v.depth,
        "num_heads": v.num_heads,
        "in_channels": v.in_channels,
        "patch_size": v.patch_size,
        "temporal_patch_size": v.temporal_patch_size,
        "spatial_merge_size": v.merge_size,
        "hidden_act": v.hidden_act,
        "rope_parameters": {"rope_type": "axial", "rope_theta": v.rope_theta},
    }
    if c.model_type == "qwen2_5_vl":
        vision.update(
            hidden_size=v.width,
            intermediate_size=v.mlp_dim,
            out_hidden_size=v.out_dim,
            window_size=v.window_size,
            fullatt_block_indexes=list(v.fullatt_block_indexes),
            tokens_per_second=v.tokens_per_second,
        )
    else:
        if v.mlp_dim % v.width:
            raise ModelConfigError(
                f"Qwen2-VL vision mlp_dim {v.mlp_dim} is not a multiple of width {v.width}"
            )
        vision.update(embed_dim=v.width, hidden_size=v.out_dim, mlp_ratio=v.mlp_dim // v.width)
    return {
        "architectures": [ARCHS[c.model_type]],
        "model_type": c.model_type,
        "dtype": dtype,
        "text_config": text,
        "vision_config": vision,
        "tie_word_embeddings": c.tie_word_embeddings,
        "image_token_id": c.image_token_id,
        "video_token_id": c.video_token_id,
        "vision_start_token_id": c.vision_start_token_id,
        "vision_end_token_id": c.vision_end_token_id,
    }
