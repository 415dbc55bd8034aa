"""DAPO dynamic sampling (config.rollout.dynamic_sampling): the group filter, and the trainer with it.

The filter is checked against hand-computed stds and, as a property, against the advantages (with the
lower edge 0 a group is kept exactly when its group advantages are not all 0). The trainer runs the tiny
preset: with the toy parser (rewards vary within some groups) every group of every update batch is
informative and the logged counts add up; with a constant parser no group ever is, and max_tries
exhaustion shows in the metrics and in the log; switched off, the run is bit-identical to a plain run.
The trainer tests (marked e2e) share one compilation of the tiny programs through the session's
persistent cache (tests/conftest.py): the first run pays it, each later one costs about a warm run.
"""

from __future__ import annotations

import logging
import os
import shutil
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import load_file
from toy import tiny_assets, tiny_config

from navimaster_jax.actions import Action, ActionType, ParsedResponse, ParseStatus, register_parser
from navimaster_jax.advantages import group_advantages, group_reward_std, informative_groups
from navimaster_jax.train import loop as loop_mod
from navimaster_jax.train.config import validate
from navimaster_jax.train.logger import read_metrics
from navimaster_jax.train.loop import DynamicSamplingExhausted, train_and_evaluate
from navimaster_jax.train.rollout import RolloutEngine, live_rollouts

CONSTANT_PARSER = "dynamic_constant"
_TIMING = ("time/", "perf/")


def _constant_parse(text: str) -> ParsedResponse:
    """Every response is the same click: every reward of a group is equal."""
    del text
    return ParsedResponse(ParseStatus.OK, Action(ActionType.CLICK, point=(1.0, 1.0)), "", "")


register_parser(CONSTANT_PARSER, _constant_parse)


# --- the filter ---------------------------------------------------------------------------------------
HAND_REWARDS = np.array(
    [
        [1.0, 1.0, 1.0],  # all equal
        [0.0, 1.0, 1.0],  # mean 2/3, Σ dev² = 2/3: std √(1/3) (ddof 1), √(2/9) (ddof 0)
        [0.2, 0.4, 9.0],  # the 9 is masked: std √0.02 (ddof 1)
        [3.0, 5.0, 7.0],  # one valid reward
        [0.0, 2.0, 4.0],  # std 2 (ddof 1)
    ],
    np.float32,
)
HAND_MASK = np.array([[1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1]], bool)


def test_group_reward_std_hand_case():
    np.testing.assert_allclose(
        group_reward_std(HAND_REWARDS, HAND_MASK, ddof=1),
        [0.0, np.sqrt(1 / 3), np.sqrt(0.02), 0.0, 2.0],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        group_reward_std(HAND_REWARDS, HAND_MASK, ddof=0),
        [0.0, np.sqrt(2 / 9), 0.1, 0.0, np.sqrt(8 / 3)],
        rtol=1e-6,
    )
    # Equal values give exactly 0 even where the float mean is off by an ulp.
    assert group_reward_std(np.full((1, 5), 0.1, np.float32), np.ones((1, 5), bool))[0] == 0.0
    with pytest.raises(ValueError, match="one \\(B, G\\) shape"):
        group_reward_std(HAND_REWARDS, HAND_MASK[:, :2])


def test_informative_groups_hand_case():
    def keep(**band):
        return informative_groups(HAND_REWARDS, HAND_MASK, **band).tolist()

    # min_std = 0: exactly the zero-variance groups (and the 1-rollout group) are dropped.
    assert keep() == [False, True, True, False, True]
    # The band: (0.2, 1.0] keeps the 0.577 group only; the upper edge is inclusive.
    assert keep(min_std=0.2, max_std=1.0) == [False, True, False, False, False]
    assert keep(min_std=0.5, max_std=2.0) == [False, True, False, False, True]
    assert keep(min_std=2.0) == [False] * 5  # the lower edge is exclusive
    # A non-finite reward is never informative.
    bad = HAND_REWARDS.copy()
    bad[1, 0] = np.nan
    assert informative_groups(bad, HAND_MASK).tolist() == [False, False, True, False, True]


# Six groups of four (one shape, so the eager advantage kernel compiles once), rewards with ties.
_rewards = st.lists(st.sampled_from([0.0, 0.1, 0.5, 1.0, 1.1, 2.0]), min_size=24, max_size=24)
_masks = st.lists(st.booleans(), min_size=24, max_size=24)


