"""GRPO end to end on the tiny preset: train_and_evaluate, workdir contents, SIGKILL + resume, non-finite.

One uninterrupted in-process run (the reference) is shared by the tests; the fault test runs the CLI in a
subprocess, SIGKILLs it right after its first checkpoint, resumes in-process and compares. A persistent
compilation cache (the session's, tests/conftest.py) lets the subprocess reuse the in-process compilations.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from safetensors.numpy import load_file
from toy import TOY_PARSER, tiny_assets, tiny_config

from navimaster_jax.models.loading import load_pretrained
from navimaster_jax.train import loop as loop_mod
from navimaster_jax.train import rollout as rollout_mod
from navimaster_jax.train.logger import read_metrics
from navimaster_jax.train.loop import NonFiniteError, train_and_evaluate

pytestmark = pytest.mark.e2e
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 3
_TIMING = ("time/", "perf/")


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    return tiny_assets(tmp_path_factory.mktemp("grpo_assets"))


def _config(assets, **over):
    return tiny_config(*assets, steps=STEPS, **over)


@pytest.fixture(scope="module")
def reference_run(assets, tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("run_a"))
    out = train_and_evaluate(_config(assets), workdir)
    return workdir, out


def _strip(rows):
    return [{k: v for k, v in r.items() if not k.startswith(_TIMING)} for r in rows]


def test_end_to_end_workdir(reference_run, assets):
    workdir, out = reference_run
    assert out["step"] == STEPS
    rows = read_metrics(workdir)
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    for key in (
        "reward/total",
        "reward/total/gui",
        "reward/total/embodied",
        "reward/format/gui",
        "reward/grounding/embodied",
        "parse/ok",
        "parse/no_tags",
        "advantage/std",
        "loss/loss",
        "loss/pg_loss",
        "kl/ref",
        "loss/clip_fraction",
        "entropy/sampled",
        "response/length_mean",
        "optim/learning_rate",
        "optim/grad_norm",
        "time/rollout_s",
        "time/reward_s",
        "time/logprobs_s",
        "time/update_s",
        "perf/train_tokens_per_s",
        "perf/rollout_samples",
        "perf/samples_per_s_end_to_end",
        "nonfinite/total",
    ):
        assert any(key in r for r in rows), key
    # End-to-end throughput: from the second rollout step on (it covers the finished ones), and for the run.
    assert "perf/samples_per_s_end_to_end" not in rows[0]
    cfg = json.load(open(os.path.join(workdir, "config.json")))
    per_step = cfg["rollout"]["prompts_per_rollout"] * cfg["rollout"]["group_size"]
    assert all(r["perf/rollout_samples"] == per_step for r in rows)
    assert out["perf/samples_per_s_end_to_end"] > 0
    # The toy parser gives rewards that differ inside groups: there is a learning signal.
    assert any(r["advantage/std"] > 0 for r in rows)
    assert all(r["reward/format"] == pytest.approx(1.0) for r in rows)
    cfg = json.load(open(os.path.join(workdir, "config.json")))
    assert cfg["model_path"] == assets[0] and cfg["rollout"]["group_size"] == 2
    assert any(f.startswith("events") for f in os.listdir(os.path.join(workdir, "tensorboard")))
    assert sorted(int(s) for s in os.listdir(os.path.join(workdir, "checkpoints")) if s.isdigit()) == [2, 3]
    # π_old = the sampler's log-probs here; the scorer reproduces them, so the first update starts at ρ = 1.
    assert rows[0]["kl/old_vs_new"] < 1e-8 and rows[0]["loss/ratio_mean"] == pytest.approx(1.0, abs=1e-5)
    # The export loads through the same loader and differs from the initial weights (params moved).
    model, _ = load_pretrained(out["export_dir"])
    assert model is not None
    new, old = (
        load_file(os.path.join(out["export_dir"], "model.safetensors")),
        load_file(os.path.join(assets[0], "model.safetensors")),
    )
    assert set(new) == set(old)
    assert max(float(np.abs(new[k] - old[k]).max()) for k in new) > 1e-4


def test_resume_after_sigkill(reference_run, assets, tmp_path):
    ref_dir, ref_out = reference_run
    workdir = str(tmp_path / "run_b")
    env = dict(os.environ, JAX_PLATFORMS="cpu")  # with the session's compilation cache (tests/conftest.py)
    # tests/toy.py registers the toy parser in the subprocess, then runs experiments/grpo.py.
    cmd = [
        sys.executable,
        os.path.join(ROOT, "tests", "toy.py"),
        os.path.join(ROOT, "experiments", "grpo.py"),
        f"--config={os.path.join(ROOT, 'configs', 'tiny.py')}",
        f"--workdir={workdir}",
        f"--config.model_path={assets[0]}",
        f"--config.data.dataset_dirs={assets[1]}",
        f"--config.total_steps={STEPS}",
        f"--config.rollout.parser={TOY_PARSER}",
    ]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = os.path.join(workdir, "checkpoints", "1")
    deadline = time.time() + 240
    while not os.path.isdir(first) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, (
        f"run ended before the kill (rc={proc.returncode}): {err[-2000:]}"
    )
    done = [int(s) for s in os.listdir(os.path.join(workdir, "checkpoints")) if s.isdigit()]
    assert 1 <= max(done) < STEPS

    out = train_and_evaluate(_config(assets), workdir)
    assert out["step"] == STEPS
    rows, ref_rows = read_metrics(workdir), read_metrics(ref_dir)
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))  # nothing lost, nothing duplicated
    for got, want in zip(_strip(rows), _strip(ref_rows)):
        assert got.keys() == want.keys()
        for k in got:
            assert got[k] == pytest.approx(want[k], rel=1e-5, abs=1e-6), k
    a = load_file(os.path.join(ref_out["export_dir"], "model.safetensors"))
    b = load_file(os.path.join(out["export_dir"], "model.safetensors"))
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_nonfinite_rewards_skip_then_stop(assets, tmp_path, monkeypatch):
    real = rollout_mod.score_rollouts
    calls = []

    def poisoned(inputs, config, **texts):
        total, comps = real(inputs, config, **texts)
        calls.append(1)
        return total * np.nan if len(calls) >= 2 else total, comps  # rollout step 2 onward: NaN

    monkeypatch.setattr(rollout_mod, "score_rollouts", poisoned)
    # Two updates of one prompt per rollout step (π_old recomputed by the scorer, as "auto" decides).
    c = _config(
        assets,
        **{
            "train.max_consecutive_nonfinite": 3,
            "total_steps": 8,
            "checkpoint.every_steps": None,
            "train.prompts_per_update": 1,
        },
    )
    with pytest.raises(NonFiniteError, match=r"step 4: 4 consecutive non-finite steps"):
        train_and_evaluate(c, str(tmp_path / "nan"))
    rows = read_metrics(str(tmp_path / "nan"))
    # Rollout 1 trained steps 1-2; rollout 2 (steps 3-4) was skipped, logged and counted; rollout 3 stopped.
    assert [r["step"] for r in rows] == [2, 4]
    assert rows[0]["nonfinite/total"] == 0 and np.isfinite(rows[0]["loss/loss"])
    assert rows[1]["nonfinite/skipped"] == 2 and rows[1]["nonfinite/total"] == 2
    assert loop_mod.NonFiniteError is NonFiniteError
