"""The GRPO loop in 2 processes × 2 CPU devices (navimaster_jax.launch, gloo collectives) against the same run
in 1 process × 4 devices: the multi-host code path, end to end, on localhost."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from safetensors.numpy import load_file
from toy import TOY_PARSER, write_toy_dataset

from navimaster_jax import launch as L
from navimaster_jax.models.standin import write_standin
from navimaster_jax.train.local_rows import SAMPLE_IDS_ENV

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOY = os.path.join(ROOT, "tests", "toy.py")
_TIMING = ("time/", "perf/", "seconds", "memory/")


def _args(model: str, data: str, workdir: str) -> list[str]:
    return [
        TOY,  # registers the toy parser (varying rewards), then runs the trainer's entry point
        os.path.join(ROOT, "experiments", "grpo.py"),
        f"--config={os.path.join(ROOT, 'configs', 'tiny.py')}",
        f"--workdir={workdir}",
        f"--config.model_path={model}",
        f"--config.data.dataset_dirs={data}",
        f"--config.rollout.parser={TOY_PARSER}",
        "--config.mesh.fsdp=2",  # data × fsdp = 2 × 2 over the four devices, in both runs
        "--config.rollout.prompts_per_rollout=4",
        "--config.train.prompts_per_update=4",
        "--config.train.micro_batch_size=8",  # 4 prompts × G = 2: one prompt per device
        "--config.total_steps=3",  # the kill test resumes step 1's checkpoint in 2 × 2, dies in step 3
        "--config.checkpoint.keep=3",
        # DAPO's dynamic sampling: each round builds its own rows per process, and so does the batch
        # select() assembles from the rounds' informative groups (the toy rewards vary within most groups).
        "--config.rollout.dynamic_sampling.enabled=True",
    ]


def _env(devices: int | None = None) -> dict[str, str]:
    """CPU only; the session's compilation cache (tests/conftest.py) comes with os.environ and is shared by
    every run (each layout compiles once)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if devices is not None:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _rows(workdir: str) -> list[dict]:
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        lines = f.read().splitlines()
    rows = [json.loads(line) for line in lines]  # every line whole JSON: no interleaved writes
    return [{k: v for k, v in r.items() if not k.startswith(_TIMING)} for r in rows]


def _assert_rows_equal(got: list[dict], want: list[dict]) -> None:
    """Metrics rows (timings dropped) pairwise with the same keys and values (rel 1e-5, abs 1e-6)."""
    for rg, rw in zip(got, want):
        assert rg.keys() == rw.keys()
        for k in rw:
            assert rg[k] == pytest.approx(rw[k], rel=1e-5, abs=1e-6), k


