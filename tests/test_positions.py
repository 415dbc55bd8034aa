"""Host get_rope_index against transformers' (Qwen2.5-VL and Qwen2-VL) exactly, plus hand cases and errors."""

from __future__ import annotations

import hf_oracle as O
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from navimaster_jax.models.positions import decode_positions, get_rope_index


@pytest.fixture(scope="module")
def hf_models():
    return {k: O.hf_model(O.config(k)).model for k in ("qwen2_5_vl", "qwen2_vl")}


def hf_rope_index(hf, ids, mask, img_grids, vid_grids=None, secs=None):
    import torch

    types = (ids == O.IMG).astype(np.int64) + 2 * (ids == O.VID).astype(np.int64)
    kw = {}
    if secs is not None:
        kw["second_per_grid_ts"] = torch.tensor(secs)
    pos, deltas = hf.get_rope_index(
        torch.from_numpy(ids),
        mm_token_type_ids=torch.from_numpy(types),
        image_grid_thw=torch.from_numpy(img_grids) if len(img_grids) else None,
        video_grid_thw=None if vid_grids is None else torch.from_numpy(vid_grids),
        attention_mask=None if mask is None else torch.from_numpy(mask),
        **kw,
    )
    return pos.numpy(), deltas.numpy()[:, 0]


grid = st.tuples(st.just(1), st.integers(1, 6).map(lambda x: 2 * x), st.integers(1, 6).map(lambda x: 2 * x))
item = st.one_of(st.integers(1, 5), grid)
rows = st.lists(st.lists(item, min_size=1, max_size=4), min_size=1, max_size=3)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=rows, use_mask=st.booleans(), kind=st.sampled_from(["qwen2_5_vl", "qwen2_vl"]))
def test_matches_hf_random_batches(hf_models, rows, use_mask, kind):
    """Random mixes of text runs and images of many sizes, left padded; mask given or not (no pads then)."""
    if not use_mask:
        rows = rows[:1]  # without a mask HF counts pads as text: only compare an unpadded row
    ids, mask, grids, _ = O.build_batch(rows)
    m = mask if use_mask else None
    ours_pos, ours_d = get_rope_index(
        ids, image_token_id=O.IMG, video_token_id=O.VID, image_grid_thw=grids, attention_mask=m
    )
    ref_pos, ref_d = hf_rope_index(hf_models[kind], ids, m, grids)
    np.testing.assert_array_equal(ours_pos, ref_pos)
    np.testing.assert_array_equal(ours_d, ref_d)


def test_worked_example_from_reference():
    ids = np.array([[5, 6, 7, O.VSTART] + [O.IMG] * 12 + [O.VEND, 8, 9, 10]])
    pos, d = get_rope_index(ids, image_token_id=O.IMG, image_grid_thw=np.array([[1, 6, 8]]))
    assert pos[0, 0].tolist() == [0, 1, 2, 3] + [4] * 12 + [8, 9, 10, 11]
    assert pos[1, 0].tolist() == [0, 1, 2, 3] + [4] * 4 + [5] * 4 + [6] * 4 + [8, 9, 10, 11]
    assert pos[2, 0].tolist() == [0, 1, 2, 3] + [4, 5, 6, 7] * 3 + [8, 9, 10, 11]
    assert d.tolist() == [-8]


def test_text_only_left_padding_is_cumsum_minus_one():
    ids = np.array([[0, 0, 5, 6, 7], [5, 6, 7, 8, 9]])
    mask = (np.arange(5) >= np.array([[2], [0]])).astype(int)
    pos, d = get_rope_index(ids, image_token_id=O.IMG, attention_mask=mask)
    np.testing.assert_array_equal(pos[0], [[0, 0, 0, 1, 2], [0, 1, 2, 3, 4]])
    np.testing.assert_array_equal(pos, np.broadcast_to(pos[:1], pos.shape))
    assert d.tolist() == [0, 0]


def test_video_grids_qwen25_temporal_stride(hf_models):
    """Qwen2.5-VL video: temporal positions step by tokens_per_second · second_per_grid_t (truncated)."""
    ids, mask, _, _ = O.build_batch([[3, (1, 4, 4), 2]])
    ids = np.concatenate([ids, [[O.VSTART] + [O.VID] * 12 + [O.VEND, 7]]], 1)  # video grid (3, 4, 4)
    mask = np.ones_like(ids)
    img, vid = np.array([[1, 4, 4]]), np.array([[3, 4, 4]])
    ours = get_rope_index(
        ids,
        image_token_id=O.IMG,
        video_token_id=O.VID,
        image_grid_thw=img,
        video_grid_thw=vid,
        attention_mask=mask,
        tokens_per_second=2,
        second_per_grid_ts=np.array([0.75]),
    )
    ref = hf_rope_index(hf_models["qwen2_5_vl"], ids, mask, img, vid, secs=[0.75])
    np.testing.assert_array_equal(ours[0], ref[0])
    np.testing.assert_array_equal(ours[1], ref[1])


