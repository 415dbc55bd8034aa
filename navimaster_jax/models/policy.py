"""The policy facade and THE generation driver: load once, then generate G responses per prompt and score them.

    policy = Policy.from_pretrained("runs/standin/export")    # any HF-format Qwen2.5-VL / Qwen2-VL dir
    gen = policy.generate(messages_list, images_list, group_size=5, max_new_tokens=256, seed=step)
    gen.texts[b][g]; gen.tokens / gen.logprobs / gen.mask  (B, G, T)
    ref_lp = policy.score(gen, state=reference_state)        # teacher-forced, same (B, G, T)

Every caller that turns prompts into responses goes through :meth:`Policy.generate`: the GRPO trainer's
rollouts (with the current params passed as ``state`` and the mesh placement), the held-out reward
evaluation and the evaluation agents (``eval.agents.PolicyAgent``).

``messages_list[b]`` is one HF chat conversation whose image parts carry the image or are bare
``{"type": "image"}`` markers filled in order from ``images_list[b]`` (PIL images, uint8 arrays or
``ProcessedImage``); already encoded prompts can be passed as ``prompts=``. ``gen.coords[b][i]`` maps image i
of prompt b between original and model pixels (the model answers in model-image pixels; an answer's action
goes back with ``actions.to_original_frame(action, coords.scale_xy)`` before rewards and metrics).

Parameters live in ``policy.state`` (``nnx.split(model)[1]``); ``policy.state = new_state`` (or
``load_weights``) swaps them without recompiling. Log-probs are of the untempered policy (sampling.py), so
``Generations.logprobs`` is the π_old of GRPO's ratio.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.processor import CoordinateMap
from navimaster_jax.models.sampling import PrefillInputs, SampleOutput, Sampler, prepare_prompts
from navimaster_jax.models.scoring import DEFAULT_CHUNK, Scorer, score_inputs
from navimaster_jax.models.tokenizer import (
    DEFAULT_BUCKETS,
    EncodedPrompt,
    PromptBatch,
    PromptEncoder,
    read_prompt_style,
)


class Generations(NamedTuple):
    """G sampled responses for each of B prompts."""

    texts: list[list[str]]  # [B][G] decoded responses (special tokens dropped, stops at EOS)
    tokens: np.ndarray  # (B, G, T) int32, pad after EOS
    logprobs: np.ndarray  # (B, G, T) float32 untempered log π, 0 where masked
    mask: np.ndarray  # (B, G, T) int32, 1 up to and including EOS
    inputs: PrefillInputs  # the prompts as the sampler saw them (reused by score())
    coords: tuple[tuple[CoordinateMap, ...], ...]  # [B][image] original <-> model pixel maps
    steps: int  # decode steps run (the longest response)


class Policy:
    """Model graph + params + prompt encoder + the jitted sampler and scorer.

    Args:
      graphdef: ``nnx.split(model)[0]`` (the trainer's carries its remat setting; decoding ignores it).
      state: the params (``nnx.split(model)[1]``), or None when every call passes ``state=``.
      config: the ModelConfig.
      encoder: PromptEncoder of the same directory (tokenizer, image processor, eos ids, buckets).
      chunk: positions per chunk of the scorer's vocabulary projection.
      **sampler_kwargs: passed to ``Sampler`` (batch_placement / num_shards for data-parallel decoding,
        fuse_weights, trim_memory).
    """

    def __init__(
        self,
        graphdef: Any,
        state: Any,
        config: ModelConfig,
        encoder: PromptEncoder,
        *,
        chunk: int = DEFAULT_CHUNK,
        **sampler_kwargs: Any,
    ):
        self.graphdef, self.state, self.config, self.encoder = graphdef, state, config, encoder
        self.eos_ids = tuple(encoder.eos_token_ids)
        self.sampler = Sampler(graphdef, config, self.eos_ids, encoder.pad_token_id, **sampler_kwargs)
        self.scorer = Scorer(graphdef, chunk)

    @classmethod
    def from_model(cls, model: Any, config: ModelConfig, encoder: PromptEncoder, **kwargs: Any) -> Policy:
        """A policy over an NNX module (split here; the module itself is not kept)."""
        graphdef, state = nnx.split(model)
        return cls(graphdef, state, config, encoder, **kwargs)

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike,
        dtype: Any = jnp.float32,
        *,
        buckets: Sequence[int] = DEFAULT_BUCKETS,
        min_pixels: int | None = None,
        max_pixels: int | None = None,
        **kwargs: Any,
    ) -> Policy:
        """Load weights (load_pretrained) and the prompt encoder from one HF-format directory.

        Args:
          path: model directory.
          dtype: parameter / activation dtype (jnp.float32 or jnp.bfloat16).
          buckets: allowed padded prompt lengths (one compile per bucket).
          min_pixels, max_pixels: image-size bounds overriding preprocessor_config.json.
          **kwargs: see the class (chunk, sampler options).
        """
        model, config = load_pretrained(path, dtype)
        return cls.from_model(
            model, config, PromptEncoder.from_pretrained(path, buckets, min_pixels, max_pixels), **kwargs
        )

    @property
    def model(self) -> Any:
        """The module with the current state merged in."""
        return nnx.merge(self.graphdef, self.state)

    def load_weights(self, path: str | os.PathLike) -> None:
        """Replaces the params with those of another directory of the same architecture (nothing
        recompiles: the held-out evaluation scores the SFT model and the GRPO export with one sampler).

        Raises:
          ValueError: when the directory's config, parameter shapes or prompt style differ from this
            policy's (a model is prompted the way it was trained: models/tokenizer.read_prompt_style).
        """
        style = read_prompt_style(path)
        if style != self.encoder.prompt_style:
            raise ValueError(
                f"{path}: prompt style {style!r} differs from the loaded policy's "
                f"{self.encoder.prompt_style!r}; build a new Policy"
            )
        dtype = next(a.dtype for a in jax.tree.leaves(self.state) if jnp.issubdtype(a.dtype, jnp.floating))
        model, config = load_pretrained(path, dtype)
        if config != self.config:
            raise ValueError(f"{path}: model config differs from the loaded policy's; build a new Policy")
        state = nnx.split(model)[1]
        if jax.tree.structure(state) != jax.tree.structure(self.state):
            raise ValueError(f"{path}: parameter tree differs from the loaded policy's")
        self.state = state

    def encode(
        self,
        messages_list: Sequence[Sequence[Mapping[str, Any]]],
        images_list: Sequence[Sequence[Any]] | None = None,
    ) -> PromptBatch:
        """B conversations → one left-padded, bucketed PromptBatch."""
        return self.encoder(messages_list, images_list)

    def generate(
        self,
        messages_list: Sequence[Sequence[Mapping[str, Any]]] | None = None,
        images_list: Sequence[Sequence[Any]] | None = None,
        *,
        prompts: PromptBatch | Sequence[EncodedPrompt] | None = None,
        state: Any = None,
        group_size: int = 1,
        max_new_tokens: int = 256,
        temperature: float = 1.0,
        top_p: float = 1.0,
        greedy: bool = False,
        seed: int = 0,
        force_length: bool = False,
        chunk_prompts: int | None = None,
    ) -> Generations:
        """Sample ``group_size`` responses per prompt (one vision + prefill pass per prompt).

        Args:
          messages_list: B chat conversations (or pass ``prompts``).
          images_list: per conversation, the images for its bare image markers.
          prompts: an already encoded batch, or encoded prompts to batch here (messages are then ignored).
          state: params to sample with (default ``self.state``), e.g. the trainer's current params.
          group_size: G.
          max_new_tokens: T (static; one compile per (bucket, B, G, T)).
          temperature, top_p, greedy: sampling controls (greedy ignores the other two).
          seed: PRNG seed; equal seeds and inputs give equal responses.
          force_length: ignore EOS (benchmarks).
          chunk_prompts: sampler calls of at most this many prompts (all padded to the batch's length L;
            chunk i draws from seed + i, so the result does not depend on the chunk order); None = one call.

        Returns:
          Generations.
        """
        if prompts is None:
            if messages_list is None:
                raise ValueError("Policy.generate needs messages_list or prompts")
            batch = self.encode(messages_list, images_list)
            encoded = None
        elif isinstance(prompts, PromptBatch):
            batch, encoded = prompts, None
        else:
            encoded = list(prompts)
            batch = self.encoder.batch(encoded)
        inputs = prepare_prompts(batch, self.config)
        state = self.state if state is None else state
        b = inputs.input_ids.shape[0]
        chunk = b if not chunk_prompts or chunk_prompts >= b else int(chunk_prompts)
        if chunk < b and encoded is None:
            raise ValueError("chunk_prompts needs prompts= as a list of EncodedPrompt")
        outs = []
        for i in range(0, b, chunk):
            sub = (
                inputs
                if chunk == b
                else prepare_prompts(
                    self.encoder.batch(encoded[i : i + chunk], batch.input_ids.shape[1]), self.config
                )
            )
            outs.append(
                self.sampler.generate(
                    state,
                    sub,
                    group_size=group_size,
                    max_new_tokens=max_new_tokens,
                    temperature=temperature,
                    top_p=top_p,
                    greedy=greedy,
                    force_length=force_length,
                    seed=seed + i,
                )
            )
        out = (
            outs[0]
            if len(outs) == 1
            else SampleOutput(
                np.concatenate([o.tokens for o in outs]),
                np.concatenate([o.logprobs for o in outs]),
                np.concatenate([o.mask for o in outs]),
                max(o.steps for o in outs),
            )
        )
        texts = [[self.decode(out.tokens[r, g], out.mask[r, g]) for g in range(group_size)] for r in range(b)]
        return Generations(texts, out.tokens, out.logprobs, out.mask, inputs, batch.coords, out.steps)

    def decode(self, tokens: np.ndarray, mask: np.ndarray) -> str:
        """One response's text: the masked tokens, EOS and other special tokens dropped."""
        ids = [int(t) for t, m in zip(tokens, mask) if m and int(t) not in self.eos_ids]
        return self.encoder.decode(ids)

    def score(self, generations: Generations, state: Any = None) -> np.ndarray:
        """Teacher-forced (B, G, T) log-probs of ``generations``' tokens under ``state`` (default: the policy's).

        Pass the reference model's state to get reference log-probs with the same compiled function;
        values where ``generations.mask`` is 0 are 0.
        """
        inputs = score_inputs(generations.inputs, generations.tokens, generations.mask)
        return self.scorer.score(self.state if state is None else state, inputs)
