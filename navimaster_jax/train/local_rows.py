"""Each process builds only its own rows of the offline rollout batch (issue #18, several processes).

Rows → devices → processes. A batch of B prompts is split along its leading axis over data × fsdp
(`sharding.batch_sharding`: PartitionSpec(("data", "fsdp"))), so batch shard k — the rows
[k·B/S, (k+1)·B/S), S = data × fsdp — lives on device `mesh.devices.flat[k]` (data-major), and a process
owns the rows of the shards on its devices (`rows_by_process`; with `make_mesh`'s process-ordered devices
that is one contiguous block per process). `process_rows` checks that rule against the sharding's own
`devices_indices_map`.

What each process builds. The schedule stays global and seeded (every process draws the same B samples,
so resume and the 1-process run are unchanged), but the prompt (history text, smart_resize + patches of the
observation, decoded from its file only then: `samples.load_image`, the trainer's pools hold placeholders of
the images' shapes) and its token ids are built only for the process's own rows (`LocalPrompts.build`). Light
per-row numbers — token count, image grids, n_valid, the M-RoPE delta — are all-gathered (two tiny
host collectives) so every process knows the global bucket L and the image layout; the sample metadata the
rewards read (target actions, boxes, depth, masks, image sizes) stays global on the host, as do the sampler
outputs (tokens, log-probs: `to_host`), so rewards, advantages, metrics and loss normalisers are computed
over the whole batch exactly as in one process.

Global arrays. The prompt ids, mask and positions are global jax.Arrays (batch-sharded) assembled from the
process-local rows (`jax.make_array_from_callback`: each process supplies only its own shards); the image
patches are a (S, X_max, C) array of each shard's patches, padded. Every consumer — the sampler (a chunk of
rows, or all), the scorer and the update (micro-batches of prompts, each split over every device) — takes
its rows from those arrays with a jitted gather (`take`): XLA moves rows between devices and processes, the
patches of a micro-batch's prompts come out replicated, as the vision tower expects (the sampler receives
them as a host copy, as in one process: a committed replicated input compiled to a vision program whose floats
differed in the last bits). Gathers copy values, so the arrays equal the host path's bit for bit
(tests/local_rows_probe.py; tests/test_multiprocess.py: the 2 × 2 run equals the 1 × 4 run).

Used by RolloutEngine when jax.process_count() > 1 (one process keeps the host path unchanged), offline
GRPO, every round of dynamic sampling included; its `select` builds again, per process, the owned rows of
the batch it assembles from the rounds' picked samples. NAVIMASTER_SAMPLE_IDS_DIR=<dir> makes every process append, per rollout batch,
the batch's sample ids and the ids it built prompts for to <dir>/process_<i>.jsonl (tests).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navimaster_jax.data import prompts
from navimaster_jax.data.samples import Sample, load_image
from navimaster_jax.models import scoring
from navimaster_jax.models.policy import Generations
from navimaster_jax.models.sampling import PrefillInputs, SampleOutput, prepare_prompts
from navimaster_jax.models.scoring import ScoreInputs
from navimaster_jax.models.tokenizer import EncodedPrompt, choose_bucket
from navimaster_jax.models.vision_index import vision_inputs
from navimaster_jax.train import sharding as shd

SAMPLE_IDS_ENV = "NAVIMASTER_SAMPLE_IDS_DIR"


def rows_by_process(
    devices: Any, n: int, what: str = "config.rollout.prompts_per_rollout"
) -> list[np.ndarray]:
    """The rows of an n-row batch split over data × fsdp that each process's devices hold.

    Args:
      devices: the mesh's (data, fsdp) device grid (`mesh.devices`; anything with `.process_index`).
      n: rows of the batch.
      what: the config field n comes from (named in the error).

    Returns:
      One sorted int array per process index 0..P-1.

    Raises:
      ValueError: n does not split evenly over the batch shards (fields named).
    """
    grid = np.asarray(devices)
    flat = grid.reshape(-1)
    s = len(flat)
    procs = sorted({int(d.process_index) for d in flat})
    if n % s:
        raise ValueError(
            f"{what}={n} prompts cannot be split evenly over the {s} batch shards (config.mesh data × fsdp = "
            f"{' × '.join(map(str, grid.shape))}) of {len(procs)} process(es): make it a multiple of {s}"
        )
    per = n // s
    rows: dict[int, list[int]] = {p: [] for p in range(max(procs) + 1)}
    # Shard k = rows [k·per, (k+1)·per) on the k-th device of the grid: PartitionSpec(("data", "fsdp")) is
    # data-major.
    for k, d in enumerate(flat):
        rows[int(d.process_index)].extend(range(k * per, (k + 1) * per))
    return [np.asarray(rows[p], np.int64) for p in sorted(rows)]


def process_rows(mesh: Any, n: int) -> np.ndarray:
    """This process's rows of an n-row batch (rows_by_process), checked against the batch sharding."""
    own = rows_by_process(mesh.devices, n)[jax.process_index()]
    held = set()
    for d, index in shd.batch_sharding(mesh, 1).devices_indices_map((n,)).items():
        if d.process_index == jax.process_index():
            held.update(range(*index[0].indices(n)))
    if held != set(own.tolist()):
        raise AssertionError(f"batch rows of process {jax.process_index()}: {sorted(held)} != {own.tolist()}")
    return own


