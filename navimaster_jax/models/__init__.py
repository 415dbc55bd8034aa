"""The policy: Flax NNX Qwen2.5-VL / Qwen2-VL, HF loading and export, multimodal positions.

Public surface (see qwen2_5_vl.py for the forward API and the KV-cache contract):

* ``load_pretrained(path, dtype) -> (QwenVL, ModelConfig)`` and ``export_hf(model, config, out_dir)``;
* ``QwenVL``: ``encode_images``, ``__call__`` → (logits, cache), ``hidden_states``, ``lm_head_weight``,
  ``init_cache``;
* ``get_rope_index`` / ``decode_positions``: host-side 3-D M-RoPE positions and rope deltas;
* ``vision_inputs``: host-side index arrays for a jitted vision tower.

The processor, tokenizer and stand-in writers live in their own modules (processor.py, tokenizer.py,
standin.py) and are imported from there.
"""

from navimaster_jax.models.config import ModelConfig, ModelConfigError, TextConfig, VisionConfig
from navimaster_jax.models.loading import WeightLoadError, export_hf, load_pretrained, read_config
from navimaster_jax.models.positions import decode_positions, get_rope_index
from navimaster_jax.models.qwen2_5_vl import QwenVL
from navimaster_jax.models.text import KVCache, init_cache
from navimaster_jax.models.vision_index import SegmentLayout, VisionInputs, vision_inputs

__all__ = [
    "KVCache",
    "ModelConfig",
    "ModelConfigError",
    "QwenVL",
    "SegmentLayout",
    "TextConfig",
    "VisionConfig",
    "VisionInputs",
    "WeightLoadError",
    "decode_positions",
    "export_hf",
    "get_rope_index",
    "init_cache",
    "load_pretrained",
    "read_config",
    "vision_inputs",
]
