"""The benches' science setting (experiments/bench_common.py, issue 14): its prompts and hyper-parameters are
configs/standin.py:base's, and a bad --setting is refused by name. The benches themselves are not run."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))

import bench_common  # noqa: E402


# Collecting the 4 prompts (the simulators) and loading the base take ≈6 s: the tests that use them are slow.
@pytest.fixture(scope="module")
def science(tmp_path_factory):
    root = bench_common.write_science_data(str(tmp_path_factory.mktemp("science")))
    model = bench_common.science_model_dir()
    return root, model, bench_common.science_samples(model, root)


@pytest.mark.slow
def test_science_prompts(science):
    """4 prompts: 2 GUI 216×480 screens and 2 embodied 448×252 frames, in the base's compact style."""
    from navimaster_jax.actions import Domain
    from navimaster_jax.models.tokenizer import PromptEncoder

    root, model, samples = science
    assert os.path.samefile(model, os.path.join(ROOT, "assets", "base_standin"))
    assert len(samples) == 4
    sizes = sorted((s.domain, s.image.shape) for s in samples)
    assert sizes == [(Domain.GUI, (480, 216, 3))] * 2 + [(Domain.EMBODIED, (252, 448, 3))] * 2
    enc = PromptEncoder.from_pretrained(model, buckets=(256, 384))
    assert enc.prompt_style == "compact"
    built = bench_common.prompts_of(samples, enc.image_processor, enc.prompt_style)
    lengths = [len(enc.encode(messages).input_ids) for messages, _ in built]
    assert all(150 < n <= 384 for n in lengths), lengths  # ≈230 tokens each, within the largest bucket
    assert all("Reply <think>" in messages[0]["content"][-1]["text"] for messages, _ in built)
    # Reused, not collected again.
    assert bench_common.write_science_data(root) == root


@pytest.mark.slow
def test_science_hparams(science):
    root = science[0]
    _, hp = bench_common.read_science(root)
    assert hp == bench_common.science_hparams()
    expected = {
        "prompts": 4,
        "group": 5,
        "new_tokens": 32,
        "temperature": 1.0,
        "beta": 0.0,
        "clip": 0.2,
        "lr": 1e-4,
        "schedule": "constant",
        "weight_decay": 0.0,
        "max_grad_norm": 1.0,
        "dtype": "float32",
        "buckets": [256, 384],
        "micro_batch_size": 20,
        "remat": False,
    }
    assert {k: hp[k] for k in expected} == expected


@pytest.mark.slow
def test_py_reward(science):
    """The baseline sides' Python reward: format + type + grounding on the sample's own action."""
    samples = science[2]
    gui = next(s for s in samples if s.domain.name == "GUI")
    x, y = gui.action.point
    hit = f'<think></think><answer>[{{"action": "click", "point": [{x:.0f}, {y:.0f}]}}]</answer>'
    miss = '<think></think><answer>[{"action": "navigate_back"}]</answer>'
    r_hit = bench_common.py_reward(hit, gui, (1.0, 1.0), 70.0, (0.1, 1.0, 1.0))
    assert 2.0 < r_hit <= 2.1
    assert bench_common.py_reward(miss, gui, (1.0, 1.0), 70.0, (0.1, 1.0, 1.0)) == pytest.approx(0.1)
    assert bench_common.py_reward("no answer", gui, (1.0, 1.0), 70.0, (0.1, 1.0, 1.0)) == 0.0


@pytest.mark.parametrize("bench", ["bench_grpo_step", "bench_rollout"])
def test_bad_setting_is_refused(bench):
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "experiments", f"{bench}.py"), "--setting=sciense"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "--setting=sciense" in proc.stderr and "<bench|science>" in proc.stderr, proc.stderr


def test_paired_speedups_are_per_round_ratios():
    """Hand case: rounds (ours, base) = (10, 2), (6, 3), (9, 1) tokens/s: ratios 5, 2, 9, median 5."""
    ours = [{"tokens_per_s": v} for v in (10.0, 6.0, 9.0)]
    base = [{"tokens_per_s": v} for v in (2.0, 3.0, 1.0)]
    got = bench_common.paired_speedups(ours, base)
    assert got == {"median": 5.0, "runs": [5.0, 2.0, 9.0], "low": 2.0, "high": 9.0}
    with pytest.raises(ValueError, match="one base run per run of ours, got 3 and 2"):
        bench_common.paired_speedups(ours, base[:2])
