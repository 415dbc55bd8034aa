"""Stand-in model directories: determinism, the transformers layout, loading through both stacks, tokenizer,
the make_standin CLI and the workflow's stand-in stage."""

import dataclasses
import hashlib
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import load_file

from navimaster_jax.models import loading, standin
from navimaster_jax.models.tokenizer import QWEN2_VL_CHAT_TEMPLATE, SPECIAL_TOKENS
from navimaster_jax.workflows import config as workflow_config
from navimaster_jax.workflows import standin as workflow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _saved_key(k: str) -> str:
    """transformers 5 in-memory key → the saved (hub) key."""
    return re.sub(r"^model\.language_model\.", "model.", re.sub(r"^model\.visual\.", "visual.", k))


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return standin.write_standin(tmp_path_factory.mktemp("tiny"), "tiny", seed=0)


@pytest.fixture(scope="module")
def hf_model(tiny_dir):
    import torch

    torch.set_num_threads(2)
    from transformers import Qwen2_5_VLForConditionalGeneration

    model, info = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_dir, output_loading_info=True)
    return model, info


@pytest.fixture(scope="module")
def hf_tokenizer(tiny_dir):
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(tiny_dir)


def test_other_seed_changes_weights_only(tiny_dir):
    p = standin.get_preset("tiny")
    on_disk = load_file(os.path.join(tiny_dir, "model.safetensors"))
    same, other = standin.random_weights(p, seed=0), standin.random_weights(p, seed=1)
    assert all(np.array_equal(on_disk[k], same[k]) for k in on_disk)
    assert not np.array_equal(on_disk["model.embed_tokens.weight"], other["model.embed_tokens.weight"])


def test_transformers_loads_with_no_missing_keys(tiny_dir, hf_model):
    model, info = hf_model
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    ours = load_file(os.path.join(tiny_dir, "model.safetensors"))
    theirs = {_saved_key(k): v.detach().numpy() for k, v in model.state_dict().items()}
    assert sorted(ours) == sorted(theirs)
    for k, v in ours.items():
        assert v.dtype == np.float32 and v.shape == theirs[k].shape, k
        np.testing.assert_array_equal(v, theirs[k], err_msg=k)
    assert standin.num_parameters(standin.get_preset("tiny")) == sum(p.numel() for p in model.parameters())


def test_layout_equals_what_save_pretrained_writes(tiny_dir, hf_model, tmp_path):
    model, _ = hf_model
    model.save_pretrained(tmp_path)
    saved = load_file(os.path.join(tmp_path, "model.safetensors"))
    ours = load_file(os.path.join(tiny_dir, "model.safetensors"))
    assert {k: v.shape for k, v in saved.items()} == {k: v.shape for k, v in ours.items()}
    with open(os.path.join(tmp_path, "config.json")) as f:
        hf_cfg = json.load(f)
    with open(os.path.join(tiny_dir, "config.json")) as f:
        our_cfg = json.load(f)
    hf_cfg.pop("transformers_version")
    assert our_cfg == hf_cfg


def test_weight_init_statistics():
    p = standin.get_preset("tiny")
    w = standin.random_weights(p, seed=3)
    assert (w["model.norm.weight"] == 1).all() and (w["visual.blocks.0.attn.qkv.bias"] == 0).all()
    emb = w["model.embed_tokens.weight"]
    assert abs(emb.std() - 0.02) < 0.001 and abs(emb.mean()) < 0.001
    assert not np.array_equal(
        w["model.layers.0.mlp.up_proj.weight"], w["model.layers.0.mlp.gate_proj.weight"]
    )


@pytest.mark.parametrize("name", sorted(standin.PRESETS))
def test_preset_configs_are_consistent(name):
    p = standin.get_preset(name)
    cfg = standin.hf_config(p)
    text, vision = cfg["text_config"], cfg["vision_config"]
    head_dim = text["hidden_size"] // text["num_attention_heads"]
    assert sum(text["rope_parameters"]["mrope_section"]) == head_dim // 2
    assert vision["out_hidden_size"] == text["hidden_size"]
    assert all(0 <= i < vision["depth"] for i in vision["fullatt_block_indexes"])
    assert vision["window_size"] % (vision["patch_size"] * vision["spatial_merge_size"]) == 0
    ids = [
        cfg[k] for k in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id")
    ]
    assert max(ids) < text["vocab_size"]


