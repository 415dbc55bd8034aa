"""A program for tests/test_multiprocess.py, run by navimaster_jax.launch in several processes (not a test module).

python tests/local_rows_probe.py MODEL DATA

Eight toy prompts (GUI ones with history, one larger image) on a data × fsdp = 2 × 2 mesh over every process's devices:
`LocalPrompts.build` encodes only this process's rows (counted), and the global arrays it assembles — the
sampler's inputs for all rows and for chunks, the scorer's micro-batches, also ones whose rows other processes
built and ones that do not split over the devices — equal, whole, the host batch of every prompt.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import numpy as np

from navimaster_jax.data import prompts
from navimaster_jax.data.pools import load_pools
from navimaster_jax.models.host_memory import to_host
from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.models.sampling import prepare_prompts
from navimaster_jax.models.scoring import score_inputs
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.runtime import fail_fast
from navimaster_jax.train import local_rows as lr
from navimaster_jax.train import sharding as shd
from navimaster_jax.train.config import MeshConfig

ROW_SETS = ([0, 1, 2, 3, 4, 5, 6, 7], [0, 1, 2, 3], [4, 5, 6, 7], [2, 3, 4, 5], [1, 2, 5, 6], [3, 4], [6])


def _same(a, b, what: str) -> None:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb), what
    for x, y in zip(la, lb):
        x, y = to_host(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y), what


def main(model: str, data: str) -> int:
    assert shd.maybe_initialize_distributed("auto"), "the launcher's environment did not reach the process"
    encoder = PromptEncoder.from_pretrained(model)
    pools, _ = load_pools([data], encoder, max_prompt_length=4096)
    samples = pools["gui"][:3] + pools["embodied"][:5]
    big = np.kron(samples[5].image, np.ones((2, 2, 1), np.uint8))  # a larger image: more patches in one row
    samples[5] = dataclasses.replace(samples[5], image=big, depth=None, target_mask=None)
    _, config = load_pretrained(model)
    mesh = shd.make_mesh(MeshConfig(data=2, fsdp=2, distributed="auto"))
    encode, built = encoder.encode, []

    def counting(messages, *args, **kwargs):
        built.append(messages)
        return encode(messages, *args, **kwargs)

    encoder.encode = counting
    local = lr.LocalPrompts.build(samples, encoder, config, mesh)
    encoder.encode = encode
    own = lr.rows_by_process(mesh.devices, len(samples))[jax.process_index()]
    assert (
        local.own.tolist()
        == own.tolist()
        == list(range(4 * jax.process_index(), 4 * jax.process_index() + 4))
    )
    mine = [prompts.policy_prompt(samples[i], encoder.image_processor, encoder.prompt_style)[0] for i in own]
    assert built == mine, "encoded other processes' prompts"
    every = [prompts.policy_prompt(s, encoder.image_processor, encoder.prompt_style)[0] for s in samples]
    host = prepare_prompts(encoder.batch([encoder.encode(m) for m in every]), config)
    rng = np.random.default_rng(0)
    tokens = rng.integers(0, 200, (len(samples), 2, 5)).astype(np.int32)
    mask = (rng.random(tokens.shape) < 0.8).astype(np.int32)
    for rows in ROW_SETS:
        rows = np.asarray(rows)
        want = prepare_prompts(
            encoder.batch([encoder.encode(every[i]) for i in rows], host.input_ids.shape[1]), config
        )
        _same(local.prefill(rows, config), want, f"prefill {rows}")
        ref = score_inputs(host, tokens, mask, index=rows, config=config)
        _same(local.score_inputs(rows, tokens, mask, config), ref, f"score_inputs {rows}")
    print(
        f"process {jax.process_index()}: built rows {own.tolist()}; {len(ROW_SETS)} row sets equal the host batch"
    )
    return 0


if __name__ == "__main__":
    sys.exit(fail_fast(main)(*sys.argv[1:]))
