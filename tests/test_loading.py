"""HF directory loading and export: config forms, key layouts, shards, tying, round trips, every error path."""

from __future__ import annotations

import copy
import json
import shutil

import hf_oracle as O
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file

from navimaster_jax.models import keymap
from navimaster_jax.models.config import ModelConfigError, from_hf_dict, to_hf_dict
from navimaster_jax.models.loading import WeightLoadError, export_hf, load_pretrained
from navimaster_jax.models.positions import get_rope_index


@pytest.fixture(autouse=True, scope="module")
def _highest_precision():
    """fp32 parity needs full-precision matmuls (TF32/bf16 passes on GPU/TPU); scoped to this module."""
    with jax.default_matmul_precision("highest"):
        yield


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """(HF model, its save_pretrained dir, config dict, tensors) for the untied Qwen2.5-VL tiny model."""
    hf = O.hf_model(O.config("qwen2_5_vl"), seed=1)
    d = tmp_path_factory.mktemp("src")
    hf.save_pretrained(d)
    (d / "tokenizer_config.json").write_text('{"model_max_length": 64}')
    (d / "preprocessor_config.json").write_text('{"min_pixels": 3136}')
    return hf, d, json.loads((d / "config.json").read_text()), load_file(d / "model.safetensors")


def flat_params(model) -> dict:
    return {k: np.asarray(v.get_value()) for k, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def assert_same_params(a, b):
    pa, pb = flat_params(a), flat_params(b)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert pa[k].dtype == pb[k].dtype, k
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=str(k))


def write_dir(path, cfg: dict, tensors: dict):
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(cfg))
    save_file(tensors, str(path / "model.safetensors"), metadata={"format": "pt"})
    return path


@pytest.fixture(scope="module")
def base(saved):
    return load_pretrained(saved[1])


def test_weights_equal_checkpoint_exactly(saved, base):
    _, _, _, tensors = saved
    model, cfg = base
    params = flat_params(model)
    for key, arr in tensors.items():
        path, transform = keymap.hf_to_path(key)
        np.testing.assert_array_equal(params[path], keymap.to_jax(arr, transform), err_msg=key)
        np.testing.assert_array_equal(keymap.to_hf(params[path], transform, cfg), arr, err_msg=key)
    assert len(params) == len(tensors)


def flat_form(nested: dict, legacy_rope: bool = True) -> dict:
    """The hub's flat layout: text fields at the root, legacy rope_scaling + root rope_theta."""
    d = {k: v for k, v in nested.items() if k != "text_config"}
    t = dict(nested["text_config"])
    t.pop("model_type")
    rp = t.pop("rope_parameters")
    if legacy_rope:
        t["rope_scaling"] = {"type": "mrope", "mrope_section": rp["mrope_section"]}
        t["rope_theta"] = rp["rope_theta"]
    d.update(t)
    return d


def test_three_config_forms_parse_identically(saved):
    from transformers import Qwen2_5_VLConfig

    nested = saved[2]
    legacy = copy.deepcopy(nested)
    rp = legacy["text_config"].pop("rope_parameters")
    legacy["text_config"]["rope_scaling"] = {
        "type": "mrope",
        "mrope_section": rp["mrope_section"],
        "rope_theta": rp["rope_theta"],
    }
    flat = flat_form(nested)
    ours = [from_hf_dict(d) for d in (nested, legacy, flat)]
    assert ours[0] == ours[1] == ours[2]
    # transformers reads the flat form the same way
    hf = Qwen2_5_VLConfig(**{k: v for k, v in flat.items() if k != "model_type"}).text_config
    assert hf.rope_parameters["mrope_section"] == list(ours[2].text.mrope_section)
    assert hf.hidden_size == ours[2].text.hidden_size and hf.rms_norm_eps == ours[2].text.rms_norm_eps
    assert from_hf_dict(to_hf_dict(ours[0])) == ours[0]