def test_decode_positions_continue_the_prompt():
    """Appending text tokens to a prompt and recomputing gives exactly decode_positions' values."""
    ids, mask, grids, _ = O.build_batch([[3, (1, 4, 6), 2], [4]])
    _, d = get_rope_index(ids, image_token_id=O.IMG, image_grid_thw=grids, attention_mask=mask)
    ext = np.concatenate([ids, np.full((2, 3), 7)], 1)
    emask = np.concatenate([mask, np.ones((2, 3), int)], 1)
    full, _ = get_rope_index(ext, image_token_id=O.IMG, image_grid_thw=grids, attention_mask=emask)
    for t in range(3):
        np.testing.assert_array_equal(
            decode_positions(mask.sum(1), d, t)[..., 0], full[:, :, ids.shape[1] + t]
        )


def test_bad_inputs():
    ids = np.array([[5, O.VSTART] + [O.IMG] * 4 + [O.VEND]])
    with pytest.raises(ValueError, match="image_grid_thw"):
        get_rope_index(ids, image_token_id=O.IMG)
    with pytest.raises(ValueError, match="does not match grid"):
        get_rope_index(ids, image_token_id=O.IMG, image_grid_thw=np.array([[1, 4, 6]]))
    with pytest.raises(ValueError, match="attention_mask shape"):
        get_rope_index(
            ids, image_token_id=O.IMG, image_grid_thw=np.array([[1, 4, 4]]), attention_mask=ids[:, :3]
        )
    with pytest.raises(ValueError, match=r"\(B, L\)"):
        get_rope_index(ids[0], image_token_id=O.IMG)


# ------------------------------------------------------------------ vision tower host indices (vision_index.py)


def test_window_index_worked_example():
    from navimaster_jax.models.vision_index import window_index

    idx, cu = window_index(np.array([[1, 6, 8]]), merge=2, window_size=56, patch_size=14)
    assert idx.tolist() == [0, 1, 4, 5, 2, 3, 6, 7, 8, 9, 10, 11]
    assert cu.tolist() == [0, 16, 32, 40, 48]


@settings(max_examples=25, deadline=None)
@given(
    grids=st.lists(
        st.tuples(
            st.integers(1, 2), st.integers(1, 9).map(lambda x: 2 * x), st.integers(1, 9).map(lambda x: 2 * x)
        ),
        min_size=1,
        max_size=3,
    ),
    window=st.sampled_from([28, 56, 112]),
)
def test_vision_indices_match_hf_and_layouts_are_exact(grids, window):
    import torch
    from transformers.vision_utils import (
        get_vision_cu_seqlens,
        get_vision_position_ids,
        get_vision_window_index,
    )

    from navimaster_jax.models.config import from_hf_dict
    from navimaster_jax.models.vision_index import rotary_positions, vision_inputs, window_index

    g = np.array(grids)
    tg = torch.from_numpy(g)
    idx, cu = window_index(g, merge=2, window_size=window, patch_size=14)
    ref_idx, ref_cu = get_vision_window_index(tg, spatial_merge_size=2, window_size=window, patch_size=14)
    np.testing.assert_array_equal(idx, ref_idx.numpy())
    np.testing.assert_array_equal(cu, ref_cu.numpy())
    np.testing.assert_array_equal(rotary_positions(g, 2), get_vision_position_ids(tg, 2).numpy())
    vcfg = O.config("qwen2_5_vl")
    vcfg["vision_config"] = dict(vcfg["vision_config"], window_size=window)
    vi = vision_inputs(g, from_hf_dict(vcfg).vision)
    n = int((g[:, 0] * g[:, 1] * g[:, 2]).sum())
    np.testing.assert_array_equal(np.sort(vi.window_index), np.arange(n // 4))
    np.testing.assert_array_equal(vi.window_index[vi.reverse_index], np.arange(n // 4))
    for layout, bounds in ((vi.full, get_vision_cu_seqlens(tg).numpy()), (vi.window, cu)):
        seg_of_row = np.searchsorted(bounds[1:], np.arange(n), side="right")
        # scatter then gather is the identity on real rows, and every block holds one segment only
        np.testing.assert_array_equal(layout.gather.reshape(-1)[layout.scatter], np.arange(n))
        assert layout.valid.sum() == n
        blocks = seg_of_row[layout.gather]
        assert (blocks == blocks[:, :1]).all()
