"""CPU stand-in models: HF-format Qwen2.5-VL directories with random weights and an offline tokenizer.

`write_standin(out_dir, preset, seed)` writes exactly what a Qwen2.5-VL hub checkout holds, so a stand-in
loads through the same code as Qwen2.5-VL-7B:

  config.json              nested text_config / vision_config, as transformers 5.27 `save_pretrained` writes
  model.safetensors        float32, hub key layout (`model.layers.*`, `visual.*`, `lm_head.weight`)
  tokenizer.json, vocab.json, merges.txt, tokenizer_config.json, chat_template.jinja
  generation_config.json   eos = [<|im_end|>, <|endoftext|>]
  preprocessor_config.json Qwen2VLImageProcessor fields, min/max pixels sized for a CPU

Weights: normal(0, 0.02) (HF's initializer_range) for matrices, ones for norms, zeros for biases, each
tensor drawn from its own generator seeded by (seed, crc32(name)), so the file is byte-identical for a seed.

The tokenizer is a byte-level BPE with Qwen2's exact pipeline (NFC, Qwen's split regex, byte-level BPE and
decoder: what transformers 5 `Qwen2Tokenizer` rebuilds from vocab + merges), trained on the built-in corpus
below (English words, digits, JSON punctuation, action names, the NaviMaster prompts), followed by the
Qwen special tokens with their real strings in Qwen's order. `<think>`/`<answer>` stay ordinary text.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import zlib
from typing import Any

import numpy as np
from safetensors.numpy import save_file
from tokenizers import AddedToken, Regex, Tokenizer, decoders, normalizers, pre_tokenizers, trainers
from tokenizers.models import BPE

from navimaster_jax.models.processor import CLIP_MEAN, CLIP_STD
from navimaster_jax.models.tokenizer import (
    ENDOFTEXT,
    IM_END,
    IMAGE_PAD,
    QWEN2_VL_CHAT_TEMPLATE,
    SPECIAL_TOKENS,
    VIDEO_PAD,
    VISION_END,
    VISION_START,
)

#: Qwen2 pre-tokenisation regex (transformers 5 `tokenization_qwen2.PRETOKENIZE_REGEX`).
PRETOKENIZE_REGEX = r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"""
INIT_STD = 0.02


@dataclasses.dataclass(frozen=True)
class StandinPreset:
    """Sizes of a stand-in model. Head dims: text hidden/heads, vision hidden/vision_heads."""

    vocab_size: int
    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    intermediate_size: int
    vision_depth: int
    vision_hidden: int
    vision_heads: int
    vision_intermediate: int
    fullatt_block_indexes: tuple[int, ...]
    window_size: int = 112
    min_pixels: int = 56 * 56
    max_pixels: int = 448 * 448
    max_position_embeddings: int = 32768
    tie_word_embeddings: bool = False


PRESETS: dict[str, StandinPreset] = {
    # ≈1.9 M parameters; the figures in cpu_perf_notes.md were measured on this shape.
    "standin": StandinPreset(
        vocab_size=4096, hidden_size=128, num_layers=4, num_heads=4, num_kv_heads=2, intermediate_size=256,
        vision_depth=2, vision_hidden=64, vision_heads=4, vision_intermediate=128, fullatt_block_indexes=(1,),
    ),
    # For tests. Vision depth 2 so both a window block and a full-attention block exist.
    "tiny": StandinPreset(
        vocab_size=1024, hidden_size=64, num_layers=2, num_heads=4, num_kv_heads=2, intermediate_size=128,
        vision_depth=2, vision_hidden=32, vision_heads=2, vision_intermediate=64, fullatt_block_indexes=(1,),
        max_pixels=224 * 224,
    ),
}  # fmt: skip


def mrope_section(head_dim: int) -> list[int]:
    """Qwen's 16:24:24 split of head_dim/2 rotary frequencies over (t, h, w), scaled to this head_dim."""
    half = head_dim // 2
    t = half // 4
    h = (half - t) // 2
    return [t, h, half - t - h]


def get_preset(name: str) -> StandinPreset:
    """The named preset; unknown names fail with the list of known ones."""
    if name not in PRESETS:
        raise ValueError(f"unknown stand-in preset {name!r}; known presets: {sorted(PRESETS)}")
    return PRESETS[name]