def check_layout(prompts_per_rollout: int, mesh: Any) -> None:
    """The rollout batch must split evenly over the batch shards (raised before anything is compiled)."""
    rows_by_process(mesh.devices, prompts_per_rollout)


def allgather(x: np.ndarray) -> np.ndarray:
    """(P, ...) stack of every process's x (a host collective; every process calls it with one shape)."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=False))


@functools.cache
def _taker(axis: int, sharding: Any) -> Callable:
    return jax.jit(lambda x, i: jnp.take(x, i, axis=axis), out_shardings=sharding)


def take(x: jax.Array, rows: np.ndarray, mesh: Any, axis: int = 0) -> jax.Array:
    """Rows `rows` of a global batch array along `axis`, split over data × fsdp (replicated when they do
    not split evenly); x itself when that is all of it."""
    n = len(rows)
    split = n % shd.num_batch_shards(mesh) == 0
    sharding = shd.batch_sharding(mesh, x.ndim, axis) if split else shd.replicated(mesh)
    if n == x.shape[axis] and (rows == np.arange(n)).all() and x.sharding.is_equivalent_to(sharding, x.ndim):
        return x
    return _taker(axis, sharding)(x, np.asarray(rows, np.int32))


def _global(
    local: np.ndarray, own: np.ndarray, shape: tuple[int, ...], mesh: Any, axis: int = 0
) -> jax.Array:
    """A batch-sharded global array from this process's rows `own` (local[..., j] is global row own[j])."""
    where = {int(g): j for j, g in enumerate(own)}

    def piece(index):
        sl = index[axis]
        pick = [where[g] for g in range(*sl.indices(shape[axis]))]  # a row of another process: KeyError
        out = np.take(local, pick, axis=axis)
        return out[tuple(slice(None) if i == axis else s for i, s in enumerate(index))]

    return jax.make_array_from_callback(shape, shd.batch_sharding(mesh, len(shape), axis), piece)