HUB_7B = {  # Qwen2.5-VL-7B-Instruct config.json as on the hub (flat text fields, legacy rope_scaling)
    "architectures": ["Qwen2_5_VLForConditionalGeneration"],
    "model_type": "qwen2_5_vl",
    "attention_dropout": 0.0,
    "bos_token_id": 151643,
    "eos_token_id": 151645,
    "vision_start_token_id": 151652,
    "vision_end_token_id": 151653,
    "vision_token_id": 151654,
    "image_token_id": 151655,
    "video_token_id": 151656,
    "hidden_act": "silu",
    "hidden_size": 3584,
    "initializer_range": 0.02,
    "intermediate_size": 18944,
    "max_position_embeddings": 128000,
    "max_window_layers": 28,
    "num_attention_heads": 28,
    "num_hidden_layers": 28,
    "num_key_value_heads": 4,
    "rms_norm_eps": 1e-06,
    "rope_theta": 1000000.0,
    "sliding_window": 32768,
    "tie_word_embeddings": False,
    "torch_dtype": "bfloat16",
    "use_cache": True,
    "use_sliding_window": False,
    "vocab_size": 152064,
    "vision_config": {
        "depth": 32,
        "hidden_act": "silu",
        "hidden_size": 1280,
        "intermediate_size": 3420,
        "num_heads": 16,
        "in_chans": 3,
        "out_hidden_size": 3584,
        "patch_size": 14,
        "spatial_merge_size": 2,
        "spatial_patch_size": 14,
        "window_size": 112,
        "fullatt_block_indexes": [7, 15, 23, 31],
        "tokens_per_second": 2,
        "temporal_patch_size": 2,
    },
    "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]},
}


def test_hub_7b_config_and_3b_tied_and_qwen2_vl():
    c = from_hf_dict(HUB_7B)
    assert (c.text.hidden_size, c.text.num_layers, c.text.num_heads, c.text.num_kv_heads) == (3584, 28, 28, 4)
    assert c.text.head_dim == 128 and c.text.mrope_section == (16, 24, 24) and c.text.rope_theta == 1e6
    assert c.text.rms_norm_eps == 1e-6 and not c.tie_word_embeddings
    v = c.vision
    assert (v.width, v.mlp_dim, v.out_dim, v.head_dim, v.patch_dim, v.window_size) == (
        1280,
        3420,
        3584,
        80,
        1176,
        112,
    )
    assert v.fullatt_block_indexes == (7, 15, 23, 31) and v.in_channels == 3
    three_b = dict(
        HUB_7B,
        hidden_size=2048,
        num_hidden_layers=36,
        num_attention_heads=16,
        num_key_value_heads=2,
        intermediate_size=11008,
        vocab_size=151936,
        tie_word_embeddings=True,
        vision_config=dict(HUB_7B["vision_config"], out_hidden_size=2048),
    )
    assert from_hf_dict(three_b).tie_word_embeddings
    q2 = dict(
        HUB_7B,
        model_type="qwen2_vl",
        vision_config={
            "depth": 32,
            "embed_dim": 1280,
            "mlp_ratio": 4,
            "num_heads": 16,
            "in_chans": 3,
            "hidden_size": 3584,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "spatial_patch_size": 14,
            "temporal_patch_size": 2,
        },
    )
    v2 = from_hf_dict(q2).vision
    assert (v2.width, v2.mlp_dim, v2.out_dim, v2.window_size, v2.hidden_act) == (
        1280,
        5120,
        3584,
        None,
        "quick_gelu",
    )
    with pytest.raises(ModelConfigError, match="use_sliding_window"):
        from_hf_dict(dict(HUB_7B, use_sliding_window=True))
    assert from_hf_dict(dict(HUB_7B, num_key_value_heads=None)).text.num_kv_heads == 28


def test_flat_config_dir_loads_same_weights(saved, base, tmp_path):
    _, _, nested, tensors = saved
    m, _ = load_pretrained(write_dir(tmp_path, flat_form(nested), tensors))
    assert_same_params(m, base[0])


def test_in_memory_key_layout(saved, base, tmp_path):
    _, _, nested, tensors = saved
    renamed = {
        ("model.language_model." + k[6:])
        if k.startswith("model.")
        else ("model." + k)
        if k.startswith("visual.")
        else k: v
        for k, v in tensors.items()
    }
    assert any(k.startswith("model.visual.") for k in renamed)
    m, _ = load_pretrained(write_dir(tmp_path, nested, renamed))
    assert_same_params(m, base[0])