def hf_config(p: StandinPreset) -> dict[str, Any]:
    """config.json contents in the layout transformers 5.27 writes for `Qwen2_5_VLConfig`."""
    n_bpe = p.vocab_size - len(SPECIAL_TOKENS)  # ids of the special tokens follow the BPE vocabulary
    special = {t: n_bpe + i for i, t in enumerate(SPECIAL_TOKENS)}
    head_dim = p.hidden_size // p.num_heads
    if p.hidden_size % p.num_heads or p.num_heads % p.num_kv_heads:
        raise ValueError(
            f"hidden {p.hidden_size}, heads {p.num_heads}, kv heads {p.num_kv_heads} do not divide"
        )
    if any(not 0 <= i < p.vision_depth for i in p.fullatt_block_indexes):
        raise ValueError(
            f"fullatt_block_indexes {p.fullatt_block_indexes} outside vision depth {p.vision_depth}"
        )
    return {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "dtype": "float32",
        "image_token_id": special[IMAGE_PAD],
        "model_type": "qwen2_5_vl",
        "text_config": {
            "attention_dropout": 0.0,
            "bos_token_id": special[ENDOFTEXT],
            "dtype": "float32",
            "eos_token_id": special[IM_END],
            "hidden_act": "silu",
            "hidden_size": p.hidden_size,
            "initializer_range": INIT_STD,
            "intermediate_size": p.intermediate_size,
            "layer_types": ["full_attention"] * p.num_layers,
            "max_position_embeddings": p.max_position_embeddings,
            "max_window_layers": p.num_layers,
            "model_type": "qwen2_5_vl_text",
            "num_attention_heads": p.num_heads,
            "num_hidden_layers": p.num_layers,
            "num_key_value_heads": p.num_kv_heads,
            "pad_token_id": special[ENDOFTEXT],
            "rms_norm_eps": 1e-06,
            "rope_parameters": {
                "mrope_section": mrope_section(head_dim),
                "rope_theta": 1000000.0,
                "rope_type": "default",
            },
            "sliding_window": None,
            "use_cache": True,
            "use_sliding_window": False,
            "vocab_size": p.vocab_size,
        },
        "tie_word_embeddings": p.tie_word_embeddings,
        "video_token_id": special[VIDEO_PAD],
        "vision_config": {
            "depth": p.vision_depth,
            "dtype": "float32",
            "fullatt_block_indexes": list(p.fullatt_block_indexes),
            "hidden_act": "silu",
            "hidden_size": p.vision_hidden,
            "in_channels": 3,
            "initializer_range": INIT_STD,
            "intermediate_size": p.vision_intermediate,
            "model_type": "qwen2_5_vl_vision",
            "num_heads": p.vision_heads,
            "out_hidden_size": p.hidden_size,
            "patch_size": 14,
            "rope_parameters": {"rope_theta": 10000.0, "rope_type": "axial"},
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "tokens_per_second": 2,
            "window_size": p.window_size,
        },
        "vision_end_token_id": special[VISION_END],
        "vision_start_token_id": special[VISION_START],
    }


def weight_shapes(p: StandinPreset) -> dict[str, tuple[int, ...]]:
    """Every tensor of the checkpoint in the hub (saved) key layout, with its torch shape."""
    d, hd = p.hidden_size, p.hidden_size // p.num_heads
    dv, iv = p.vision_hidden, p.vision_intermediate
    shapes: dict[str, tuple[int, ...]] = {"visual.patch_embed.proj.weight": (dv, 3, 2, 14, 14)}
    for i in range(p.vision_depth):
        b = f"visual.blocks.{i}."
        shapes |= {b + "norm1.weight": (dv,), b + "norm2.weight": (dv,)}
        shapes |= {b + "attn.qkv.weight": (3 * dv, dv), b + "attn.qkv.bias": (3 * dv,)}
        shapes |= {b + "attn.proj.weight": (dv, dv), b + "attn.proj.bias": (dv,)}
        for name in ("gate_proj", "up_proj"):
            shapes |= {b + f"mlp.{name}.weight": (iv, dv), b + f"mlp.{name}.bias": (iv,)}
        shapes |= {b + "mlp.down_proj.weight": (dv, iv), b + "mlp.down_proj.bias": (dv,)}
    m = 4 * dv  # the merger concatenates a 2x2 block
    shapes |= {"visual.merger.ln_q.weight": (dv,), "visual.merger.mlp.0.weight": (m, m)}
    shapes |= {
        "visual.merger.mlp.0.bias": (m,),
        "visual.merger.mlp.2.weight": (d, m),
        "visual.merger.mlp.2.bias": (d,),
    }
    shapes["model.embed_tokens.weight"] = (p.vocab_size, d)
    q, kv = p.num_heads * hd, p.num_kv_heads * hd
    for i in range(p.num_layers):
        b = f"model.layers.{i}."
        shapes |= {b + "self_attn.q_proj.weight": (q, d), b + "self_attn.q_proj.bias": (q,)}
        for name in ("k_proj", "v_proj"):
            shapes |= {b + f"self_attn.{name}.weight": (kv, d), b + f"self_attn.{name}.bias": (kv,)}
        shapes[b + "self_attn.o_proj.weight"] = (d, q)
        shapes |= {
            b + "mlp.gate_proj.weight": (p.intermediate_size, d),
            b + "mlp.up_proj.weight": (p.intermediate_size, d),
        }
        shapes[b + "mlp.down_proj.weight"] = (d, p.intermediate_size)
        shapes |= {b + "input_layernorm.weight": (d,), b + "post_attention_layernorm.weight": (d,)}
    shapes["model.norm.weight"] = (d,)
    if not p.tie_word_embeddings:
        shapes["lm_head.weight"] = (p.vocab_size, d)
    return shapes


