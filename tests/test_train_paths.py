"""Trainer paths the end-to-end run does not take: chunked rollouts, staged data schedules, the cosine
learning rate."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
from toy import tiny_config, write_toy_dataset

from navimaster_jax.actions import Domain
from navimaster_jax.data.pools import load_pools, make_mixer
from navimaster_jax.models.standin import write_standin
from navimaster_jax.models.tokenizer import PromptEncoder
from navimaster_jax.train import loop as loop_mod
from navimaster_jax.train.config import OptimConfig, validate
from navimaster_jax.train.rollout import RolloutEngine
from navimaster_jax.train.state import learning_rate_schedule

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    root = tmp_path_factory.mktemp("paths_assets")
    return (
        write_standin(str(root / "model"), preset="tiny", seed=0),
        write_toy_dataset(str(root / "data"), n_embodied=4, n_gui=4),
    )


@pytest.mark.slow
def test_chunked_rollouts_equal_one_sampler_call(assets, tmp_path):
    """rollout.micro_batch_prompts = 1 (one sampler call per prompt, the same padded length, seed + i for
    chunk i) gives what one call over all prompts gives; at a near-zero temperature sampling is argmax,
    so tokens and the (untempered) log-probs must match."""
    cfg = validate(
        tiny_config(
            *assets,
            **{
                "rollout.prompts_per_rollout": 4,
                "rollout.temperature": 1e-4,
                "train.prompts_per_update": 4,
                "train.micro_batch_size": 8,
                "total_steps": 1,
            },
        )
    )
    run = loop_mod._Run(cfg, str(tmp_path / "run"))
    samples = run.next_samples()
    chunked = RolloutEngine(
        run.engine.policy,
        dataclasses.replace(cfg, rollout=dataclasses.replace(cfg.rollout, micro_batch_prompts=1)),
    )
    sampler = run.engine.policy.sampler
    calls_before = len(sampler.prefill_rows)
    whole = run.engine.run(run.state.params, samples, seed=7)
    parts = chunked.run(run.state.params, samples, seed=7)
    assert sampler.prefill_rows[calls_before:] == [4, 1, 1, 1, 1]  # one call, then four
    a, b = parts.generations, whole.generations
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_allclose(a.logprobs, b.logprobs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(parts.rewards, whole.rewards)


@pytest.mark.parametrize(
    "stages,first,second",
    [("gui_then_embodied", Domain.GUI, Domain.EMBODIED), ("embodied_then_gui", Domain.EMBODIED, Domain.GUI)],
)
def test_staged_schedules_train_one_domain_after_the_other(assets, stages, first, second):
    """config.data.stages: all epochs of the first domain, then all of the second (appendix E)."""
    model, _ = assets
    cfg = validate(tiny_config(*assets, **{"data.stages": stages, "data.num_epochs": 2}))
    d = cfg.data
    pools, _ = load_pools(
        d.dirs,
        PromptEncoder.from_pretrained(model, buckets=d.prompt_buckets),
        max_prompt_length=d.max_prompt_length,
    )

    def mixer_of(c):
        return make_mixer(
            pools,
            c.data.ratio,
            total=c.data.total_samples,
            stages=c.data.stages,
            epochs=c.data.num_epochs,
            seed=c.seed,
        )

    mixer = mixer_of(cfg)
    domains = [next(mixer).domain for _ in range(len(mixer))]
    n_first = 2 * len(mixer.selected["gui" if first is Domain.GUI else "embodied"])
    assert domains[:n_first] == [first] * n_first and set(domains[n_first:]) == {second}
    mixed = mixer_of(validate(tiny_config(*assets)))
    seq = [next(mixed).domain for _ in range(len(mixed))]
    assert seq[: len(seq) // 2].count(Domain.GUI) not in (0, len(seq) // 2)  # the mixed schedule interleaves


def test_cosine_schedule_with_warmup_by_hand():
    cfg = OptimConfig(
        learning_rate=1e-3,
        schedule="cosine",
        warmup_steps=4,
        end_learning_rate=1e-4,
        weight_decay=0.0,
        b1=0.9,
        b2=0.999,
        eps=1e-8,
        max_grad_norm=1.0,
        trainable="full",
    )
    sched = learning_rate_schedule(cfg, total_steps=24)
    for step, want in [
        (0, 0.0),
        (2, 5e-4),
        (4, 1e-3),
        (14, 1e-4 + 0.9e-3 * 0.5 * (1 + math.cos(math.pi * 0.5))),
        (24, 1e-4),
        (40, 1e-4),
    ]:
        assert float(sched(step)) == pytest.approx(want, rel=1e-5, abs=1e-12), step
    linear = learning_rate_schedule(
        dataclasses.replace(cfg, schedule="linear", warmup_steps=0), total_steps=10
    )
    assert float(linear(5)) == pytest.approx(5.5e-4) and float(linear(10)) == pytest.approx(1e-4)