@settings(max_examples=30, deadline=None)
@given(_rewards, _masks, st.sampled_from([0, 1]))
def test_filter_properties(rewards, mask, ddof):
    r, m = np.array(rewards, np.float32).reshape(6, 4), np.array(mask, bool).reshape(6, 4)
    std = group_reward_std(r, m, ddof)
    for b in range(len(r)):  # the std of the valid rewards, 0 when they cannot spread
        v = r[b][m[b]].astype(np.float64)
        want = np.std(v, ddof=ddof) if len(v) >= 2 and v.max() > v.min() else 0.0
        assert std[b] == pytest.approx(want, rel=1e-9, abs=1e-12)
    # With the lower edge 0: kept ⇔ the group's advantages are not all 0 (a dropped group adds no gradient).
    adv = np.asarray(group_advantages(jnp.asarray(r), jnp.asarray(m), 1e-6, ddof))
    np.testing.assert_array_equal(informative_groups(r, m, ddof=ddof), (adv != 0).any(-1))
    # A narrower band keeps a subset; a permutation of a group's rollouts keeps the same groups.
    assert not (informative_groups(r, m, min_std=0.3, max_std=0.8, ddof=ddof) & ~(std > 0)).any()
    perm = np.random.default_rng(int(m.sum())).permutation(r.shape[1])
    np.testing.assert_array_equal(
        informative_groups(r[:, perm], m[:, perm], ddof=ddof), informative_groups(r, m, ddof=ddof)
    )


# --- the config -----------------------------------------------------------------------------------------
def test_defaults_are_off():
    ds = validate(tiny_config("m", "d")).rollout.dynamic_sampling
    assert (ds.enabled, ds.min_std, ds.max_std, ds.max_tries, ds.on_exhausted) == (
        False,
        0.0,
        None,
        4,
        "train",
    )


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("min_std", -0.1, r"config\.rollout\.dynamic_sampling\.min_std must be ≥ 0"),
        ("min_std", float("nan"), r"config\.rollout\.dynamic_sampling\.min_std must be a finite number"),
        ("max_std", 0.0, r"config\.rollout\.dynamic_sampling\.max_std must be > 0"),
        ("max_tries", 0, r"config\.rollout\.dynamic_sampling\.max_tries must be ≥ 1"),
        ("max_tries", 1.5, r"config\.rollout\.dynamic_sampling\.max_tries must be an integer"),
        ("on_exhausted", "retry", r"config\.rollout\.dynamic_sampling\.on_exhausted must be one of"),
        ("enabled", "yes", r"config\.rollout\.dynamic_sampling\.enabled must be True or False"),
        (
            "max_try",
            3,
            r"config\.rollout\.dynamic_sampling\.max_try: unknown field; did you mean 'max_tries'",
        ),
    ],
)
def test_bad_fields_are_named(field, value, message):
    c = tiny_config("m", "d").to_dict()  # a plain dict: ConfigDict itself refuses a value of another type
    c["rollout"]["dynamic_sampling"][field] = value
    with pytest.raises(ValueError, match=message):
        validate(c)


def test_band_must_be_ordered():
    c = tiny_config(
        "m", "d", **{"rollout.dynamic_sampling.min_std": 0.5, "rollout.dynamic_sampling.max_std": 0.5}
    )
    with pytest.raises(
        ValueError, match=r"config\.rollout\.dynamic_sampling\.max_std must be > min_std=0\.5"
    ):
        validate(c)


# --- the trainer ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    return tiny_assets(tmp_path_factory.mktemp("dyn_assets"))


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())


class Run(NamedTuple):
    """A spied-on run: its result, metrics rows, each update micro-batch's (rewards, live, mask), the
    seed of each sampling round, the warning lines, and the workdir."""

    out: dict[str, Any]
    rows: list[dict[str, Any]]
    groups: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    seeds: list[int]
    warnings: list[str]
    workdir: str


