"""Load an HF-format Qwen2.5-VL / Qwen2-VL directory into :class:`QwenVL`, and export one back.

``load_pretrained(path, dtype)`` is the single entry point for every model (real checkpoints and the CPU
stand-ins). It reads config.json (any of the three forms, config.py), the safetensors weights (one file
or shards listed in ``model.safetensors.index.json``; both key layouts, keymap.py), and validates
everything — unreadable files, missing, unexpected, duplicated and wrongly shaped tensors — before it
builds anything, raising ONE :class:`WeightLoadError` that lists every problem. Pickle ``.bin`` weights are
refused. The model is built abstractly (``nnx.eval_shape``) and filled, so no random init runs.

When ``tie_word_embeddings`` is true the checkpoint has no ``lm_head.weight``; one that is present anyway
is ignored (the head is the embedding table), as transformers does.

``export_hf(model, config, out_dir, source_dir=None)`` writes config.json + model.safetensors in the saved
layout that ``Qwen2_5_VLForConditionalGeneration.from_pretrained`` (or Qwen2-VL's) loads, and copies the
tokenizer / preprocessor / generation files from ``source_dir``. A model with LoRA adapters (lora.py) is
written merged: each adapted kernel as W + A B · α / r, the adapters themselves not at all.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import jax.numpy as jnp
import ml_dtypes
import numpy as np
from flax import nnx
from safetensors import safe_open
from safetensors.numpy import save_file

from navimaster_jax.models import keymap, lora
from navimaster_jax.models.config import ModelConfig, ModelConfigError, from_hf_dict, to_hf_dict
from navimaster_jax.models.qwen2_5_vl import QwenVL

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
SIDE_FILES = (
    "navimaster_prompt.json",  # models/tokenizer.PROMPT_STYLE_FILE
    "tokenizer.json",
    "tokenizer_config.json",
    "vocab.json",
    "merges.txt",
    "special_tokens_map.json",
    "added_tokens.json",
    "chat_template.json",
    "chat_template.jinja",
    "preprocessor_config.json",
    "video_preprocessor_config.json",
    "processor_config.json",
    "generation_config.json",
)
_FLOAT_DTYPES = {"F32", "F16", "BF16", "F64"}


class WeightLoadError(ValueError):
    """Every problem found in a checkpoint directory, listed in ``.problems``."""

    def __init__(self, path: str | os.PathLike, problems: list[str]):
        self.problems = list(problems)
        lines = "\n  - ".join(self.problems)
        super().__init__(f"cannot load weights from {path}: {len(self.problems)} problem(s):\n  - {lines}")


def read_config(path: str | os.PathLike) -> ModelConfig:
    """Parse ``path/config.json`` into a ModelConfig (ModelConfigError / FileNotFoundError name the file)."""
    f = Path(path) / "config.json"
    if not f.is_file():
        raise FileNotFoundError(f"{f}: config.json not found")
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ModelConfigError(f"{f}: not valid JSON ({e})") from None
    try:
        return from_hf_dict(d)
    except ModelConfigError as e:
        raise ModelConfigError(f"{f}: {e}") from None


def _weight_files(root: Path, problems: list[str]) -> tuple[list[Path], dict[str, str] | None]:
    """The safetensors files to read, and the index weight_map (key → file name) when sharded."""
    index = root / INDEX_FILE
    if index.is_file():
        try:
            wmap = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise WeightLoadError(root, [f"{INDEX_FILE}: unreadable weight_map ({e!r})"]) from None
        files = sorted(set(wmap.values()))
        for name in files:
            if not (root / name).is_file():
                problems.append(f"{name}: shard listed in {INDEX_FILE} does not exist")
        return [root / n for n in files if (root / n).is_file()], wmap
    if (root / SINGLE_FILE).is_file():
        return [root / SINGLE_FILE], None
    shards = sorted(root.glob("*.safetensors"))
    if shards:
        return shards, None
    pickles = sorted(p.name for p in root.glob("*.bin")) + sorted(p.name for p in root.glob("*.pt"))
    if pickles:
        raise WeightLoadError(
            root,
            [
                f"only pickle weights found ({', '.join(pickles)}); safetensors is required "
                "(convert with transformers' save_pretrained(safe_serialization=True))"
            ],
        )
    raise WeightLoadError(
        root, ["no weights: neither model.safetensors nor model.safetensors.index.json exists"]
    )


def _scan(
    root: Path, files: list[Path], wmap: dict | None, problems: list[str]
) -> dict[str, tuple[Path, str]]:
    """Normalised key → (file, original key), from the file headers only."""
    found: dict[str, tuple[Path, str]] = {}
    for f in files:
        try:
            with safe_open(str(f), framework="np") as h:
                for key in h.keys():
                    sl = h.get_slice(key)
                    if sl.get_dtype() not in _FLOAT_DTYPES:
                        problems.append(f"{f.name}: tensor {key} has non-float dtype {sl.get_dtype()}")
                    nk = keymap.normalize_key(key)
                    if nk in found:
                        problems.append(
                            f"{f.name}: tensor {key} duplicates {found[nk][1]} in {found[nk][0].name}"
                        )
                    found[nk] = (f, key)
                    if wmap is not None and wmap.get(key) != f.name:
                        problems.append(f"{f.name}: tensor {key} is not listed for this file in {INDEX_FILE}")
        except Exception as e:  # safetensors raises its own error types for truncated/corrupt headers
            problems.append(f"{f.name}: unreadable or corrupt safetensors file ({type(e).__name__}: {e})")
    if wmap is not None:
        for key, name in wmap.items():
            if keymap.normalize_key(key) not in found and (root / name).is_file():
                problems.append(f"{name}: tensor {key} listed in {INDEX_FILE} is not in the file")
    return found


def _shape_of(f: Path, key: str) -> tuple[int, ...]:
    with safe_open(str(f), framework="np") as h:
        return tuple(h.get_slice(key).get_shape())


def load_pretrained(path: str | os.PathLike, dtype: jnp.dtype = jnp.float32) -> tuple[QwenVL, ModelConfig]:
    """Load an HF-format directory.

    Args:
      path: directory with config.json and safetensors weights.
      dtype: parameter/activation dtype of the built model (jnp.float32 or jnp.bfloat16).

    Returns:
      (model, config). Raises FileNotFoundError / ModelConfigError / WeightLoadError naming the culprit.
    """
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: model directory not found")
    cfg = read_config(root)
    problems: list[str] = []
    files, wmap = _weight_files(root, problems)
    found = _scan(root, files, wmap, problems)

    abstract = nnx.eval_shape(lambda: QwenVL(cfg, dtype=dtype, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    flat = list(nnx.to_flat_state(state))
    want = {path: var for path, var in flat}
    plan: dict[tuple, tuple[Path, str, str]] = {}
    matched: set[tuple] = set()  # paths a tensor was found for, even one with a bad shape
    for nk, (f, key) in sorted(found.items()):
        hit = keymap.hf_to_path(nk)
        if hit is None or hit[0] not in want:
            if nk == "lm_head.weight" and cfg.tie_word_embeddings:
                continue  # tied head: the embedding table is the head
            problems.append(f"{f.name}: unexpected tensor {key}")
            continue
        p, transform = hit
        matched.add(p)
        hf_shape = _shape_of(f, key)
        got = keymap.jax_shape(hf_shape, transform)
        expect = tuple(want[p].get_value().shape)
        if got != expect:
            exp_hf = keymap.hf_shape(expect, transform, cfg)
            problems.append(
                f"{f.name}: tensor {key} has shape {list(hf_shape)}, config.json expects {list(exp_hf)}"
            )
            continue
        plan[p] = (f, key, transform)
    for p in want:
        if p not in matched:
            problems.append(f"missing tensor {keymap.path_to_hf(p)[0]} (config.json expects it)")
    if problems:
        raise WeightLoadError(root, problems)

    values = {}
    try:
        by_file: dict[Path, list[tuple]] = {}
        for p, (f, key, transform) in plan.items():
            by_file.setdefault(f, []).append((p, key, transform))
        for f, items in by_file.items():
            with safe_open(str(f), framework="np") as h:
                for p, key, transform in items:
                    a = keymap.to_jax(h.get_tensor(key), transform)
                    values[p] = jnp.asarray(a.astype(np.dtype(dtype)))
    except Exception as e:
        raise WeightLoadError(root, [f"reading tensor data failed ({type(e).__name__}: {e})"]) from None
    state = nnx.from_flat_state([(p, var.replace(values[p])) for p, var in flat])
    return nnx.merge(graphdef, state), cfg


def export_hf(
    model: QwenVL,
    config: ModelConfig,
    out_dir: str | os.PathLike,
    *,
    source_dir: str | os.PathLike | None = None,
    dtype: jnp.dtype | None = None,
) -> Path:
    """Write an HF-format directory that transformers (and load_pretrained) loads.

    The files go to a sibling temporary directory that replaces `out_dir` at the end, so an interrupted
    export never leaves a half-written directory that passes for a model.

    Args:
      model: the model to export (adapters, if any, merged into their kernels first).
      config: its config.
      out_dir: target directory (replaced if it exists).
      source_dir: if given, tokenizer/preprocessor/generation files found there are copied over.
      dtype: tensor dtype to write (default: the model's dtype).

    Returns:
      The output directory.
    """
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    dtype = np.dtype(dtype or model.dtype)
    if lora.adapted(model):
        model = lora.merged(model)
    tensors = {}
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        key, transform = keymap.path_to_hf(path)
        tensors[key] = keymap.to_hf(np.asarray(var.get_value()).astype(dtype), transform, config)
    save_file(tensors, str(tmp / SINGLE_FILE), metadata={"format": "pt"})
    name = "bfloat16" if dtype == np.dtype(ml_dtypes.bfloat16) else str(dtype)
    (tmp / "config.json").write_text(json.dumps(to_hf_dict(config, dtype=name), indent=2) + "\n")
    if source_dir is not None:
        for fname in SIDE_FILES:
            src = Path(source_dir) / fname
            if src.is_file():
                shutil.copyfile(src, tmp / fname)
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    return out
