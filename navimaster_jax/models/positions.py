"""Multimodal 3-D position ids (HF ``get_rope_index``) and rope deltas, on the host in NumPy.

Per batch row, over the tokens with attention_mask 1 (qwen2_5_vl.md §3):

* a text run of n tokens gets ``cur .. cur+n-1`` on all three axes, then ``cur += n``;
* an image run (grid t, h, w; LLM grid t, h/m, w/m) gets the (t, h/m, w/m) meshgrid in raster order,
  each axis offset by ``cur``; then ``cur = max + 1``. Videos use a temporal stride of
  ``tokens_per_second · second_per_grid_t`` (truncated after the multiply; Qwen2-VL uses 1);
* pad slots get 0 on all axes; ``rope_delta = max(pos) + 1 - n_valid``.

Decoding: the token generated at step s (0 = first new token) of row b sits at position
``n_valid[b] + s + rope_delta[b]`` on all three axes; :func:`decode_positions` builds it.
"""

from __future__ import annotations

import numpy as np


def _runs(types: np.ndarray) -> list[tuple[int, int, int]]:
    """(type, start, end) for each maximal run of equal values."""
    if types.size == 0:
        return []
    cut = np.flatnonzero(np.diff(types)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [types.size]])
    return [(int(types[s]), int(s), int(e)) for s, e in zip(starts, ends)]


def get_rope_index(
    input_ids: np.ndarray,
    *,
    image_token_id: int,
    video_token_id: int | None = None,
    image_grid_thw: np.ndarray | None = None,
    video_grid_thw: np.ndarray | None = None,
    attention_mask: np.ndarray | None = None,
    spatial_merge_size: int = 2,
    tokens_per_second: float = 2.0,
    second_per_grid_ts: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Compute M-RoPE position ids and per-row rope deltas.

    Args:
      input_ids: (B, L) int token ids, image pads already expanded to t·h·w/m² tokens per image.
      image_token_id / video_token_id: the pad token ids that mark vision tokens.
      image_grid_thw / video_grid_thw: (n, 3) grids in patch units, in order of appearance (row 0 first).
      attention_mask: (B, L) 1 = real token, 0 = pad; None means all real.
      spatial_merge_size: vision merge size m.
      tokens_per_second: video temporal scale (Qwen2.5-VL); pass 1 and second_per_grid_ts=None for Qwen2-VL.
      second_per_grid_ts: (n_videos,) seconds per temporal grid step; default 1 each.

    Returns:
      positions (3, B, L) int32 and rope_deltas (B,) int32.
    """
    ids = np.asarray(input_ids)
    if ids.ndim != 2:
        raise ValueError(f"input_ids must be (B, L), got shape {ids.shape}")
    b, n = ids.shape
    mask = np.ones_like(ids, bool) if attention_mask is None else np.asarray(attention_mask).astype(bool)
    if mask.shape != ids.shape:
        raise ValueError(f"attention_mask shape {mask.shape} != input_ids shape {ids.shape}")
    types = np.zeros_like(ids, np.int8)
    types[ids == image_token_id] = 1
    if video_token_id is not None:
        types[ids == video_token_id] = 2
    grids = {
        1: iter(np.zeros((0, 3), int) if image_grid_thw is None else np.asarray(image_grid_thw)),
        2: iter(np.zeros((0, 3), int) if video_grid_thw is None else np.asarray(video_grid_thw)),
    }
    secs = iter([1.0] * n if second_per_grid_ts is None else list(np.asarray(second_per_grid_ts, float)))
    pos = np.zeros((3, b, n), np.int64)
    deltas = np.zeros((b,), np.int64)
    for row in range(b):
        valid = np.flatnonzero(mask[row])
        chunks, cur = [], 0
        for kind, s, e in _runs(types[row, valid]):
            if kind == 0:
                chunks.append(np.broadcast_to(np.arange(e - s) + cur, (3, e - s)))
                cur += e - s
                continue
            try:
                t, h, w = (int(x) for x in next(grids[kind]))
            except StopIteration:
                name = "image_grid_thw" if kind == 1 else "video_grid_thw"
                raise ValueError(f"more vision token runs than rows in {name}") from None
            lh, lw = h // spatial_merge_size, w // spatial_merge_size
            if e - s != t * lh * lw:
                raise ValueError(
                    f"row {row}: a run of {e - s} vision tokens does not match grid {(t, h, w)} "
                    f"(expects {t * lh * lw}); adjacent images need a separator token"
                )
            interval = tokens_per_second * next(secs) if kind == 2 else 1
            tt = (np.arange(t) * interval).astype(np.int64)
            tg, hg, wg = np.meshgrid(tt, np.arange(lh), np.arange(lw), indexing="ij")
            block = np.stack([tg.ravel(), hg.ravel(), wg.ravel()]) + cur
            chunks.append(block)
            cur = int(block.max()) + 1
        if chunks:
            p = np.concatenate(chunks, 1)
            pos[:, row, valid] = p
            deltas[row] = p.max() + 1 - valid.size
    return pos.astype(np.int32), deltas.astype(np.int32)


def decode_positions(n_valid: np.ndarray, rope_deltas: np.ndarray, step: int | np.ndarray) -> np.ndarray:
    """(3, B, 1) positions of the token generated at ``step`` (0-based) after the prompt.

    Args:
      n_valid: (B,) count of real (mask 1) prompt tokens per row.
      rope_deltas: (B,) from get_rope_index.
      step: decode step, scalar or (B,).

    Returns:
      (3, B, 1) int32. Works on numpy or jax arrays alike (only + and broadcasting).
    """
    p = n_valid + rope_deltas + step  # (B,)
    return (p[None, :, None] + 0 * np.zeros((3, 1, 1), np.int32)).astype(np.int32)