def random_weights(p: StandinPreset, seed: int) -> dict[str, np.ndarray]:
    """Float32 weights: N(0, 0.02) matrices, ones for norm scales, zeros for biases."""
    out = {}
    for name, shape in weight_shapes(p).items():
        if name.endswith(".bias"):
            out[name] = np.zeros(shape, np.float32)
        elif len(shape) == 1:  # every 1-D weight is an RMSNorm scale
            out[name] = np.ones(shape, np.float32)
        else:
            rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
            out[name] = (rng.standard_normal(shape, dtype=np.float32) * np.float32(INIT_STD)).astype(
                np.float32
            )
    return out


def num_parameters(p: StandinPreset) -> int:
    """Parameter count of the preset (lm_head included when untied)."""
    return sum(int(np.prod(s)) for s in weight_shapes(p).values())


# Built-in training corpus. Words are grouped only for readability; every group is used the same way.
_WORDS = """
the a an to of and in is are was be been you your we our it its this that these those on at for with as
from by or not no yes can could should would will may must do does did done have has had if then than
so but also only just very more most less least all any some each every other another same new old
first last next previous before after again still already now here there where when what which who how
why because while until into onto over under above below between behind beside near far inside outside
up down left right top bottom middle center front back side forward backward around through across along
go move walk turn rotate look see find search open close tap click press hold long type enter input text
scroll swipe drag select choose check confirm cancel save delete remove add edit send share copy paste
start end stop wait home return navigate view screen page button icon menu list item field box bar tab
window dialog panel link image photo picture camera video message chat call contact email mail note
setting settings option options account profile password login sign name number phone address date time
search result results task goal step steps history action actions answer reason reasoning think thought
process current target object position point points location coordinate coordinates pixel pixels width
height horizontal vertical absolute relative image size degree degrees rotation meter meters distance
robot agent assistant user system conversation question helpful environment unfamiliar prior knowledge
items typically located within predict optimal finish use indicate want basic ground suitable adjust
executes performs rotates flipping orientation opposite valuable possible way path obstacles aligning
leftward rightward route lateral shift inspect examining details identifying reading markings lower level
structures physically carefully judge close enough about output following format formatted enclosed tags
respectively example note ensure defined given based pieces information whole content perform one
described json correct element integers both similar field containing clicking typing pressing
room kitchen bedroom bathroom living dining hallway corridor office garage stairs door doorway floor wall
ceiling table chair sofa couch bed toilet sink tv television plant potted counter shelf cabinet drawer
refrigerator fridge oven microwave lamp desk mirror towel shower bathtub window curtain rug carpet picture
laptop book clock vase bottle cup bowl plate fireplace piano washer dryer
app apps application store play music maps map calendar clock weather gallery files browser chrome gmail
youtube settings wifi bluetooth battery display sound notification notifications volume brightness mode
dark light language keyboard install update download upload cart buy order price product shop shopping
news sports travel flight hotel booking ticket restaurant food recipe alarm timer reminder event meeting
""".split()

_OBJECTS = "chair sofa bed toilet tv plant table sink refrigerator oven door cabinet lamp desk".split()
_APPS = "Settings Chrome Gmail Maps YouTube Calendar Clock Photos Files Messages Contacts Camera".split()
_GUI_ACTIONS = [
    "click",
    "long_press",
    "input_text",
    "scroll",
    "navigate_home",
    "navigate_back",
    "open_app",
    "wait",
]
_NAV_ACTIONS = ["moveto", "turn_left", "turn_right", "turn_around", "look_down", "stop"]