def test_sharded_index(saved, base, tmp_path):
    _, _, nested, tensors = saved
    keys = sorted(tensors)
    shards = {"model-00001-of-00002.safetensors": keys[::2], "model-00002-of-00002.safetensors": keys[1::2]}
    tmp_path.joinpath("config.json").write_text(json.dumps(nested))
    for name, ks in shards.items():
        save_file({k: tensors[k] for k in ks}, str(tmp_path / name), metadata={"format": "pt"})
    wmap = {k: name for name, ks in shards.items() for k in ks}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": wmap}))
    m, _ = load_pretrained(tmp_path)
    assert_same_params(m, base[0])
    # a shard listed in the index but absent is named
    (tmp_path / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(WeightLoadError, match=r"model-00002-of-00002.safetensors: shard listed"):
        load_pretrained(tmp_path)


def test_tied_embeddings_without_lm_head(saved, tmp_path):
    _, _, nested, tensors = saved
    cfg = dict(nested, tie_word_embeddings=True)
    no_head = {k: v for k, v in tensors.items() if k != "lm_head.weight"}
    m, c = load_pretrained(write_dir(tmp_path / "a", cfg, no_head))
    assert c.tie_word_embeddings and m.lm_head is None
    np.testing.assert_array_equal(m.lm_head_weight(), tensors["model.embed_tokens.weight"].T)
    m2, _ = load_pretrained(write_dir(tmp_path / "b", cfg, tensors))  # a stray lm_head is ignored when tied
    assert_same_params(m, m2)


@pytest.mark.slow
def test_round_trip_and_dtype_on_load(saved, base, tmp_path):
    model, cfg = base
    export_hf(model, cfg, tmp_path / "f32", source_dir=saved[1])
    again, cfg2 = load_pretrained(tmp_path / "f32")
    assert cfg2 == cfg
    assert_same_params(again, model)
    assert json.loads((tmp_path / "f32/tokenizer_config.json").read_text()) == {"model_max_length": 64}
    assert (tmp_path / "f32/preprocessor_config.json").is_file()
    # bf16: load as bf16, export bf16, reload: identical bf16 arrays
    m16, _ = load_pretrained(saved[1], dtype=jnp.bfloat16)
    export_hf(m16, cfg, tmp_path / "bf16")
    assert load_file(tmp_path / "bf16/model.safetensors")["lm_head.weight"].dtype == ml_dtypes.bfloat16
    assert json.loads((tmp_path / "bf16/config.json").read_text())["dtype"] == "bfloat16"
    back, _ = load_pretrained(tmp_path / "bf16", dtype=jnp.bfloat16)
    assert_same_params(back, m16)
    # a bf16 checkpoint loaded as float32 holds exactly the bf16 values
    up, _ = load_pretrained(tmp_path / "bf16", dtype=jnp.float32)
    for (k, a), (_, b) in zip(sorted(flat_params(up).items()), sorted(flat_params(m16).items())):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, b.astype(np.float32), err_msg=str(k))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["qwen2_5_vl", "qwen2_vl"])
def test_export_loads_in_transformers_with_same_logits(kind, saved, base, tmp_path):
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2VLForConditionalGeneration

    if kind == "qwen2_5_vl":
        hf_src, (model, cfg), cls = saved[0], base, Qwen2_5_VLForConditionalGeneration
    else:
        hf_src, cls = O.hf_model(O.config(kind), seed=2), Qwen2VLForConditionalGeneration
        hf_src.save_pretrained(tmp_path / "src")
        model, cfg = load_pretrained(tmp_path / "src")
    export_hf(model, cfg, tmp_path / "out")
    hf = cls.from_pretrained(tmp_path / "out").eval()
    src_sd, out_sd = hf_src.state_dict(), hf.state_dict()
    assert src_sd.keys() == out_sd.keys()
    for k in src_sd:
        assert torch.equal(src_sd[k], out_sd[k]), k
    ids, mask, grids, pv = O.build_batch([[2, (1, 4, 6), 3]], seed=3)
    ref, _, _ = O.hf_forward(hf, ids, mask, grids, pv)
    pos, _ = get_rope_index(ids, image_token_id=O.IMG, image_grid_thw=grids, attention_mask=mask)
    logits, _ = model(ids, pos, mask, model.encode_images(jnp.asarray(pv), grids))
    assert np.abs(np.asarray(logits) - ref).max() <= 1e-4 * np.abs(ref).max()


# ---------------------------------------------------------------------------------------------- errors


def test_missing_paths(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"model directory not found"):
        load_pretrained(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=r"config.json not found"):
        load_pretrained(tmp_path)