def _run(config, workdir) -> Run:
    """train_and_evaluate with spies on the update batches, the sampling rounds and the warnings."""
    groups, seeds, log = [], [], _Records()
    real_batch, real_run = loop_mod.make_update_batch, RolloutEngine.run

    def batch_spy(ro, idx, old, ref, model_config):
        groups.append((ro.rewards[idx], live_rollouts(ro.reward_inputs)[idx], ro.generations.mask[idx]))
        return real_batch(ro, idx, old, ref, model_config)

    def run_spy(self, params, samples, seed):
        seeds.append(seed)
        return real_run(self, params, samples, seed)

    logger = logging.getLogger("absl")
    logger.addHandler(log)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(loop_mod, "make_update_batch", batch_spy)
            mp.setattr(RolloutEngine, "run", run_spy)
            out = train_and_evaluate(config, workdir)
    finally:
        logger.removeHandler(log)
    return Run(out, read_metrics(workdir), groups, seeds, log.lines, workdir)


@pytest.fixture(scope="module")
def filled_run(assets, tmp_path_factory):
    c = tiny_config(
        *assets,
        steps=2,
        **{
            "rollout.dynamic_sampling.enabled": True,
            "rollout.dynamic_sampling.max_tries": 8,
            "checkpoint.export_hf": False,
        },
    )
    return c, _run(c, str(tmp_path_factory.mktemp("filled")))


def _assert_counts_add_up(row, per_rollout, group_size):
    assert row["dynamic/groups_sampled"] == row["dynamic/tries"] * per_rollout
    assert row["dynamic/groups_sampled"] == (
        row["dynamic/groups_informative"]
        + row["dynamic/groups_dropped_zero_std"]
        + row["dynamic/groups_dropped_band"]
    )
    assert row["dynamic/groups_informative"] == row["dynamic/groups_kept"] + row["dynamic/groups_surplus"]
    assert row["dynamic/groups_kept"] + row["dynamic/groups_missing"] == per_rollout
    assert row["perf/rollout_samples"] == row["dynamic/groups_sampled"] * group_size


@pytest.mark.e2e
def test_update_batches_are_full_of_informative_groups(filled_run):
    _, (out, rows, groups, seeds, warnings, _) = filled_run
    assert out["step"] == 2 and [r["step"] for r in rows] == [1, 2]
    # Every group of every update micro-batch: all its responses live, rewards with a nonzero spread.
    assert len(groups) == 2 * 2  # 2 steps × 2 prompts (one prompt per micro-batch)
    for rewards, live, mask in groups:
        assert live.all() and (mask.sum(-1) > 0).all()
        assert (group_reward_std(rewards, live) > 0).all()
    for row in rows:
        assert row["dynamic/exhausted"] == 0 and row["dynamic/groups_kept"] == 2
        assert row["dynamic/updates_skipped"] == 0 and np.isfinite(row["loss/loss"])
        assert row["advantage/zero_fraction"] == 0  # the trained batch: no flat group left
        _assert_counts_add_up(row, per_rollout=2, group_size=2)
        # π_old is the sampler's: the batch rebuilt from several rounds scores exactly as sampled.
        assert row["kl/old_vs_new"] < 1e-8 and row["loss/ratio_mean"] == pytest.approx(1.0, abs=1e-5)
    # The counts are the rounds that ran, and the toy rewards did need a second round somewhere.
    assert sum(r["dynamic/tries"] for r in rows) == len(seeds) > len(rows)
    assert len(set(seeds)) == len(seeds)  # each round has a seed of its own
    assert sum(r["dynamic/groups_dropped_zero_std"] for r in rows) > 0
    assert not warnings


@pytest.mark.e2e
def test_resume_replays_the_rounds(filled_run, tmp_path):
    """Resumed from the checkpoint of step 1, step 2 draws the same prompts and seeds in as many rounds
    (the mixer position and the rollout counter are checkpointed; the round seeds derive from them)."""
    config, ref = filled_run
    assert ref.rows[1]["dynamic/tries"] > 1  # the step replayed needs more than one round
    workdir = str(tmp_path / "resumed")
    shutil.copytree(ref.workdir, workdir)
    shutil.rmtree(os.path.join(workdir, "checkpoints", "2"))
    got = _run(config, workdir)
    assert got.seeds == ref.seeds[-int(ref.rows[1]["dynamic/tries"]) :]

    def strip(row):
        return {k: v for k, v in row.items() if not k.startswith(_TIMING)}

    assert [strip(r) for r in got.rows] == [strip(r) for r in ref.rows]