_PROMPTS = [
    "You are a Navigation Robot in an unfamiliar environment. In this photo, the task is '{task}', with the "
    "history being '{history}'\nYou need to use your prior knowledge about where items are typically located "
    "within a home.\nPlease predict next action to find target item.\nYour action can be in the following list:"
    "\nBasic Action(move to a point on the ground in the picture):\n- Based on the image, predict the optimal "
    "location to move next to finish the task, use the coordinates (x, y)(x is the pixel from left to right and "
    'y is the pixel from top to bottom) to indicate where you want to move to:\n[{{"action": "moveto", "point": '
    "[x(position in horizontal(width)), y(position in vertical(height))]}}].\n",
    "A conversation between User and Assistant. The user asks a question, and the Assistant solves it step by "
    "step. The assistant first thinks about the reasoning process in the mind and then provides the user with "
    "the answer.\nAt each step, you will be given the current screenshot and the history of the conversation. "
    "The task and history is: {task}. {history}\n",
    "Output the thinking process in <think> </think> tags, and the final answer in <answer> </answer> tags as "
    "follows:\n<think> ... </think> <answer>answer here</answer>\nNote: Coordinates are absolute coordinates.\n",
]


def _action_json(r: random.Random) -> str:
    name = r.choice(_GUI_ACTIONS + _NAV_ACTIONS)
    if name in ("click", "long_press", "moveto"):
        return f'[{{"action": "{name}", "point": [{r.randint(0, 1999)}, {r.randint(0, 1999)}]}}]'
    if name == "input_text":
        return f'[{{"action": "input_text", "text": "{r.choice(_WORDS)}", "point": [{r.randint(0, 999)}, {r.randint(0, 999)}]}}]'
    if name == "scroll":
        pts = [r.randint(0, 1999) for _ in range(4)]
        return f'[{{"action": "scroll", "start_point": [{pts[0]}, {pts[1]}], "end_point": [{pts[2]}, {pts[3]}]}}]'
    if name == "open_app":
        return f'[{{"action": "open_app", "app_name": "{r.choice(_APPS)}"}}]'
    return f'[{{"action": "{name}"}}]'


def _inflections(words: list[str]) -> list[str]:
    # Pseudo-inflected forms give the BPE enough word types to fill a ~4k vocabulary with real subwords.
    return [w + suffix for w in words if len(w) > 2 for suffix in ("s", "ed", "ing", "er", "ly")]


def builtin_corpus(num_samples: int = 2000, seed: int = 0) -> list[str]:
    """The stand-in tokenizer's training text: prompts, responses and the vocabulary in several forms.

    Args:
      num_samples: number of generated prompt/response lines.
      seed: corpus seed (fixed by default so the tokenizer never depends on the weight seed).
    """
    r = random.Random(seed)
    inflected = _inflections(_WORDS)
    lines = [
        " ".join(_WORDS),
        " ".join(w.capitalize() for w in _WORDS),
        "\n".join(_WORDS),
        " ".join(inflected),
    ]
    lines += [" ".join(w.upper() for w in _WORDS), " ".join(_GUI_ACTIONS + _NAV_ACTIONS + _APPS + _OBJECTS)]
    for _ in range(num_samples):
        task = f"{r.choice(['Find', 'Go to', 'Open', 'Search for'])} the {r.choice(_OBJECTS + _APPS)}"
        history = ", ".join(r.choice(_GUI_ACTIONS + _NAV_ACTIONS) for _ in range(r.randint(0, 4)))
        words = " ".join(r.choice(_WORDS) for _ in range(r.randint(5, 25)))
        prompt = r.choice(_PROMPTS).format(task=task, history=history)
        # Framed like a rendered chat (role names after a special token, with no leading space).
        response = f"<think> {words}. </think> <answer>{_action_json(r)}</answer>"
        lines.append(f"system\nYou are a helpful assistant.\nuser\n{prompt}\nassistant\n{response}")
    return lines


