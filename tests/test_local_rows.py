"""train/local_rows: which rows of the rollout batch each process builds (fake process layouts), every sample
of an epoch built exactly once across processes, and the error for a batch that does not split."""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import types

import numpy as np
import pytest
from toy import toy_trajectories

from navimaster_jax.data.pools import make_mixer
from navimaster_jax.data.samples import samples_from_trajectory
from navimaster_jax.train import local_rows as lr
from navimaster_jax.train.loop import _Run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _devices(*processes: int, data: int) -> np.ndarray:
    """A fake (data, fsdp) device grid: device k (data-major) belongs to processes[k]."""
    flat = [types.SimpleNamespace(process_index=p, id=k) for k, p in enumerate(processes)]
    return np.asarray(flat, dtype=object).reshape(data, -1)


def test_rows_follow_the_batch_shards_of_each_process():
    # 2 processes × 2 devices, data × fsdp = 2 × 2 (make_mesh's order: process 0's devices first).
    assert [r.tolist() for r in lr.rows_by_process(_devices(0, 0, 1, 1, data=2), 8)] == [
        [0, 1, 2, 3],
        [4, 5, 6, 7],
    ]
    # data × fsdp = 1 × 4 over the same processes: the same blocks (the batch axis is data-major).
    assert [r.tolist() for r in lr.rows_by_process(_devices(0, 0, 1, 1, data=1), 4)] == [[0, 1], [2, 3]]
    # Devices of the processes interleaved in the mesh: each process holds every other shard.
    assert [r.tolist() for r in lr.rows_by_process(_devices(0, 1, 0, 1, data=2), 8)] == [
        [0, 1, 4, 5],
        [2, 3, 6, 7],
    ]
    # One process: every row.
    assert lr.rows_by_process(_devices(0, 0, 0, 0, data=2), 4)[0].tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("layout", [(0, 0, 1, 1), (0, 1, 0, 1), (0, 1, 2, 3), (0, 0, 0, 0, 1, 1, 1, 1)])
def test_an_epoch_builds_every_sample_once_across_processes(layout):
    """The trainer's schedule (its own next_samples over the DataMixer) for one epoch, each step's batch split
    by the process layout: no sample built twice, none dropped, the processes' sets disjoint."""
    samples = [s for t in toy_trajectories(8, 4) for s in samples_from_trajectory(t)]  # 8 + 8 samples
    pools = {
        "embodied": [s for s in samples if s.task != "gui"],
        "gui": [s for s in samples if s.task == "gui"],
    }
    mixer = make_mixer(pools, (1.0, 1.0), total=None, stages="mix", epochs=2, seed=3)
    b = len(layout)  # one prompt per device
    run = types.SimpleNamespace(
        mixer=mixer, cfg=types.SimpleNamespace(rollout=types.SimpleNamespace(prompts_per_rollout=b))
    )
    rows = lr.rows_by_process(_devices(*layout, data=2), b)
    epoch = len(mixer) // mixer.epochs  # 16 samples per epoch
    built: dict[int, list[str]] = collections.defaultdict(list)
    for _ in range(epoch // b):
        batch = _Run.next_samples(run)
        for p, own in enumerate(rows):
            built[p] += [lr.sample_id(batch[i]) for i in own]
    ids = sorted(lr.sample_id(s) for s in samples)
    assert sorted(i for p in built for i in built[p]) == ids  # every sample exactly once
    for p in built:
        for q in built:
            assert p == q or not set(built[p]) & set(built[q])
    assert {len(v) for v in built.values()} == {epoch // len(rows)}  # equal shares


def test_a_batch_that_does_not_split_names_the_fields():
    with pytest.raises(ValueError, match=r"config.rollout.prompts_per_rollout=6 prompts cannot be split evenly "
                       r"over the 4 batch shards \(config.mesh data × fsdp = 2 × 2\) of 2 process"):  # fmt: skip
        lr.rows_by_process(_devices(0, 0, 1, 1, data=2), 6)


def test_the_trainer_refuses_it_before_loading_anything(tmp_path):
    """prompts_per_rollout = 6 over 4 devices: the ValueError comes from _Run before the model or data load
    (the model directory exists, the dataset does not: a later check would name the data)."""
    model = tmp_path / "model"
    model.mkdir()
    code = (
        "import sys; sys.path.insert(0, 'tests'); from toy import tiny_config; "
        "from navimaster_jax.train.loop import train_and_evaluate; "
        f"c = tiny_config({str(model)!r}, {str(tmp_path / 'nodata')!r}, 1, **{{'mesh.fsdp': 2, "
        "'rollout.prompts_per_rollout': 6, 'train.prompts_per_update': 6, 'train.micro_batch_size': 12}); "
        f"train_and_evaluate(c, {str(tmp_path / 'wd')!r})"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=4")
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300
    )
    assert r.returncode != 0
    assert "ValueError: config.rollout.prompts_per_rollout=6 prompts cannot be split evenly over the 4 batch " \
           "shards (config.mesh data × fsdp = 2 × 2) of 1 process" in r.stderr, r.stderr[-2000:]  # fmt: skip
    assert not (tmp_path / "wd" / "checkpoints").exists()


def test_lazy_pools_hold_shapes_only_and_decode_the_same_pixels(tmp_path):
    """The trainer's pools (lazy_images): each observation a zero-stride placeholder of its shape until
    load_image decodes it (each process decodes only its own rows), to the eager pools' pixels exactly."""
    from toy import write_toy_dataset

    from navimaster_jax.data.pools import load_pools
    from navimaster_jax.data.samples import load_image

    class Encoder:  # what load_pools measures prompts with: any count fits
        image_processor = types.SimpleNamespace(
            coordinate_map=lambda h, w: types.SimpleNamespace(scale_xy=(1, 1))
        )
        prompt_style = "paper"

        def count_tokens(self, messages, sizes):
            return 1

    data = write_toy_dataset(str(tmp_path / "data"), n_embodied=3, n_gui=2)
    eager, _ = load_pools([data], Encoder(), max_prompt_length=10)
    lazy, _ = load_pools([data], Encoder(), max_prompt_length=10, lazy_images=True)
    for name in eager:
        assert len(lazy[name]) == len(eager[name]) > 0
        for a, b in zip(eager[name], lazy[name]):
            assert b.image.shape == a.image.shape and b.image.strides[:2] == (0, 0) and b.image_file
            assert a.image_file is None and load_image(a) is a
            got = load_image(b)
            assert got.image_file is None and got.image.dtype == a.image.dtype
            np.testing.assert_array_equal(got.image, a.image)
            assert got.key == a.key and got.history == a.history and got.action == a.action