def test_standin_preset_size_and_vocabulary():
    p = standin.get_preset("standin")
    assert 1.5e6 <= standin.num_parameters(p) <= 2.5e6
    tok = standin.build_bpe_tokenizer(p.vocab_size)
    assert tok.get_vocab_size() == p.vocab_size == 4096
    assert not any(t.startswith("<|reserved_") for t in tok.get_vocab())  # the corpus fills the BPE part
    prompt = 'You are a Navigation Robot. <think> The sofa is left. </think> <answer>[{"action": "turn_left"}]</answer>'
    assert len(tok.encode(prompt).ids) < len(prompt) / 3  # compact: ~4+ characters per token


def test_bad_presets_fail_clearly():
    with pytest.raises(ValueError, match="known presets"):
        standin.get_preset("huge")
    bad = dataclasses.replace(standin.get_preset("tiny"), fullatt_block_indexes=(5,))
    with pytest.raises(ValueError, match="fullatt_block_indexes"):
        standin.hf_config(bad)
    with pytest.raises(ValueError, match="vocab_size"):
        standin.build_bpe_tokenizer(100)
    # The workflow's config offers exactly these presets and names them when given another.
    assert set(workflow_config.PRESETS) == set(standin.PRESETS)
    with pytest.raises(ValueError, match=r"preset must be one of \['standin', 'tiny'\], got 'huge'"):
        workflow_config.PipelineConfig(preset="huge")


def test_tokenizer_loads_in_transformers_and_matches(tiny_dir, hf_tokenizer):
    from tokenizers import Tokenizer

    raw = Tokenizer.from_file(os.path.join(tiny_dir, "tokenizer.json"))
    with open(os.path.join(tiny_dir, "config.json")) as f:
        cfg = json.load(f)
    assert len(hf_tokenizer) == cfg["text_config"]["vocab_size"]
    text = (
        'Hello wörld\n\n <think> 12 cafés</think> <answer>[{"action": "click", "point": [378, 871]}]</answer>'
    )
    assert hf_tokenizer(text)["input_ids"] == raw.encode(text).ids
    assert hf_tokenizer.chat_template == QWEN2_VL_CHAT_TEMPLATE
    assert hf_tokenizer.eos_token == "<|im_end|>" and hf_tokenizer.pad_token == "<|endoftext|>"
    ids = {t: hf_tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    assert ids["<|image_pad|>"] == cfg["image_token_id"] and ids["<|video_pad|>"] == cfg["video_token_id"]
    assert ids["<|vision_start|>"] == cfg["vision_start_token_id"]
    assert ids["<|vision_end|>"] == cfg["vision_end_token_id"]
    with open(os.path.join(tiny_dir, "generation_config.json")) as f:
        assert json.load(f)["eos_token_id"] == [ids["<|im_end|>"], ids["<|endoftext|>"]]


def test_special_tokens_atomic_and_think_tags_plain(hf_tokenizer):
    for t in SPECIAL_TOKENS:
        assert len(hf_tokenizer(f"a{t}b", add_special_tokens=False)["input_ids"]) == 3, t
    assert len(hf_tokenizer("<|image_pad|>" * 5)["input_ids"]) == 5
    for tag in ("<think>", "</think>", "<answer>", "</answer>"):
        assert tag not in hf_tokenizer.all_special_tokens
        assert hf_tokenizer.decode(hf_tokenizer(tag)["input_ids"], skip_special_tokens=True) == tag
    stripped = hf_tokenizer.decode(
        hf_tokenizer("<|im_start|>x<think>y</think><|im_end|>")["input_ids"], skip_special_tokens=True
    )
    assert stripped == "x<think>y</think>"


@settings(max_examples=60, deadline=None)
@given(st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=80))
def test_tokenizer_round_trips_text(hf_tokenizer, text):
    import unicodedata

    ids = hf_tokenizer(text)["input_ids"]
    assert hf_tokenizer.decode(ids) == unicodedata.normalize("NFC", text)  # Qwen normalises to NFC