def build_bpe_tokenizer(vocab_size: int) -> Tokenizer:
    """Trains the stand-in byte-level BPE on the built-in corpus and appends the Qwen special tokens.

    Args:
      vocab_size: total size the special-token ids are placed for: the BPE gets ids below
        vocab_size − 14 (the corpus may fill fewer) and the 14 special tokens take the last 14 ids.

    Returns:
      a `tokenizers.Tokenizer`.
    """
    n_bpe = vocab_size - len(SPECIAL_TOKENS)
    if n_bpe < 256 + 1:
        raise ValueError(
            f"vocab_size={vocab_size} leaves no room beyond the 256 byte symbols and special tokens"
        )
    tok = Tokenizer(BPE(unk_token=None, fuse_unk=False, byte_fallback=False))
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=n_bpe,
        min_frequency=1,
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=[],
    )
    tok.train_from_iterator(builtin_corpus(), trainer=trainer)
    if tok.get_vocab_size() > n_bpe:
        raise RuntimeError(f"BPE trainer produced {tok.get_vocab_size()} tokens, more than {n_bpe}")
    # Special ids sit at the END of the config vocabulary (like Qwen's 151643..), whatever the BPE filled:
    # any gap below them is padding rows, as in Qwen's embedding table.
    gap = n_bpe - tok.get_vocab_size()
    fillers = [f"<|reserved_{i}|>" for i in range(gap)]
    tok.add_tokens([AddedToken(t, special=False, normalized=False) for t in fillers])
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    return tok


def _tokenizer_config(tok: Tokenizer) -> dict[str, Any]:
    added = {}
    for t in SPECIAL_TOKENS:
        added[str(tok.token_to_id(t))] = {
            "content": t, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False, "special": True,
        }  # fmt: skip
    return {
        "add_prefix_space": False,
        "added_tokens_decoder": added,
        "bos_token": None,
        "clean_up_tokenization_spaces": False,
        "eos_token": IM_END,
        "errors": "replace",
        "extra_special_tokens": list(SPECIAL_TOKENS[1:]),
        "model_max_length": 32768,
        "pad_token": ENDOFTEXT,
        "split_special_tokens": False,
        "tokenizer_class": "Qwen2Tokenizer",
        "unk_token": None,
    }


def _preprocessor_config(p: StandinPreset) -> dict[str, Any]:
    return {
        "do_convert_rgb": True,
        "do_normalize": True,
        "do_rescale": True,
        "do_resize": True,
        "image_mean": list(CLIP_MEAN),
        "image_processor_type": "Qwen2VLImageProcessor",
        "image_std": list(CLIP_STD),
        "merge_size": 2,
        "patch_size": 14,
        "resample": 3,
        "rescale_factor": 1 / 255,
        "size": {"longest_edge": p.max_pixels, "shortest_edge": p.min_pixels},
        "temporal_patch_size": 2,
    }


def _write_json(path: str, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")


def write_standin(out_dir: str | os.PathLike, preset: str | StandinPreset = "standin", seed: int = 0) -> str:
    """Writes a complete HF-format stand-in model directory.

    Args:
      out_dir: directory to create or overwrite the files of.
      preset: a name in `PRESETS` or a `StandinPreset`.
      seed: weight seed (the tokenizer does not depend on it).

    Returns:
      out_dir as a string.
    """
    p = get_preset(preset) if isinstance(preset, str) else preset
    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    config = hf_config(p)
    tok = build_bpe_tokenizer(p.vocab_size)
    ids = {t: tok.token_to_id(t) for t in SPECIAL_TOKENS}
    if ids[IMAGE_PAD] != config["image_token_id"] or tok.get_vocab_size() != p.vocab_size:
        raise RuntimeError(f"tokenizer ids {ids} disagree with config.json token ids")
    _write_json(os.path.join(out, "config.json"), config)
    generation = {"bos_token_id": ids[ENDOFTEXT], "eos_token_id": [ids[IM_END], ids[ENDOFTEXT]]}
    _write_json(os.path.join(out, "generation_config.json"), generation | {"pad_token_id": ids[ENDOFTEXT]})
    save_file(random_weights(p, seed), os.path.join(out, "model.safetensors"), metadata={"format": "pt"})
    tok.save(os.path.join(out, "tokenizer.json"))
    tok.model.save(out)  # vocab.json + merges.txt, as hub checkouts carry them too
    _write_json(os.path.join(out, "tokenizer_config.json"), _tokenizer_config(tok))
    with open(os.path.join(out, "chat_template.jinja"), "w") as f:
        f.write(QWEN2_VL_CHAT_TEMPLATE)
    _write_json(os.path.join(out, "preprocessor_config.json"), _preprocessor_config(p))
    return out