def _ids(workdir: str) -> str:
    """Where a run of the fixture logs the sample ids each process built prompts for (local_rows)."""
    return workdir + "_sample_ids"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("multiprocess")
    model = write_standin(str(root / "model"), preset="tiny", seed=0)
    data = write_toy_dataset(str(root / "data"), n_embodied=8, n_gui=4)
    one, two = str(root / "one_process"), str(root / "two_processes")
    r = subprocess.run(
        [sys.executable, *_args(model, data, one)],
        capture_output=True,
        text=True,
        env={**_env(4), SAMPLE_IDS_ENV: _ids(one)},  # the 1 × 4 resume below reuses this run's compilations
        cwd=ROOT,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    log = str(root / "launch.log")
    with open(log, "w") as out:
        env = {**_env(), SAMPLE_IDS_ENV: _ids(two)}
        res = L.launch(_args(model, data, two), 2, devices_per_process=2, timeout_s=600, out=out, env=env)
    assert res.status == 0, open(log).read()[-3000:]
    return one, two, open(log).read()


@pytest.mark.slow
@pytest.mark.e2e
def test_two_processes_train_exactly_as_one(runs):
    one, two, log = runs
    a, b = _rows(one), _rows(two)
    assert [r["step"] for r in a] == [r["step"] for r in b] == [1, 2, 3]  # written once, by process 0
    _assert_rows_equal(b, a)  # the same rollouts (toy rewards hash the sampled text) and the same losses
    pa = load_file(os.path.join(one, "export", "model.safetensors"))
    pb = load_file(os.path.join(two, "export", "model.safetensors"))
    assert pa.keys() == pb.keys()
    for k in pa:
        np.testing.assert_allclose(pb[k], pa[k], rtol=1e-5, atol=1e-6, err_msg=k)
    assert "[rank 1]" in log and "finished at step 3" in log


@pytest.mark.slow
@pytest.mark.e2e
def test_checkpoints_are_written_by_every_process_and_logs_once(runs):
    _, two, _ = runs
    state = os.path.join(two, "checkpoints", "3", "state")
    assert {"ocdbt.process_0", "ocdbt.process_1"} <= set(os.listdir(state))  # orbax: every process saves
    events = [f for f in os.listdir(os.path.join(two, "tensorboard")) if f.startswith("events")]
    assert len(events) == 1, events  # TensorBoard written by process 0 only


def _sample_ids(workdir: str, process: int) -> list[dict]:
    with open(os.path.join(_ids(workdir), f"process_{process}.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.mark.slow
@pytest.mark.e2e
def test_each_process_builds_only_its_own_rows_of_every_batch(runs):
    """In 2 × 2 (data × fsdp = 2 × 2, one prompt per device) process p built the prompts of rows 2p, 2p + 1 of
    each batch, and of no other: the two sets are disjoint and together the whole batch, which is the 1 × 4
    run's (the schedule stays global); one process built every prompt itself. The batches are every dynamic
    sampling round's and then the trained one select() assembled, per rollout step; over the run every
    sample the schedule drew was built exactly once per batch it is in, by one process."""
    one, two, _ = runs
    single = _sample_ids(one, 0)
    assert not os.path.exists(os.path.join(_ids(one), "process_1.jsonl"))
    p0, p1 = _sample_ids(two, 0), _sample_ids(two, 1)
    assert len(single) == len(p0) == len(p1) >= 4  # per rollout step: ≥ 1 round, then the selected batch
    for s, a, b in zip(single, p0, p1):
        assert s["batch"] == a["batch"] == b["batch"] and len(set(s["batch"])) == 4
        assert s["built"] == s["batch"]
        assert (a["built"], b["built"]) == (a["batch"][:2], a["batch"][2:])
        assert not set(a["built"]) & set(b["built"])
        assert sorted(a["built"] + b["built"]) == sorted(a["batch"])


@pytest.mark.slow
@pytest.mark.e2e
def test_global_arrays_from_per_process_rows_equal_the_host_batch(runs):
    """tests/local_rows_probe.py in 2 × 2: each process encodes its 4 of 8 prompts, and the assembled sampler
    and scorer inputs (chunks, micro-batches across the processes' rows, ones that do not split) equal the
    host batch of all 8 exactly."""
    one, _, _ = runs
    model, data = os.path.join(os.path.dirname(one), "model"), os.path.join(os.path.dirname(one), "data")
    log = io.StringIO()
    probe = os.path.join(ROOT, "tests", "local_rows_probe.py")
    res = L.launch([probe, model, data], 2, devices_per_process=2, timeout_s=300, out=log, env=_env())
    assert res.status == 0, log.getvalue()[-3000:]
    for p in (0, 1):
        assert (
            f"[rank {p}] process {p}: built rows {list(range(4 * p, 4 * p + 4))}; 7 row sets"
            in log.getvalue()
        )


def _from_step_one(src: str, dst: str) -> str:
    """A copy of run `src` as it was after step 1 (its step-1 checkpoint; later ones and the export removed)."""
    shutil.copytree(src, dst)
    for later in ("2", "3"):
        shutil.rmtree(os.path.join(dst, "checkpoints", later))
    shutil.rmtree(os.path.join(dst, "export"))
    return dst


def _assert_params_equal(run: str, want_run: str) -> None:
    want = load_file(os.path.join(want_run, "export", "model.safetensors"))
    got = load_file(os.path.join(run, "export", "model.safetensors"))
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-5, atol=1e-5, err_msg=f"{run}: {k}")


@pytest.mark.slow
@pytest.mark.e2e
def test_checkpoints_restore_across_layouts_and_a_rank_killed_mid_run_stops_the_run(runs, tmp_path):
    """The 1 × 4 run's step-1 checkpoint resumed by 2 processes × 2 devices (orbax reshards on restore),
    which train step 2 and checkpoint it; rank 1 is then SIGKILLed while it trains step 3: the launcher ends
    rank 0 (blocked in a collective with the dead rank) within its grace and reports rank 1's signal. The
    same arguments relaunched in 1 process × 4 devices resume the 2 × 2 checkpoint of step 2 (resharded
    again) and end at the uninterrupted run's params, with its metrics and one row per step."""
    one, _, _ = runs
    model, data = os.path.join(os.path.dirname(one), "model"), os.path.join(os.path.dirname(one), "data")
    wd = _from_step_one(one, str(tmp_path / "killed"))
    ckpt = os.path.join(wd, "checkpoints", "2")
    log = io.StringIO()
    res = L.launch(_args(model, data, wd), 2, devices_per_process=2, timeout_s=600, grace_s=2.0, out=log,
                   env={**_env(), "TOY_SIGKILL_WHEN": f"1:{ckpt}"})  # fmt: skip
    ended = time.time()
    text = log.getvalue()
    assert res.status == 128 + 9 and res.first_failure == 1, text[-3000:]  # SIGKILL = 9
    assert "resumed from" in text and "[launch] rank 1 failed (exit status 137)" in text
    killed_at = float(open(ckpt + ".killed").read())
    assert ended - killed_at < 2.0 + 15.0, ended - killed_at  # the grace plus the poll and the teardown
    assert not os.path.exists(os.path.join(wd, "export"))  # it did not finish
    assert {"ocdbt.process_0", "ocdbt.process_1"} <= set(os.listdir(os.path.join(ckpt, "state")))
    r = subprocess.run([sys.executable, *_args(model, data, wd)], capture_output=True, text=True, env=_env(4),
                       cwd=ROOT, timeout=600)  # fmt: skip
    assert r.returncode == 0 and "resumed from" in r.stderr, r.stderr[-3000:]
    _assert_params_equal(wd, one)
    got, want = _rows(wd), _rows(one)
    assert [r["step"] for r in got] == [1, 2, 3]
    _assert_rows_equal(got, want)  # step 2 trained in 2 × 2 from the 1 × 4 checkpoint, step 3 in 1 × 4 again
