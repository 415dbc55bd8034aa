"""Batched KV-cache sampler: G rollouts per prompt from ONE prefill per prompt, jitted end to end.

Flow of :meth:`Sampler.generate` (B prompts, G rollouts each, N = B·G sequences, T = max_new_tokens):

1. Host: :func:`prepare_prompts` turns a left-padded :class:`~navimaster_jax.models.tokenizer.PromptBatch`
   (bucketed length L) into M-RoPE positions (3, B, L), rope deltas, valid counts and vision index arrays.
2. ``vision`` and ``prefill`` (jits; one compile per image grids / per (B, L)): the vision tower and the
   decoder run ONCE per prompt over the B prompts, writing an L-slot prompt cache. The last prompt
   position's logits give step 0's distribution.
3. ``decode`` (jit; one compile per (B, G, L, T, static flags)): the prompt cache is copied once into a
   per-prompt *group cache* of S = L + G·T slots; step 0's token is drawn G times from the B prefill
   distributions; then a ``lax.while_loop`` feeds token s-1 and draws token s. The loop exits early once every row has emitted an EOS (unless ``force_length``).

How the G rollouts share the prompt (``shared_prefix=True``, the default). The prompt's keys/values are
identical for the G rollouts, so they are stored once: the group cache of prompt b is (KV, S, hd) with
the prompt in slots [0, L) and rollout g's token s in slot ``L + s·G + g`` (step-major, so one step writes
ONE contiguous (KV, G, hd) slice). Each decode step runs all G rollouts' queries of a KV head as one
(G·heads_per_kv, hd) × (hd, S) matmul against that cache; a (G, S) mask lets rollout g see the valid
prompt slots and its own earlier slots only. Cache memory is B·(L + G·T) slots instead of
B·G·(L + T), the prompt part is read once per prompt instead of G times, and a step is a handful of
larger kernels (on CPU, decode is bound by per-kernel overhead, not FLOPs). q/k/v (with rotate_half
folded into permuted weight columns) and gate/up are fused into single matmuls once per call.
With ``shared_prefix=False`` the reference path runs instead: prompts (and their images) are repeated G
times before the prefill and decoding uses the model's own cached forward over an (N, L + T) cache —
G× the vision, prefill work and prompt memory; kept for tests and as the benchmark's baseline.

Log-probs. ``logprobs[b, g, s]`` is log π(token | context) under the UNTEMPERED model distribution
(log_softmax of the raw float32 logits), whatever temperature / top-p was used to draw the token: that is
the policy probability the GRPO ratio needs, and what :mod:`scoring` recomputes by teacher forcing.
Temperature and top-p only shape the sampling distribution (inverse-CDF draw from
softmax(top_p_filter(logits / temperature))).

Outputs (B, G, T): ``tokens`` (pad id after a row's EOS), ``logprobs`` (0 where masked) and ``mask``
(1 for every generated token up to and including the first EOS). Randomness: the key of step s is
``fold_in(PRNGKey(seed), s)`` and each row draws its own uniform from it, so a seed fixes the whole batch
(and a row's tokens do not depend on when the other rows stop).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from navimaster_jax.models.config import ModelConfig
from navimaster_jax.models.draw import sample_tokens
from navimaster_jax.models.host_memory import HeapTrimmer, to_host
from navimaster_jax.models.positions import get_rope_index
from navimaster_jax.models.text import KVCache, mrope_cos_sin
from navimaster_jax.models.tokenizer import PromptBatch
from navimaster_jax.models.vision_index import VisionInputs, vision_inputs


class PrefillInputs(NamedTuple):
    """Host-side model inputs for B left-padded prompts of bucketed length L."""

    input_ids: np.ndarray  # (B, L) int32
    positions: np.ndarray  # (3, B, L) int32
    attention_mask: np.ndarray  # (B, L) int32
    n_valid: np.ndarray  # (B,) int32 real prompt tokens
    rope_deltas: np.ndarray  # (B,) int32
    pixel_values: np.ndarray | None  # (P, C·T·P·P) float32, or None without images
    vision: VisionInputs | None  # index arrays for the vision tower
    grid_thw: np.ndarray  # (n_images, 3) int64, prompt 0's images first
    images_per_prompt: np.ndarray  # (B,) int
    image_rows: np.ndarray  # (B,) int: image-embedding rows (merged tokens) belonging to each prompt


class SampleOutput(NamedTuple):
    """Generated continuations, (B, G, T) each."""

    tokens: np.ndarray  # int32, pad id after EOS
    logprobs: np.ndarray  # float32, untempered log π(token), 0 where masked
    mask: np.ndarray  # int32, 1 up to and including the first EOS
    steps: int  # decode steps run (< T when every row stopped early)

    @property
    def lengths(self) -> np.ndarray:
        """(B, G) number of generated tokens (EOS included)."""
        return self.mask.sum(-1)


def prepare_prompts(batch: PromptBatch, config: ModelConfig) -> PrefillInputs:
    """M-RoPE positions, deltas and vision indices for a PromptBatch.

    Args:
      batch: left-padded prompts from ``PromptEncoder.batch`` (or ``PromptEncoder(...)``).
      config: the model config (image token id, merge size).

    Returns:
      PrefillInputs.
    """
    ids = np.asarray(batch.input_ids, np.int32)
    mask = np.asarray(batch.attention_mask, np.int32)
    if ids.ndim != 2 or mask.shape != ids.shape:
        raise ValueError(f"input_ids {ids.shape} and attention_mask {mask.shape} must be equal (B, L) shapes")
    if not (mask[:, -1] == 1).all():
        raise ValueError("prompts must be LEFT padded: attention_mask[:, -1] must be 1 for every row")
    grid = np.asarray(batch.grid_thw, np.int64).reshape(-1, 3)
    merge = config.vision.merge_size
    pos, deltas = get_rope_index(
        ids,
        image_token_id=config.image_token_id,
        video_token_id=config.video_token_id,
        image_grid_thw=grid,
        attention_mask=mask,
        spatial_merge_size=merge,
    )
    per_image = (grid[:, 0] * grid[:, 1] * grid[:, 2]) // merge**2
    counts = [len(c) for c in batch.coords] if batch.coords else [0] * len(ids)
    if sum(counts) != len(grid):
        raise ValueError(f"batch.coords lists {sum(counts)} images but grid_thw has {len(grid)} rows")
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    image_rows = np.array([per_image[bounds[i] : bounds[i + 1]].sum() for i in range(len(ids))], np.int64)
    has_images = len(grid) > 0
    return PrefillInputs(
        ids,
        pos,
        mask,
        mask.sum(1).astype(np.int32),
        deltas,
        np.asarray(batch.pixel_values, np.float32) if has_images else None,
        vision_inputs(grid, config.vision) if has_images else None,
        grid,
        np.asarray(counts, np.int64),
        image_rows,
    )


#: Fuse weights when the per-call fused copies stay below this many bytes (stand-ins yes, 7B no).
FUSE_MAX_BYTES = 64 * 2**20


def fused_weight_bytes(cfg: Any, itemsize: int) -> int:
    """Bytes of the fused q/k/v/rot and gate/up copies `TextModel.fused_projections` builds."""
    d, hd = cfg.hidden_size, cfg.head_dim
    per_layer = d * (2 * cfg.num_heads + 3 * cfg.num_kv_heads) * hd + 2 * d * cfg.intermediate_size
    return per_layer * cfg.num_layers * itemsize


def group_slot_tables(prompt_len: int, group: int, n_new: int) -> tuple[np.ndarray, np.ndarray]:
    """Owner rollout and step of every slot of a group cache (-1 on the L prompt slots).

    Slot ``L + s·G + g`` holds rollout g's token s, so the G keys of one step are contiguous.
    """
    j = np.arange(prompt_len + group * n_new) - prompt_len
    owner = np.where(j >= 0, j % group, -1).astype(np.int32)
    step = np.where(j >= 0, j // group, -1).astype(np.int32)
    return owner, step


class Sampler:
    """Jitted prefill + while_loop decode for one model graph; params are passed in (never closed over).

    Args:
      graphdef: ``nnx.split(model)[0]`` of a QwenVL.
      config: its ModelConfig.
      eos_ids: token ids that end a response.
      pad_id: id written after a row's EOS.
      trim_memory: return freed heap to the OS after a generate once the resident set has grown by
        host_memory.TRIM_GROWTH_MB since the last trim (`HeapTrimmer`: a trim costs a few ms, and the next
        call faults the pages back in).
      fuse_weights: fuse q/k/v(+RoPE) and gate/up into single matmuls per decode call; None = only when
        the fused copies are under FUSE_MAX_BYTES (the CPU stand-ins), never for 3B/7B.

      batch_placement: optional ``(array, axis) -> device array`` splitting the batch axis over devices
        (train/loop.py passes the mesh's data × fsdp split), and ``num_shards`` the number of ways; a batch
        that divides into them is decoded data-parallel (prefill inputs and the decode's per-row arrays
        are placed with it; the caches and tokens inherit the split), any other is left unplaced.

    ``trace_counts`` counts traces of each jitted function (a retrace shows up as a count > 1 per shape);
    ``prefill_rows`` lists the batch size of every prefill run (B with a shared prefix, B·G without);
    ``prefill_split`` whether each prefill's output was split over devices (batch_placement used).
    """

    def __init__(
        self,
        graphdef: Any,
        config: ModelConfig,
        eos_ids: Sequence[int],
        pad_id: int,
        trim_memory: bool = True,
        fuse_weights: bool | None = None,
        batch_placement: Callable[[Any, int], Any] | None = None,
        num_shards: int = 1,
    ):
        if not eos_ids:
            raise ValueError("eos_ids must not be empty")
        self.graphdef = graphdef
        self.config = config
        self.eos_ids = np.asarray(list(eos_ids), np.int32)
        self.pad_id = int(pad_id)
        self.trim_memory = trim_memory
        self.trimmer = HeapTrimmer()
        if fuse_weights is None:
            fuse_weights = fused_weight_bytes(config.text, 4) <= FUSE_MAX_BYTES
        self.fuse_weights = bool(fuse_weights)
        self.trace_counts: Counter = Counter()
        self.prefill_rows: list[int] = []
        self.prefill_split: list[bool] = []
        self.batch_placement, self.num_shards = batch_placement, int(num_shards)
        # Vision and prompt prefill are two jits: each compiles (and holds its temporaries) separately,
        # which lowers the peak RSS of a rollout worker; images are never re-encoded either way.
        self._vision = jax.jit(self._vision_impl)
        self._prefill = jax.jit(self._prefill_impl, static_argnames=("cache_len",))
        statics = ("group", "n_new", "shared", "greedy", "force_length", "use_top_p", "unit_temperature")
        # Shared path: the (B, KV, L, hd) prompt cache is copied once into the larger group cache inside the
        # decode jit (so the prefill attends over L slots, not L + G·T). Reference path: the prefill's full
        # cache is donated, carried and returned by the while_loop, so XLA updates it in place.
        self._decode_shared = jax.jit(self._decode_impl, static_argnames=statics)
        self._decode_full = jax.jit(self._decode_impl, donate_argnames=("cache",), static_argnames=statics)

    # --- jitted bodies -------------------------------------------------------------------------------
    def _vision_impl(self, state, pixel_values, vision):
        self.trace_counts["vision"] += 1
        return nnx.merge(self.graphdef, state).visual(pixel_values, vision)

    def _prefill_impl(self, state, emb, ids, positions, mask, *, cache_len: int):
        self.trace_counts["prefill"] += 1
        model = nnx.merge(self.graphdef, state)
        b, n = ids.shape
        cache = model.init_cache(b, cache_len)
        kv_mask = jnp.pad(mask, ((0, 0), (0, cache_len - n)))
        h, cache = model.hidden_states(ids, positions, kv_mask, emb, cache, 0)
        logits = jnp.einsum("bd,dv->bv", h[:, -1], model.lm_head_weight(), preferred_element_type=jnp.float32)
        return logits, cache

    def _decode_impl(
        self,
        state,
        cache,
        mask,
        first_logits,
        start_pos,
        rng,
        temperature,
        top_p,
        eos,
        *,
        group: int,
        n_new: int,
        shared: bool,
        greedy: bool,
        force_length: bool,
        use_top_p: bool,
        unit_temperature: bool,
    ):
        self.trace_counts["decode"] += 1
        model = nnx.merge(self.graphdef, state)
        n_rows = start_pos.shape[0]  # N = B·G
        prompt_len = mask.shape[1]
        if shared:
            grow = ((0, 0), (0, 0), (0, group * n_new), (0, 0))  # (B, KV, L, hd) -> (B, KV, L + G·T, hd)
            caches = KVCache(
                tuple(jnp.pad(a, grow) for a in cache.k), tuple(jnp.pad(a, grow) for a in cache.v)
            )
            lm = model.language_model
            # Loop invariants, built once per call: the fused projections (a weight copy, small models only),
            # the embedding table, the head and the rotary tables of every step (the three M-RoPE axes are
            # equal while decoding).
            fused = lm.fused_projections() if self.fuse_weights else None
            embed, head = lm.embed_tokens[...], model.lm_head_weight()
            steps = start_pos[:, None] + jnp.arange(n_new)[None]  # (N, T) position of token s
            cos_all, sin_all = mrope_cos_sin(
                self.config.text, jnp.broadcast_to(steps[None], (3, *steps.shape)), embed.dtype
            )  # (N, T, hd)
            owner, step_of = (jnp.asarray(a) for a in group_slot_tables(prompt_len, group, n_new))
            prompt_ok = jnp.pad(mask.astype(bool), ((0, 0), (0, group * n_new)))  # (B, S)
        else:
            caches = cache

        def draw(logits, s):
            return sample_tokens(
                logits,
                jax.random.fold_in(rng, s),
                temperature,
                top_p,
                greedy=greedy,
                use_top_p=use_top_p,
                unit_temperature=unit_temperature,
            )

        logits0 = jnp.repeat(first_logits, group, axis=0) if shared else first_logits  # (N, V)
        tok, lp = draw(logits0, 0)
        done = jnp.zeros((n_rows,), bool) if force_length else jnp.isin(tok, eos)
        out_tok = jnp.full((n_rows, n_new), self.pad_id, jnp.int32).at[:, 0].set(tok)
        out_lp = jnp.zeros((n_rows, n_new), jnp.float32).at[:, 0].set(lp)
        out_mask = jnp.zeros((n_rows, n_new), jnp.int32).at[:, 0].set(1)

        def cond(carry):
            s, _, done, *_ = carry
            return (s < n_new) & ~jnp.all(done)

        def body(carry):
            s, tok, done, caches, out_tok, out_lp, out_mask = carry
            pos = start_pos + s - 1  # token s-1 sits at n_valid + delta + s - 1
            if shared:
                own = (owner[None] == jnp.arange(group)[:, None]) & (step_of[None] <= s - 1)  # (G, S)
                allowed = (prompt_ok[:, None] | own[None])[:, None, :, None, :]  # (B, 1, G, 1, S)
                cos = jax.lax.dynamic_slice_in_dim(cos_all, s - 1, 1, axis=1)  # (N, 1, hd)
                sin = jax.lax.dynamic_slice_in_dim(sin_all, s - 1, 1, axis=1)
                h, caches = lm.decode_group(
                    jnp.take(embed, tok, axis=0),
                    cos,
                    sin,
                    caches,
                    allowed,
                    prompt_len + (s - 1) * group,
                    fused,
                )  # the model's own layers
                logits = jnp.einsum("nd,dv->nv", h, head, preferred_element_type=jnp.float32)
            else:
                slots = jnp.arange(prompt_len + n_new)
                kv_mask = jnp.concatenate([mask, jnp.zeros((n_rows, n_new), mask.dtype)], 1)
                kv_mask = jnp.where(slots < prompt_len, kv_mask, slots < prompt_len + s)
                p3 = jnp.broadcast_to(pos[None, :, None], (3, n_rows, 1))
                logits, caches = model(tok[:, None], p3, kv_mask, None, caches, prompt_len + s - 1)
                logits = logits[:, 0].astype(jnp.float32)
            new, lp = draw(logits, s)
            live = ~done
            out_tok = out_tok.at[:, s].set(jnp.where(live, new, self.pad_id))
            out_lp = out_lp.at[:, s].set(jnp.where(live, lp, 0.0))
            out_mask = out_mask.at[:, s].set(live.astype(jnp.int32))
            if not force_length:
                done = done | jnp.isin(new, eos)
            return s + 1, new, done, caches, out_tok, out_lp, out_mask

        carry = (jnp.int32(1), tok, done, caches, out_tok, out_lp, out_mask)
        steps, _, _, caches, out_tok, out_lp, out_mask = jax.lax.while_loop(cond, body, carry)
        # The final caches are returned only so the donated input buffers can alias them (no copy).
        return out_tok, out_lp, out_mask, steps, caches

    # --- host entry point ----------------------------------------------------------------------------
    def generate(
        self,
        state: Any,
        inputs: PrefillInputs,
        *,
        group_size: int = 1,
        max_new_tokens: int = 128,
        temperature: float = 1.0,
        top_p: float = 1.0,
        greedy: bool = False,
        force_length: bool = False,
        seed: int = 0,
        shared_prefix: bool = True,
        eos_ids: Sequence[int] | None = None,
    ) -> SampleOutput:
        """Generate ``group_size`` continuations of each prompt.

        Args:
          state: ``nnx.split(model)[1]`` (or any state with the same structure, e.g. updated params).
          inputs: from :func:`prepare_prompts`.
          group_size: G rollouts per prompt.
          max_new_tokens: T, the static response length.
          temperature: sampling temperature (> 0) unless greedy.
          top_p: nucleus mass in (0, 1]; 1 disables the filter.
          greedy: argmax decoding (temperature / top_p ignored).
          force_length: never stop at EOS (all T tokens are valid); for benchmarks.
          seed: PRNG seed; the same seed and inputs give the same batch.
          shared_prefix: share the prompt cache across the G rollouts (see the module docstring).
          eos_ids: stop tokens for this call instead of the sampler's (their count is part of the
            compiled shape).

        Returns:
          SampleOutput with (B, G, T) arrays.
        """
        if group_size < 1 or max_new_tokens < 1:
            raise ValueError(f"group_size ({group_size}) and max_new_tokens ({max_new_tokens}) must be >= 1")
        if not greedy and not temperature > 0:
            raise ValueError(f"temperature must be > 0 when sampling, got {temperature}")
        if not 0 < top_p <= 1:
            raise ValueError(f"top_p must be in (0, 1], got {top_p}")
        eos = self.eos_ids if eos_ids is None else np.asarray(list(eos_ids), np.int32)
        if eos.size == 0:
            raise ValueError("eos_ids must not be empty")
        b, n = inputs.input_ids.shape
        g, t_new = group_size, max_new_tokens
        ids, pos, mask = inputs.input_ids, inputs.positions, inputs.attention_mask
        pv, vis = inputs.pixel_values, inputs.vision
        if not shared_prefix and g > 1:
            ids, mask, pos = np.repeat(ids, g, 0), np.repeat(mask, g, 0), np.repeat(pos, g, 1)
            if pv is not None:
                pv, vis = self._repeat_images(inputs, g)
        self.prefill_rows.append(int(ids.shape[0]))
        # Shared: B rows of L slots (grown to L + G·T inside decode). Reference: N rows of L + T.
        cache_len = n if shared_prefix else n + t_new
        start = np.repeat(inputs.n_valid + inputs.rope_deltas, g).astype(np.int32)  # (N,) position of step 0
        place = self.batch_placement
        if place is not None and self.num_shards > 1 and ids.shape[0] % self.num_shards == 0:
            # Data-parallel decoding: each device prefills and decodes its share of the prompts.
            ids, pos, mask, start = place(ids, 0), place(pos, 1), place(mask, 0), place(start, 0)
        emb = None if pv is None else self._vision(state, pv, vis)
        logits, cache = self._prefill(state, emb, ids, pos, mask, cache_len=cache_len)
        self.prefill_split.append(not logits.sharding.is_fully_replicated)
        decode = self._decode_shared if shared_prefix else self._decode_full
        out = decode(
            state,
            cache,
            jnp.asarray(mask),
            logits,
            jnp.asarray(start),
            jax.random.PRNGKey(seed),
            jnp.float32(temperature),
            jnp.float32(top_p),
            jnp.asarray(eos),
            group=g,
            n_new=t_new,
            shared=shared_prefix,
            greedy=greedy,
            force_length=force_length,
            use_top_p=top_p < 1,
            unit_temperature=temperature == 1.0 and not greedy,
        )
        tok, lp, m = (to_host(a).reshape(b, g, t_new) for a in out[:3])
        steps = int(to_host(out[3]))
        del out, cache, logits, emb
        if self.trim_memory:
            self.trimmer()
        return SampleOutput(tok, lp, m, steps)

    def _repeat_images(self, inputs: PrefillInputs, g: int) -> tuple[np.ndarray, VisionInputs]:
        """pixel_values and vision indices with every prompt's images repeated g times (reference path)."""
        merge2 = self.config.vision.merge_size**2
        patch_bounds = np.concatenate([[0], np.cumsum(inputs.image_rows * merge2)]).astype(int)
        grid_bounds = np.concatenate([[0], np.cumsum(inputs.images_per_prompt)]).astype(int)
        pv, grid = [], []
        for i in range(len(inputs.image_rows)):
            pv += [inputs.pixel_values[patch_bounds[i] : patch_bounds[i + 1]]] * g
            grid += [inputs.grid_thw[grid_bounds[i] : grid_bounds[i + 1]]] * g
        grid = np.concatenate(grid, 0)
        return np.concatenate(pv, 0), vision_inputs(grid, self.config.vision)
