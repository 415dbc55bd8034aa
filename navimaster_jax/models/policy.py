"""The policy facade the trainer and the evaluator call: load once, then generate G rollouts and score them.

    policy = Policy.from_pretrained("runs/standin")          # any HF-format Qwen2.5-VL / Qwen2-VL dir
    ro = policy.generate(messages_list, images_list, group_size=5, max_new_tokens=256, seed=step)
    ro.texts[b][g]; ro.tokens / ro.logprobs / ro.mask  (B, G, T)
    ref_lp = reference.score(ro)                              # teacher-forced, same (B, G, T)

``messages_list[b]`` is one HF chat conversation whose image parts are bare ``{"type": "image"}`` markers
(or carry the image), filled in order from ``images_list[b]`` (PIL images, uint8 arrays or
``ProcessedImage``). ``ro.coords[b][i]`` maps image i of prompt b between original and model pixels
(the model answers in model-image pixels; convert with ``to_original`` before rewards).

Parameters live in ``policy.state`` (``nnx.split(model)[1]``); the trainer replaces it with
``policy.state = new_state`` after an update (same structure, so nothing recompiles). Log-probs are of
the untempered policy (see sampling.py); ``Rollouts.logprobs`` is therefore the π_old of GRPO's ratio.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from flax import nnx

from navimaster_jax.models import tokenizer as tokenizer_lib
from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.processor import CoordinateMap, ImageProcessor
from navimaster_jax.models.sampling import PrefillInputs, Sampler, prepare_prompts
from navimaster_jax.models.scoring import DEFAULT_CHUNK, Scorer, score_inputs
from navimaster_jax.models.tokenizer import DEFAULT_BUCKETS, PromptBatch, PromptEncoder


class Rollouts(NamedTuple):
    """G sampled responses for each of B prompts."""

    texts: list[list[str]]  # [B][G] decoded responses (special tokens dropped, stops at EOS)
    tokens: np.ndarray  # (B, G, T) int32, pad after EOS
    logprobs: np.ndarray  # (B, G, T) float32 untempered log π, 0 where masked
    mask: np.ndarray  # (B, G, T) int32, 1 up to and including EOS
    prompts: PromptBatch  # the left-padded prompt batch (lengths, bucket, pixel values)
    inputs: PrefillInputs  # positions / deltas used, reused by score()
    coords: tuple[tuple[CoordinateMap, ...], ...]  # [B][image] original <-> model pixel maps


_QWEN2_TOKENIZERS = ("Qwen2Tokenizer", "Qwen2TokenizerFast")


def load_encoder(path: str | os.PathLike, buckets: Sequence[int] = DEFAULT_BUCKETS, min_pixels: int | None = None,
                 max_pixels: int | None = None) -> PromptEncoder:
    """PromptEncoder for a model directory, without importing torch when the tokenizer is Qwen2's.

    ``PromptEncoder.from_pretrained`` goes through ``AutoTokenizer``, whose module imports torch (≈210 MB
    of RSS in a rollout worker that never uses it). Qwen2.5-VL / Qwen2-VL checkouts and the stand-ins
    declare ``Qwen2Tokenizer``, which AutoTokenizer resolves to anyway, so load that class directly and
    assemble the same encoder (chat template, eos ids, image processor); other tokenizers fall back.
    """
    path = os.fspath(path)
    cfg_file = os.path.join(path, "tokenizer_config.json")
    name = None
    if os.path.isfile(cfg_file):
        with open(cfg_file) as f:
            name = json.load(f).get("tokenizer_class")
    if name not in _QWEN2_TOKENIZERS:
        return PromptEncoder.from_pretrained(path, buckets=buckets, min_pixels=min_pixels, max_pixels=max_pixels)
    from transformers.models.qwen2.tokenization_qwen2 import Qwen2Tokenizer  # torch-free import path

    tokenizer = Qwen2Tokenizer.from_pretrained(path)
    return PromptEncoder(tokenizer, ImageProcessor.from_pretrained(path, min_pixels=min_pixels, max_pixels=max_pixels),
                         chat_template=tokenizer_lib._load_chat_template(path, tokenizer), buckets=buckets,
                         eos_ids=tokenizer_lib.eos_token_ids(path, tokenizer))


class Policy:
    """Model + prompt encoder + jitted sampler and scorer.

    Args:
      model: a QwenVL.
      config: its ModelConfig.
      encoder: PromptEncoder of the same directory (tokenizer, image processor, eos ids, buckets).
      chunk_size: positions per chunk of the scorer's log-softmax.
    """

    def __init__(self, model: Any, config: ModelConfig, encoder: PromptEncoder, chunk_size: int = DEFAULT_CHUNK):
        self.config = config
        self.encoder = encoder
        self.graphdef, self.state = nnx.split(model)
        self.eos_ids = tuple(encoder.eos_token_ids)
        self.sampler = Sampler(self.graphdef, config, self.eos_ids, encoder.pad_token_id)
        self.scorer = Scorer(self.graphdef, config, chunk_size)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, dtype: Any = jnp.float32, *,
                        buckets: Sequence[int] = DEFAULT_BUCKETS, min_pixels: int | None = None,
                        max_pixels: int | None = None, chunk_size: int = DEFAULT_CHUNK) -> Policy:
        """Load weights (load_pretrained) and the prompt encoder from one HF-format directory.

        Args:
          path: model directory.
          dtype: parameter / activation dtype (jnp.float32 or jnp.bfloat16).
          buckets: allowed padded prompt lengths (one compile per bucket).
          min_pixels, max_pixels: image-size bounds overriding preprocessor_config.json.
          chunk_size: scorer log-softmax chunk.
        """
        model, config = load_pretrained(path, dtype)
        return cls(model, config, load_encoder(path, buckets, min_pixels, max_pixels), chunk_size)

    @property
    def model(self) -> Any:
        """The module with the current state merged in."""
        return nnx.merge(self.graphdef, self.state)

    def encode(self, messages_list: Sequence[Sequence[Mapping[str, Any]]],
               images_list: Sequence[Sequence[Any]] | None = None) -> PromptBatch:
        """B conversations → one left-padded, bucketed PromptBatch."""
        return self.encoder(messages_list, images_list)

    def generate(self, messages_list: Sequence[Sequence[Mapping[str, Any]]],
                 images_list: Sequence[Sequence[Any]] | None = None, *, group_size: int = 1,
                 max_new_tokens: int = 256, temperature: float = 1.0, top_p: float = 1.0, greedy: bool = False,
                 seed: int = 0, force_length: bool = False, prompts: PromptBatch | None = None) -> Rollouts:
        """Sample ``group_size`` responses per conversation (one vision + prefill pass per conversation).

        Args:
          messages_list: B chat conversations.
          images_list: per conversation, the images for its bare image markers.
          group_size: G.
          max_new_tokens: T (static; one compile per (bucket, B, G, T)).
          temperature, top_p, greedy: sampling controls (greedy ignores the other two).
          seed: PRNG seed; equal seeds and inputs give equal rollouts.
          force_length: ignore EOS (benchmarks).
          prompts: an already encoded batch (messages/images are then ignored).

        Returns:
          Rollouts.
        """
        batch = prompts if prompts is not None else self.encode(messages_list, images_list)
        inputs = prepare_prompts(batch, self.config)
        out = self.sampler.generate(self.state, inputs, group_size=group_size, max_new_tokens=max_new_tokens,
                                    temperature=temperature, top_p=top_p, greedy=greedy,
                                    force_length=force_length, seed=seed)
        texts = [[self.decode(out.tokens[b, g], out.mask[b, g]) for g in range(group_size)]
                 for b in range(out.tokens.shape[0])]
        return Rollouts(texts, out.tokens, out.logprobs, out.mask, batch, inputs, batch.coords)

    def decode(self, tokens: np.ndarray, mask: np.ndarray) -> str:
        """One response's text: the masked tokens, EOS and other special tokens dropped."""
        ids = [int(t) for t, m in zip(tokens, mask) if m and int(t) not in self.eos_ids]
        return self.encoder.decode(ids)

    def score(self, rollouts: Rollouts, state: Any = None) -> np.ndarray:
        """Teacher-forced (B, G, T) log-probs of ``rollouts``' tokens under ``state`` (default: the policy's).

        Pass the reference model's state to get reference log-probs with the same compiled function.
        Values where ``rollouts.mask`` is 0 are meaningless.
        """
        g = rollouts.tokens.shape[1]
        return self.scorer.score(self.state if state is None else state,
                                 score_inputs(rollouts.inputs, rollouts.tokens), g)