class LocalPrompts(NamedTuple):
    """The prompts of a rollout batch as global arrays built from per-process rows (module docstring).

    ids, attention_mask: (B, L) and positions (3, B, L), global, batch-sharded. pixels: (S, X_max, C)
    patches of each batch shard's prompts (padded), or None without images; patch_start: (B,) flat row of
    prompt i's first patch in pixels.reshape(-1, C). n_valid, rope_deltas, images_per_prompt, image_rows:
    (B,), grid_thw: (n_images, 3), all global host numpy. own: this process's rows.
    """

    ids: jax.Array
    attention_mask: jax.Array
    positions: jax.Array
    pixels: jax.Array | None
    patch_start: np.ndarray
    n_valid: np.ndarray
    rope_deltas: np.ndarray
    grid_thw: np.ndarray
    images_per_prompt: np.ndarray
    image_rows: np.ndarray
    own: np.ndarray
    mesh: Any

    @classmethod
    def build(
        cls,
        samples: Sequence[Sample],
        encoder: Any,
        model_config: Any,
        mesh: Any,
        gather: Callable[[np.ndarray], np.ndarray] = allgather,
        *,
        encode: Callable[[int, Sample], EncodedPrompt] | None = None,
        kind: str = "rollout",
    ) -> LocalPrompts:
        """Builds and encodes the prompts of this process's rows only; the rest comes from the gathers.

        Args:
          samples: the batch's B samples (whole on every process; only the own rows' images are read).
          encoder, model_config, mesh: the policy's prompt encoder and model config, the trainer's mesh.
          gather: the host all-gather (tests pass a fake).
          encode: (row, sample) → EncodedPrompt of an own row; default the offline prompt of the sample
            (`data.prompts.policy_prompt` of its image decoded now, `samples.load_image`). The online
            trainer passes its turn encoder (history truncated to the token budget).
          kind: the batch's kind in the NAVIMASTER_SAMPLE_IDS_DIR log (`log_sample_ids`).
        """
        b = len(samples)
        own = process_rows(mesh, b)
        if encode is None:
            processor, style = encoder.image_processor, encoder.prompt_style

            def encode(i: int, s: Sample) -> EncodedPrompt:
                return encoder.encode(prompts.policy_prompt(load_image(s), processor, style)[0])

        # The only images decoded and prompts built here: this process's rows.
        encoded = [encode(int(i), samples[i]) for i in own]
        log_sample_ids(samples, own, kind)
        meta = np.zeros((b, 2), np.int64)  # (B, [tokens, images]); other processes' rows stay 0
        meta[own] = [[len(e.input_ids), len(e.grid_thw)] for e in encoded]
        meta = gather(meta).sum(0)
        length = choose_bucket(int(meta[:, 0].max()), encoder.buckets)  # the whole batch's bucket
        local = prepare_prompts(encoder.batch(encoded, length), model_config)
        k = int(meta[:, 1].max())
        rows = np.zeros((b, 3 + 3 * k), np.int64)  # (B, [n_valid, delta, image rows, grids (k, 3)])
        img = np.concatenate([[0], np.cumsum(local.images_per_prompt)]).astype(int)
        for j, g in enumerate(own):
            grid = local.grid_thw[img[j] : img[j + 1]].reshape(-1)
            rows[g, :3] = local.n_valid[j], local.rope_deltas[j], local.image_rows[j]
            rows[g, 3 : 3 + len(grid)] = grid
        rows = gather(rows).sum(0)
        per_prompt = meta[:, 1]
        grids = np.concatenate([rows[i, 3 : 3 + 3 * per_prompt[i]].reshape(-1, 3) for i in range(b)], 0)
        patches = np.array([grids[s : s + c].prod(-1).sum() for s, c in zip(_starts(per_prompt), per_prompt)])
        c = encoder.image_processor.config.patch_dim
        pv = local.pixel_values if local.pixel_values is not None else np.zeros((0, c), np.float32)
        pixels, start = _pixels(pv, own, patches, mesh) if len(grids) else (None, np.zeros(b, np.int64))
        return cls(
            _global(local.input_ids, own, (b, length), mesh),
            _global(local.attention_mask, own, (b, length), mesh),
            _global(local.positions, own, (3, b, length), mesh, axis=1),
            pixels,
            start,
            rows[:, 0].astype(np.int32),
            rows[:, 1].astype(np.int32),
            grids,
            per_prompt,
            rows[:, 2],
            own,
            mesh,
        )

    def _images(self, rows: np.ndarray) -> tuple[jax.Array | None, np.ndarray]:
        """The replicated patches and the grid rows of prompts `rows`."""
        starts = _starts(self.images_per_prompt)
        grid = np.concatenate(
            [self.grid_thw[starts[i] : starts[i] + self.images_per_prompt[i]] for i in rows], 0
        )
        if self.pixels is None or not len(grid):
            return None, grid
        counts = [
            int(self.grid_thw[starts[i] : starts[i] + self.images_per_prompt[i]].prod(-1).sum()) for i in rows
        ]
        flat = np.concatenate(
            [np.arange(self.patch_start[i], self.patch_start[i] + c) for i, c in zip(rows, counts)]
        )
        return _take_patches(self.pixels, flat, self.mesh), grid

    def prefill(self, rows: np.ndarray, model_config: Any) -> PrefillInputs:
        """The sampler's inputs for prompts `rows` (PrefillInputs of global arrays)."""
        pv, grid = self._images(rows)
        m = self.mesh
        return PrefillInputs(
            take(self.ids, rows, m),
            take(self.positions, rows, m, axis=1),
            take(self.attention_mask, rows, m),
            self.n_valid[rows],
            self.rope_deltas[rows],
            pv,
            None if pv is None else vision_inputs(grid, model_config.vision),
            grid,
            self.images_per_prompt[rows],
            self.image_rows[rows],
        )

    def score_inputs(
        self, rows: np.ndarray, tokens: np.ndarray, mask: np.ndarray, model_config: Any
    ) -> ScoreInputs:
        """`scoring.score_inputs(index=rows)` of these prompts: the scorer's / update's micro-batch."""
        p = self.prefill(np.asarray(rows), model_config)
        return ScoreInputs(
            p.input_ids,
            p.attention_mask,
            p.positions,
            (p.n_valid + p.rope_deltas).astype(np.int32),
            p.pixel_values,
            p.vision,
            np.asarray(tokens)[rows].astype(np.int32),
            np.asarray(mask)[rows].astype(np.int32),
        )


