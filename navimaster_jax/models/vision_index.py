"""Host-side (NumPy) index arrays for the vision tower, computed from grid_thw.

Everything data-dependent about the vision tower lives here, so the tower itself is a jittable function
of fixed-shape arrays (qwen2_5_vl.md §2 steps 2, 4, 6):

* ``window_index`` (N/4,): merge-block permutation into window order (Qwen2.5-VL), identity for Qwen2-VL;
* ``reverse_index`` (N/4,): its inverse (argsort), applied after the merger;
* ``rot_pos`` (N, 2): [h, w] patch coordinates for the 2-D rotary, already in window order;
* ``full`` / ``window``: :class:`SegmentLayout` of the attention segments (window order). Attention is
  block-diagonal: full-attention blocks use one segment per image frame, window blocks one per non-empty
  window. Each layout packs the segments into a padded (n_segments, max_len) gather so attention costs
  Σ max_len² instead of N² (a 7B screenshot has ~4.8k patch rows but 256-row windows).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from navimaster_jax.models.config import VisionConfig


class SegmentLayout(NamedTuple):
    """Contiguous attention segments packed into padded blocks.

    gather (S, W): row index of slot j of segment s (padding slots repeat the segment's first row);
    valid (S, W): slot holds a real row; scatter (N,): flat slot (s·W + j) of every row.
    """

    gather: np.ndarray
    valid: np.ndarray
    scatter: np.ndarray


class VisionInputs(NamedTuple):
    """Index arrays for one vision forward (N = total patch rows)."""

    window_index: np.ndarray  # (N/4,)
    reverse_index: np.ndarray  # (N/4,)
    rot_pos: np.ndarray  # (N, 2)
    full: SegmentLayout
    window: SegmentLayout


def check_grid(grid_thw: np.ndarray, merge: int) -> np.ndarray:
    """Validate grid_thw (n, 3) of positive ints with h and w divisible by the merge size."""
    g = np.asarray(grid_thw)
    if g.ndim != 2 or g.shape[1] != 3 or not np.issubdtype(g.dtype, np.integer):
        raise ValueError(f"grid_thw must be an integer array of shape (n_images, 3), got {g.shape} {g.dtype}")
    if (g <= 0).any() or (g[:, 1:] % merge).any():
        raise ValueError(
            f"grid_thw rows must be positive with h, w divisible by spatial_merge_size={merge}: {g.tolist()}"
        )
    return g.astype(np.int64)


def rotary_positions(grid_thw: np.ndarray, merge: int) -> np.ndarray:
    """(N, 2) [h, w] coordinates in pixel_values row order (2x2 merge blocks in raster order)."""
    out = []
    for t, h, w in grid_thw:
        hh, ww = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        blk = (h // merge, merge, w // merge, merge)
        hh = hh.reshape(blk).transpose(0, 2, 1, 3).reshape(-1)
        ww = ww.reshape(blk).transpose(0, 2, 1, 3).reshape(-1)
        out.append(np.tile(np.stack([hh, ww], -1), (t, 1)))
    return np.concatenate(out, 0)


def window_index(
    grid_thw: np.ndarray, merge: int, window_size: int, patch_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """HF ``get_vision_window_index``: merge-block permutation and cumulative window lengths (patch rows).

    A whole empty window row/column is padded in when the merged grid is divisible by the window (HF pads
    ``vws - n % vws``, never 0); the empty windows vanish when zero-length windows are dropped.
    """
    vws = window_size // merge // patch_size
    unit = merge * merge
    index, cu, offset = [], [0], 0
    for t, h, w in grid_thw:
        lh, lw = h // merge, w // merge
        idx = np.arange(t * lh * lw).reshape(t, lh, lw)
        ph, pw = vws - lh % vws, vws - lw % vws
        nh, nw = (lh + ph) // vws, (lw + pw) // vws
        pad = np.pad(idx, ((0, 0), (0, ph), (0, pw)), constant_values=-100)
        pad = pad.reshape(t, nh, vws, nw, vws).transpose(0, 1, 3, 2, 4).reshape(t, nh * nw, vws * vws)
        lens = (pad != -100).sum(-1).reshape(-1)
        flat = pad.reshape(-1)
        index.append(flat[flat != -100] + offset)
        cu.extend((np.cumsum(lens) * unit + cu[-1]).tolist())
        offset += t * lh * lw
    cu = np.asarray(cu, np.int64)
    keep = np.concatenate([[True], cu[1:] != cu[:-1]])  # unique_consecutive
    return np.concatenate(index), cu[keep]


def segment_layout(cu: np.ndarray) -> SegmentLayout:
    """Pack the segments with cumulative boundaries cu = [0, …, N] (no empty segments) into blocks."""
    starts, lens = cu[:-1], np.diff(cu)
    width = int(lens.max())
    slot = np.arange(width)[None, :]  # (1, W)
    valid = slot < lens[:, None]  # (S, W)
    gather = np.where(valid, starts[:, None] + slot, starts[:, None])
    seg = np.repeat(np.arange(lens.size), lens)  # (N,)
    scatter = seg * width + (np.arange(int(cu[-1])) - starts[seg])
    return SegmentLayout(gather.astype(np.int32), valid, scatter.astype(np.int32))


def vision_inputs(grid_thw: np.ndarray, cfg: VisionConfig) -> VisionInputs:
    """All index arrays for a vision forward over the images described by grid_thw.

    Args:
      grid_thw: (n_images, 3) int (t, h, w) in patch units, images in pixel_values order.
      cfg: the vision config (window_size None means no window attention: Qwen2-VL).

    Returns:
      VisionInputs with int32 arrays.
    """
    g = check_grid(grid_thw, cfg.merge_size)
    n = int((g[:, 0] * g[:, 1] * g[:, 2]).sum())
    unit = cfg.merge_size**2
    cu_full = np.concatenate([[0], np.cumsum(np.repeat(g[:, 1] * g[:, 2], g[:, 0]))])
    pos = rotary_positions(g, cfg.merge_size)  # (N, 2)
    if cfg.window_size is None:
        widx = np.arange(n // unit)
        cu_win = cu_full
    else:
        widx, cu_win = window_index(g, cfg.merge_size, cfg.window_size, cfg.patch_size)
    rows = (widx[:, None] * unit + np.arange(unit)).reshape(-1)  # patch-row permutation
    return VisionInputs(
        window_index=widx.astype(np.int32),
        reverse_index=np.argsort(widx).astype(np.int32),
        rot_pos=pos[rows].astype(np.int32),
        full=segment_layout(cu_full),
        window=segment_layout(cu_win),
    )
