"""Shared helpers for the model tests: tiny HF configs, random HF oracle models saved to disk, inputs.

torch/transformers are imported lazily inside functions (the library never imports torch).
"""

from __future__ import annotations

import copy

import numpy as np

IMG, VID, VSTART, VEND, PAD = 100, 101, 98, 99, 0

TEXT = {
    "vocab_size": 128,
    "hidden_size": 64,
    "intermediate_size": 96,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 2,
    "hidden_act": "silu",
    "max_position_embeddings": 512,
    "rms_norm_eps": 1e-06,
    "rope_parameters": {"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 1000000.0},
    "bos_token_id": 1,
    "eos_token_id": 2,
    "pad_token_id": 0,
}
IDS = {
    "image_token_id": IMG,
    "video_token_id": VID,
    "vision_start_token_id": VSTART,
    "vision_end_token_id": VEND,
}

QWEN25 = {
    "model_type": "qwen2_5_vl",
    "text_config": TEXT,
    "vision_config": {
        "depth": 2,
        "hidden_size": 32,
        "intermediate_size": 48,
        "num_heads": 2,
        "in_channels": 3,
        "patch_size": 14,
        "temporal_patch_size": 2,
        "spatial_merge_size": 2,
        "window_size": 56,
        "out_hidden_size": 64,
        "fullatt_block_indexes": [1],
        "hidden_act": "silu",
        "tokens_per_second": 2,
    },
    "tie_word_embeddings": False,
    **IDS,
}

QWEN2 = {
    "model_type": "qwen2_vl",
    "text_config": TEXT,
    "vision_config": {
        "depth": 2,
        "embed_dim": 32,
        "hidden_size": 64,
        "mlp_ratio": 2,
        "num_heads": 2,
        "in_channels": 3,
        "patch_size": 14,
        "temporal_patch_size": 2,
        "spatial_merge_size": 2,
        "hidden_act": "quick_gelu",
    },
    "tie_word_embeddings": False,
    **IDS,
}


def config(kind: str = "qwen2_5_vl", **over) -> dict:
    """A deep copy of a tiny config dict, with root-level overrides."""
    d = copy.deepcopy(QWEN25 if kind == "qwen2_5_vl" else QWEN2)
    d.update(over)
    return d


def hf_model(cfg: dict, seed: int = 0, std: float = 0.15):
    """A transformers model for ``cfg`` with large random weights (so parity is a sharp test)."""
    import torch
    from transformers import (
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2VLConfig,
        Qwen2VLForConditionalGeneration,
    )

    torch.set_num_threads(2)
    torch.manual_seed(seed)
    d = {k: v for k, v in cfg.items() if k != "model_type"}
    if cfg["model_type"] == "qwen2_5_vl":
        m = Qwen2_5_VLForConditionalGeneration(Qwen2_5_VLConfig(**d))
    else:
        m = Qwen2VLForConditionalGeneration(Qwen2VLConfig(**d))
    with torch.no_grad():
        for name, p in m.named_parameters():
            if name.endswith("norm.weight") or "norm1" in name or "norm2" in name or "ln_q.weight" in name:
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            else:
                p.copy_(std * torch.randn_like(p))
    return m.eval()


def tokens(rng: np.random.Generator, n: int) -> list[int]:
    return rng.integers(3, 90, size=n).tolist()


def build_batch(rows: list[list], merge: int = 2, seed: int = 0):
    """Left-padded batch. Each row is a list of items: an int n (n random text tokens) or a grid (t, h, w).

    Returns:
      ids (B, L) int64, mask (B, L) int64, grids (n, 3) int64 in order of appearance, pixel_values (P, 1176).
    """
    rng = np.random.default_rng(seed)
    seqs, grids = [], []
    for row in rows:
        s = []
        for item in row:
            if isinstance(item, int):
                s += tokens(rng, item)
            else:
                t, h, w = item
                grids.append(item)
                s += [VSTART] + [IMG] * (t * h * w // merge**2) + [VEND]
        seqs.append(s)
    n = max(len(s) for s in seqs)
    ids = np.full((len(seqs), n), PAD, np.int64)
    mask = np.zeros_like(ids)
    for i, s in enumerate(seqs):
        ids[i, n - len(s) :] = s
        mask[i, n - len(s) :] = 1
    g = np.asarray(grids, np.int64).reshape(-1, 3)
    p = int((g[:, 0] * g[:, 1] * g[:, 2]).sum())
    pv = rng.standard_normal((p, 1176)).astype(np.float32)
    return ids, mask, g, pv


def hf_forward(m, ids, mask, grids, pv, position_ids=None):
    """HF logits (B, L, V), per-layer hidden states, and the image embeddings, all as numpy."""
    import torch

    kw = {}
    if len(grids):
        kw = dict(
            pixel_values=torch.from_numpy(pv),
            image_grid_thw=torch.from_numpy(grids),
            mm_token_type_ids=torch.from_numpy((ids == IMG).astype(np.int64)),
        )
    if position_ids is not None:
        kw["position_ids"] = torch.from_numpy(np.asarray(position_ids, np.int64))
    with torch.no_grad():
        out = m(
            input_ids=torch.from_numpy(ids),
            attention_mask=torch.from_numpy(mask),
            output_hidden_states=True,
            **kw,
        )
        img = None
        if len(grids):
            feats = m.model.get_image_features(torch.from_numpy(pv), torch.from_numpy(grids)).pooler_output
            img = torch.cat(list(feats), 0).numpy()
    return out.logits.numpy(), [h.numpy() for h in out.hidden_states], img
