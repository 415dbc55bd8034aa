"""Online GRPO (configs/online_standin.py:tiny) in 2 processes × 2 CPU devices against 1 process × 4: the
same run, and every turn's sampler call and every update batch split into per-process prompts
(train/online_turns.py, train/local_rows.py). The offline path: tests/test_multiprocess.py."""

from __future__ import annotations

import io
import os
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file
from test_multiprocess import ROOT, TOY, _assert_rows_equal, _env, _ids, _rows, _sample_ids
from toy import TOY_PARSER, tiny_assets

from navimaster_jax import launch as L
from navimaster_jax.models.tokenizer import write_prompt_style
from navimaster_jax.train.local_rows import SAMPLE_IDS_ENV


def _online_args(model: str, workdir: str) -> list[str]:
    return [
        TOY,
        os.path.join(ROOT, "experiments", "grpo.py"),
        f"--config={os.path.join(ROOT, 'configs', 'online_standin.py')}:tiny",
        f"--workdir={workdir}",
        f"--config.model_path={model}",
        f"--config.rollout.parser={TOY_PARSER}",
        "--config.mesh.fsdp=2",  # 2 groups × G = 2 episodes: 4 rows per turn call, one per device
        # LoRA: adapters trained and checkpointed by every process, the frozen base sharded across both, the
        # sampler's merged weights and the merged export (process 0) built from arrays of two processes.
        "--config.optim.trainable=lora",
    ]


@pytest.fixture(scope="module")
def online_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("multiprocess_online")
    model, _ = tiny_assets(root)
    write_prompt_style(model, "compact")  # the online tiny preset's prompts (tests/test_online_train.py)
    one, two = str(root / "one_process"), str(root / "two_processes")
    r = subprocess.run([sys.executable, *_online_args(model, one)], capture_output=True, text=True,
                       env={**_env(4), SAMPLE_IDS_ENV: _ids(one)}, cwd=ROOT, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    log = io.StringIO()
    env = {**_env(), SAMPLE_IDS_ENV: _ids(two)}
    res = L.launch(_online_args(model, two), 2, devices_per_process=2, timeout_s=600, out=log, env=env)
    assert res.status == 0, log.getvalue()[-3000:]
    return one, two


@pytest.mark.slow
@pytest.mark.e2e
def test_online_grpo_in_two_processes_trains_as_one_and_splits_every_prompt(online_runs):
    """The online trainer (LoRA) in 2 × 2 equals 1 × 4 (every metric, every exported merged weight; only the
    adapted projections moved from the base), and each process
    encoded the prompts of exactly its own rows of every turn's sampler call and of every update batch:
    disjoint, together the whole call, which is the 1 × 4 run's; over the run every turn taken was sampled
    from a prompt built once and trained on from one built once."""
    one, two = online_runs
    a, b = _rows(one), _rows(two)
    assert [r["step"] for r in a] == [r["step"] for r in b] == [1, 2]
    _assert_rows_equal(b, a)
    pa = load_file(os.path.join(one, "export", "model.safetensors"))
    pb = load_file(os.path.join(two, "export", "model.safetensors"))
    base = load_file(os.path.join(os.path.dirname(one), "model", "model.safetensors"))
    changed = {k for k in base if not np.array_equal(base[k], pb[k])}  # LoRA: only the adapted projections
    projections = ("q", "k", "v", "o", "gate", "up", "down")  # lora.TEXT_TARGETS, 2 layers
    adapted = {f"model.layers.{i}.{m}.{p}_proj.weight" for i in (0, 1) for m, ps in
               (("self_attn", projections[:4]), ("mlp", projections[4:])) for p in ps}  # fmt: skip
    assert changed == adapted and len(adapted) == 14
    for k in pa:  # seen: 9.3e-9 at most (full fine-tuning at lr 1e-3: one Adam step 1.1e-6 apart)
        np.testing.assert_allclose(pb[k], pa[k], rtol=1e-5, atol=1e-6, err_msg=k)
    single, p0, p1 = _sample_ids(one, 0), _sample_ids(two, 0), _sample_ids(two, 1)
    kinds = [line["kind"] for line in single]
    assert kinds.count("update") == 2 and kinds.count("turn") >= 2 and set(kinds) == {"turn", "update"}
    assert len(single) == len(p0) == len(p1)
    for s, x, y in zip(single, p0, p1):
        assert s["kind"] == x["kind"] == y["kind"] and s["batch"] == x["batch"] == y["batch"]
        assert s["rows"] == list(range(len(s["batch"])))  # one process: every row built here
        assert not set(x["rows"]) & set(y["rows"]) and sorted(x["rows"] + y["rows"]) == s["rows"]
        for line in (x, y):
            assert line["built"] == [line["batch"][i] for i in line["rows"]]
    # Padded calls repeat ids; the distinct turns sampled are the turns trained on, each run's.
    ids = {k: {i for line in single if line["kind"] == k for i in line["batch"]} for k in ("turn", "update")}
    assert ids["turn"] == ids["update"] and len(ids["turn"]) >= 4