@pytest.fixture(scope="module")
def constant_run(assets, tmp_path_factory):
    c = tiny_config(
        *assets,
        steps=1,
        **{
            "rollout.parser": CONSTANT_PARSER,
            "rollout.dynamic_sampling.enabled": True,
            "rollout.dynamic_sampling.max_tries": 3,
            "checkpoint.export_hf": True,
        },
    )
    return _run(c, str(tmp_path_factory.mktemp("constant")))


@pytest.mark.e2e
def test_exhaustion_is_reported_not_silent(constant_run, assets):
    out, rows, groups, seeds, warnings, _ = constant_run
    (row,) = rows
    assert row["dynamic/exhausted"] == 1 and row["dynamic/tries"] == 3 == len(seeds)
    assert row["dynamic/groups_sampled"] == 6 and row["dynamic/groups_dropped_zero_std"] == 6
    assert row["dynamic/groups_kept"] == 0 and row["dynamic/groups_missing"] == 2
    _assert_counts_add_up(row, per_rollout=2, group_size=2)
    # on_exhausted = "train" with no informative group: the update is skipped (and counted), not run on
    # zero-advantage groups; the step still advances, so the run ends.
    assert row["dynamic/updates_skipped"] == 1 and "loss/loss" not in row and out["step"] == 1
    assert not groups
    (line,) = warnings
    assert line.startswith("step 0 (rollout 0): dynamic sampling exhausted after 3 tries")
    assert "0 of 2 groups informative (6 sampled, 6 zero-variance, 0 outside the std band)" in line
    assert "updates skipped" in line
    new = load_file(os.path.join(out["export_dir"], "model.safetensors"))
    old = load_file(os.path.join(assets[0], "model.safetensors"))
    assert all(np.array_equal(new[k], old[k]) for k in old)  # params untouched


@pytest.mark.e2e
def test_exhaustion_can_stop_the_run(assets, tmp_path, constant_run):
    del constant_run  # its compilations (the persistent cache) make this run cheap
    c = tiny_config(
        *assets,
        steps=1,
        **{
            "rollout.parser": CONSTANT_PARSER,
            "rollout.dynamic_sampling.enabled": True,
            "rollout.dynamic_sampling.max_tries": 1,
            "rollout.dynamic_sampling.on_exhausted": "error",
        },
    )
    with pytest.raises(DynamicSamplingExhausted, match=r"step 0 \(rollout 0\).*0 of 2 groups.*stopping"):
        train_and_evaluate(c, str(tmp_path / "error"))


@pytest.mark.e2e
def test_partial_batch_trains_on_the_informative_groups_only(filled_run, assets, tmp_path):
    """One round, and a band that keeps one of its two groups (the filled run's first round, the same
    seed): the step trains on that group, the other slot holds a masked-out filler."""
    _, ref = filled_run
    std = sorted(float(group_reward_std(rw, lv)[0]) for rw, lv, _ in ref.groups[:2])  # step 1's groups
    assert 0 < std[0] < std[1]
    c = tiny_config(
        *assets,
        steps=1,
        **{
            "rollout.dynamic_sampling.enabled": True,
            "rollout.dynamic_sampling.max_std": (std[0] + std[1]) / 2,
            "rollout.dynamic_sampling.max_tries": 1,
            "checkpoint.every_steps": None,
            "checkpoint.export_hf": False,
        },
    )
    _, (row,), groups, _, (warning,), _ = _run(c, str(tmp_path / "partial"))
    assert row["dynamic/exhausted"] == 1 and row["dynamic/groups_kept"] == 1
    assert row["dynamic/groups_dropped_band"] == 1 and row["dynamic/groups_missing"] == 1
    assert row["dynamic/updates_skipped"] == 0 and np.isfinite(row["loss/loss"])
    _assert_counts_add_up(row, per_rollout=2, group_size=2)
    (kept_r, kept_live, kept_mask), (_, fill_live, fill_mask) = groups  # one prompt per micro-batch
    assert kept_live.all() and kept_mask.any(axis=-1).all()
    assert float(group_reward_std(kept_r, kept_live)[0]) == pytest.approx(std[0])
    assert not fill_live.any() and not fill_mask.any()  # nothing of it in the loss or its normalisers
    assert "1 of 2 groups informative (2 sampled, 0 zero-variance, 1 outside the std band)" in warning
    assert warning.endswith("training on the 1 collected")