def _starts(counts: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)


def _pixels(pv: np.ndarray, own: np.ndarray, patches: np.ndarray, mesh: Any) -> tuple[jax.Array, np.ndarray]:
    """(S, X_max, C) global array of each batch shard's patches (padded) from this process's (X, C) patches
    `pv` of rows `own`, and each prompt's flat start in its reshape to (S·X_max, C)."""
    b, s = len(patches), shd.num_batch_shards(mesh)
    per = b // s
    shard_patches = patches.reshape(s, per).sum(-1)
    x_max = max(int(shard_patches.max()), 1)
    start = np.zeros(b, np.int64)
    for k in range(s):
        start[k * per : (k + 1) * per] = k * x_max + _starts(patches[k * per : (k + 1) * per])
    c = pv.shape[-1]
    bounds = np.concatenate([[0], np.cumsum(patches[own])]).astype(int)  # local rows' patch bounds
    where = {int(g): j for j, g in enumerate(own)}

    def piece(index):
        shards = range(*index[0].indices(s))
        out = np.zeros((len(shards), x_max, c), np.float32)
        for n, k in enumerate(shards):
            rows = [where[g] for g in range(k * per, (k + 1) * per)]
            block = np.concatenate([pv[bounds[j] : bounds[j + 1]] for j in rows], 0)
            out[n, : len(block)] = block
        return out

    sharding = shd.batch_sharding(mesh, 3)
    return jax.make_array_from_callback((s, x_max, c), sharding, piece), start


@functools.cache
def _patch_taker(sharding: Any) -> Callable:
    return jax.jit(lambda x, i: jnp.take(x.reshape(-1, x.shape[-1]), i, axis=0), out_shardings=sharding)


def _take_patches(pixels: jax.Array, flat: np.ndarray, mesh: Any) -> jax.Array:
    """Patch rows `flat` of the padded shard-major pixels, replicated on every device (the vision tower's
    input)."""
    return _patch_taker(shd.replicated(mesh))(pixels, np.asarray(flat, np.int32))