def test_image_processor_files_load_in_transformers(tiny_dir):
    from transformers import AutoImageProcessor

    ip = AutoImageProcessor.from_pretrained(tiny_dir)
    p = standin.get_preset("tiny")
    assert (ip.size["shortest_edge"], ip.size["longest_edge"]) == (p.min_pixels, p.max_pixels)
    assert ip.patch_size == 14 and ip.merge_size == 2 and ip.temporal_patch_size == 2


def test_loads_through_load_pretrained(tiny_dir):
    _, config = loading.load_pretrained(tiny_dir)
    p = standin.get_preset("tiny")
    assert config.text.vocab_size == p.vocab_size and config.text.hidden_size == p.hidden_size
    assert config.vision.depth == p.vision_depth


@pytest.mark.e2e
def test_make_standin_cli_is_byte_identical_across_processes(tiny_dir, tmp_path):
    env = {**os.environ, "PYTHONPATH": REPO}
    script = os.path.join(REPO, "experiments", "make_standin.py")
    out = subprocess.run(
        [sys.executable, script, "--preset=tiny", f"--out={tmp_path / 'cli'}", "--seed=0"],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert sorted(os.listdir(tmp_path / "cli")) == sorted(os.listdir(tiny_dir))
    for name in os.listdir(tiny_dir):  # weights AND the trained tokenizer: same bytes in a fresh process
        assert _digest(tmp_path / "cli" / name) == _digest(os.path.join(tiny_dir, name)), name
    bad = subprocess.run(
        [sys.executable, script, "--preset=huge", f"--out={tmp_path}"], env=env, capture_output=True
    )
    assert bad.returncode != 0 and b"preset" in bad.stderr


def test_workflow_stage_writes_the_same_standin_once(tiny_dir, tmp_path, monkeypatch):
    # Stage 1 of the stand-in workflow: the directory write_standin writes (same bytes), via a temporary
    # directory renamed into place, and a complete one is reused without writing.
    paths = workflow.Paths(str(tmp_path))
    out = workflow.ensure_standin(paths, workflow_config.PipelineConfig(preset="tiny"), log=lambda s: None)
    assert out == str(tmp_path / "standin") and sorted(os.listdir(tmp_path)) == ["standin"]
    assert sorted(os.listdir(out)) == sorted(os.listdir(tiny_dir))
    for name in os.listdir(tiny_dir):
        assert _digest(os.path.join(out, name)) == _digest(os.path.join(tiny_dir, name)), name

    def no_write(*a, **k):
        raise AssertionError("a complete stand-in must be reused")

    monkeypatch.setattr(standin, "write_standin", no_write)
    assert (
        workflow.ensure_standin(paths, workflow_config.PipelineConfig(preset="tiny"), log=lambda s: None)
        == out
    )


def test_workflow_stage_copies_a_base_and_refuses_another(tiny_dir, tmp_path):
    # pipeline.base_model: the base directory is copied into WORKDIR/standin with its fingerprint; a later
    # run of the same workdir with a different base is refused, naming both.
    import shutil

    base_root = tmp_path / "base"
    shutil.copytree(tiny_dir, base_root / "model")
    (base_root / "fingerprint.json").write_text(json.dumps({"fingerprint": "abc123"}))
    paths = workflow.Paths(str(tmp_path / "run"))
    pc = workflow_config.PipelineConfig(base_model=str(base_root / "model"))
    out = workflow.ensure_standin(paths, pc, log=lambda s: None)
    assert _digest(os.path.join(out, "model.safetensors")) == _digest(
        os.path.join(tiny_dir, "model.safetensors")
    )
    assert json.loads(open(os.path.join(out, "fingerprint.json")).read())["fingerprint"] == "abc123"
    (base_root / "fingerprint.json").write_text(json.dumps({"fingerprint": "def456"}))
    with pytest.raises(ValueError, match=r"abc123.*def456"):
        workflow.ensure_standin(paths, pc, log=lambda s: None)
    with pytest.raises(FileNotFoundError, match="base_model"):
        workflow.ensure_standin(paths, workflow_config.PipelineConfig(base_model=str(tmp_path / "nope")))