def test_bad_config(saved, tmp_path):
    _, _, nested, tensors = saved
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ModelConfigError, match=r"config.json: not valid JSON"):
        load_pretrained(tmp_path)
    cases = [
        (
            {"text_config": {k: v for k, v in nested["text_config"].items() if k != "hidden_size"}},
            "missing field text_config.hidden_size",
        ),
        ({"model_type": "llama"}, "model_type"),
        ({"text_config": dict(nested["text_config"], num_key_value_heads=3)}, "num_key_value_heads=3"),
        (
            {
                "text_config": dict(
                    nested["text_config"],
                    rope_parameters={"rope_type": "default", "mrope_section": [2, 2, 2]},
                )
            },
            "mrope_section",
        ),
        (
            {"vision_config": dict(nested["vision_config"], fullatt_block_indexes=[7])},
            "fullatt_block_indexes",
        ),
        ({"vision_config": dict(nested["vision_config"], out_hidden_size=32)}, "out_hidden_size"),
        ({"image_token_id": 1000}, "image_token_id=1000"),
    ]
    for over, msg in cases:
        write_dir(tmp_path, dict(nested, **over), tensors)
        with pytest.raises(ModelConfigError, match=msg):
            load_pretrained(tmp_path)


def test_pickle_only_and_no_weights_refused(saved, tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(saved[2]))
    with pytest.raises(WeightLoadError, match=r"no weights"):
        load_pretrained(tmp_path)
    (tmp_path / "pytorch_model.bin").write_bytes(b"\x80\x02pickle")
    with pytest.raises(WeightLoadError, match=r"only pickle weights found \(pytorch_model.bin\)"):
        load_pretrained(tmp_path)


def test_missing_unexpected_and_misshaped_are_listed_together(saved, tmp_path):
    _, _, nested, tensors = saved
    bad = dict(tensors)
    del bad["model.layers.1.mlp.up_proj.weight"]
    bad["model.layers.0.self_attn.extra.weight"] = np.zeros((2, 2), np.float32)
    bad["visual.blocks.0.attn.qkv.weight"] = np.zeros((95, 32), np.float32)
    with pytest.raises(WeightLoadError) as e:
        load_pretrained(write_dir(tmp_path, nested, bad))
    probs = e.value.problems
    assert len(probs) == 3, probs
    msg = str(e.value)
    assert "missing tensor model.layers.1.mlp.up_proj.weight" in msg
    assert "unexpected tensor model.layers.0.self_attn.extra.weight" in msg
    assert "visual.blocks.0.attn.qkv.weight has shape [95, 32], config.json expects [96, 32]" in msg


def test_config_not_matching_weights(saved, tmp_path):
    _, _, nested, tensors = saved
    more_layers = dict(nested, text_config=dict(nested["text_config"], num_hidden_layers=3))
    with pytest.raises(WeightLoadError, match=r"missing tensor model.layers.2.self_attn.q_proj.weight"):
        load_pretrained(write_dir(tmp_path / "a", more_layers, tensors))
    fewer = dict(nested, text_config=dict(nested["text_config"], num_hidden_layers=1))
    with pytest.raises(WeightLoadError, match=r"unexpected tensor model.layers.1.mlp.up_proj.weight"):
        load_pretrained(write_dir(tmp_path / "b", fewer, tensors))
    wider = dict(nested, text_config=dict(nested["text_config"], intermediate_size=64))
    with pytest.raises(
        WeightLoadError, match=r"gate_proj.weight has shape \[96, 64\], config.json expects \[64, 64\]"
    ):
        load_pretrained(write_dir(tmp_path / "c", wider, tensors))
    untied_no_head = {k: v for k, v in tensors.items() if k != "lm_head.weight"}
    with pytest.raises(WeightLoadError, match=r"missing tensor lm_head.weight"):
        load_pretrained(write_dir(tmp_path / "d", nested, untied_no_head))


def test_truncated_and_corrupt_files(saved, tmp_path):
    _, src, nested, _ = saved
    shutil.copytree(src, tmp_path / "t")
    f = tmp_path / "t/model.safetensors"
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(WeightLoadError, match=r"model.safetensors: unreadable or corrupt safetensors file"):
        load_pretrained(tmp_path / "t")
    (tmp_path / "c").mkdir()
    (tmp_path / "c/config.json").write_text(json.dumps(nested))
    (tmp_path / "c/model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage}")
    with pytest.raises(WeightLoadError, match=r"corrupt"):
        load_pretrained(tmp_path / "c")


def test_non_float_tensor_is_named(saved, tmp_path):
    _, _, nested, tensors = saved
    bad = dict(tensors, **{"model.norm.weight": tensors["model.norm.weight"].astype(np.int32)})
    with pytest.raises(WeightLoadError, match=r"model.norm.weight has non-float dtype I32"):
        load_pretrained(write_dir(tmp_path, nested, bad))