def generate(
    policy: Any,
    samples: Sequence[Sample],
    mesh: Any,
    *,
    state: Any,
    group_size: int,
    max_new_tokens: int,
    temperature: float,
    top_p: float,
    seed: int,
    chunk_prompts: int | None,
    greedy: bool = False,
    encode: Callable[[int, Sample], EncodedPrompt] | None = None,
    kind: str = "rollout",
) -> Generations:
    """`Policy.generate(prompts=…)` of the rollout batch with per-process prompts: the same sampler calls
    (chunks of chunk_prompts rows, chunk i seeded seed + i), the same outputs, whole on every process.
    encode, kind: `LocalPrompts.build`'s."""
    lp = LocalPrompts.build(samples, policy.encoder, policy.config, mesh, encode=encode, kind=kind)
    state = policy.state if state is None else state
    b = len(samples)
    chunk = b if not chunk_prompts or chunk_prompts >= b else int(chunk_prompts)
    outs = []
    for i in range(0, b, chunk):
        inputs = lp.prefill(np.arange(i, i + chunk), policy.config)
        if inputs.pixel_values is not None:
            # The vision tower runs replicated: it gets the call's patches (gathered on device from every
            # process) as a host array, as in one process; a committed replicated array compiles to a program
            # whose floats differ from the one-process run's in the last bits.
            inputs = inputs._replace(pixel_values=np.asarray(inputs.pixel_values))
        outs.append(
            policy.sampler.generate(
                state,
                inputs,
                group_size=group_size,
                max_new_tokens=max_new_tokens,
                temperature=temperature,
                top_p=top_p,
                greedy=greedy,
                seed=seed + i,
            )
        )
    out = outs[0] if len(outs) == 1 else SampleOutput(
        *(np.concatenate([getattr(o, f) for o in outs]) for f in ("tokens", "logprobs", "mask")),
        max(o.steps for o in outs),
    )  # fmt: skip
    texts = [[policy.decode(out.tokens[r, g], out.mask[r, g]) for g in range(group_size)] for r in range(b)]
    return Generations(
        texts, out.tokens, out.logprobs, out.mask, lp, coords_of(samples, policy.encoder), out.steps
    )


def coords_of(samples: Sequence[Sample], encoder: Any) -> tuple:
    """Generations.coords of per-process rows: each sample's one `coordinate_map(h, w)` (as policy_prompt's),
    computed from the image shape alone, so every process has every row's."""
    return tuple((encoder.image_processor.coordinate_map(*s.image.shape[:2]),) for s in samples)


def rollout_score_inputs(gen: Generations, rows: np.ndarray, model_config: Any) -> ScoreInputs:
    """The scorer inputs of prompts `rows` (sorted) of a rollout's Generations, with just their images: from
    the global arrays of per-process rows (LocalPrompts), or `scoring.score_inputs` of the host batch."""
    if isinstance(gen.inputs, LocalPrompts):
        return gen.inputs.score_inputs(rows, gen.tokens, gen.mask, model_config)
    return scoring.score_inputs(gen.inputs, gen.tokens, gen.mask, index=rows, config=model_config)


def sample_id(s: Sample) -> str:
    """A sample's id in the NAVIMASTER_SAMPLE_IDS_DIR logs: source/episode_id/step_index."""
    return f"{s.source}/{s.episode_id}/{s.step_index}"


def log_sample_ids(samples: Sequence[Sample], built: Sequence[int], kind: str = "rollout") -> None:
    """With NAVIMASTER_SAMPLE_IDS_DIR set: one JSON line per batch in <dir>/process_<i>.jsonl, the batch's
    kind ("rollout": an offline rollout batch or dynamic-sampling round; "selected": the batch dynamic
    sampling assembles; "turn": an online sampler call; "update": the online update's rows), its sample ids,
    those of the rows this process built prompts for, and those rows' indices (padded batches repeat ids)."""
    root = os.environ.get(SAMPLE_IDS_ENV)
    if not root:
        return
    os.makedirs(root, exist_ok=True)
    line = {
        "kind": kind,
        "batch": [sample_id(s) for s in samples],
        "built": [sample_id(samples[int(i)]) for i in built],
        "rows": [int(i) for i in built],
    }
    with open(os.path.join(root, f"process_{jax.process_index()}.jsonl"), "a") as f:
        f.write(json.dumps(line) + "\n")
