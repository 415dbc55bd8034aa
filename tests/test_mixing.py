"""Mixing: allocation, stratified subsampling, ratios, staged schedules, determinism and resume."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data.mixing import DataMixer, action_type_key, allocate, stratified_subsample


@dataclasses.dataclass(frozen=True)
class Item:
    domain: Domain
    action: Action
    uid: int


def _pool(domain, weights, n, seed):
    types = list(weights)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(types), size=n, p=np.asarray(list(weights.values())) / sum(weights.values()))
    return [
        Item(domain, Action(types[k]), i + (0 if domain == Domain.GUI else 10**6))
        for i, k in enumerate(picks)
    ]


GUI_W = {ActionType.NAVIGATE_BACK: 0.5, ActionType.NAVIGATE_HOME: 0.2, ActionType.WAIT: 0.3}
EMB_W = {ActionType.TURN_LEFT: 0.3, ActionType.STOP: 0.1, ActionType.LOOK_DOWN: 0.6}


@pytest.fixture(scope="module")
def pools():
    return {"gui": _pool(Domain.GUI, GUI_W, 3000, 1), "embodied": _pool(Domain.EMBODIED, EMB_W, 3000, 2)}


@settings(max_examples=60, deadline=None)
@given(counts=st.lists(st.integers(0, 50), min_size=1, max_size=8), frac=st.floats(0, 1))
def test_allocate_largest_remainder(counts, frac):
    total = sum(counts)
    n = int(frac * total)
    alloc = allocate(counts, n)
    assert sum(alloc) == n
    for a, c in zip(alloc, counts):
        assert a <= c and (total == 0 or abs(a - n * c / total) < 1)


def test_stratified_subsample_preserves_distribution(pools):
    items = pools["gui"]
    full = collections.Counter(action_type_key(x) for x in items)
    for n in (7, 100, 1234):
        idx = stratified_subsample(items, n, seed=3)
        assert len(idx) == len(set(idx)) == n and idx == sorted(idx)
        sub = collections.Counter(action_type_key(items[i]) for i in idx)
        for k, c in full.items():
            assert abs(sub[k] - n * c / len(items)) < 1  # exact up to rounding, not just in expectation
    assert stratified_subsample(items, 50, seed=3) == stratified_subsample(items, 50, seed=3)
    assert stratified_subsample(items, 50, seed=3) != stratified_subsample(items, 50, seed=4)
    with pytest.raises(ValueError, match="cannot take"):
        stratified_subsample(items, len(items) + 1, seed=0)


@pytest.mark.parametrize("ratio", [(5, 5), (1, 9), (3, 7), (0, 10)])
def test_mix_ratios_hold(pools, ratio):
    total = 2000
    m = DataMixer(pools, {"gui": ratio[0], "embodied": ratio[1]}, total=total, epochs=2, seed=0)
    assert len(m) == 2 * total
    seq = list(m)
    p = ratio[0] / sum(ratio)
    for epoch in range(2):
        part = seq[epoch * total : (epoch + 1) * total]
        assert sum(x.domain == Domain.GUI for x in part) == round(p * total)  # exact per epoch
        assert len({x.uid for x in part}) == total  # an epoch is a permutation, no repeats
    # Within windows the ratio holds within sampling error (hypergeometric sd ≤ binomial sd).
    window = 128
    for start in range(0, total, window):
        frac = sum(x.domain == Domain.GUI for x in seq[start : start + window]) / window
        assert abs(frac - p) <= 4.5 * math.sqrt(p * (1 - p) / window) + 1e-9
    # The GUI subset keeps the GUI pool's action-type distribution.
    if ratio[0]:
        gui = [x for x in seq[:total] if x.domain == Domain.GUI]
        pool_frac = collections.Counter(x.action.type for x in pools["gui"])
        for t, c in collections.Counter(x.action.type for x in gui).items():
            assert abs(c - len(gui) * pool_frac[t] / len(pools["gui"])) < 1


def test_epochs_reshuffle_and_determinism(pools):
    def make(seed):
        return DataMixer(pools, {"gui": 5, "embodied": 5}, total=200, epochs=3, seed=seed)

    a = [x.uid for x in make(7)]
    assert a == [x.uid for x in make(7)]
    assert a != [x.uid for x in make(8)]
    e0, e1 = a[:200], a[200:400]
    assert e0 != e1 and sorted(e0) == sorted(e1)


def test_resume_continues_exact_sequence(pools):
    ref = [x.uid for x in DataMixer(pools, {"gui": 3, "embodied": 7}, total=300, epochs=2, seed=5)]
    m = DataMixer(pools, {"gui": 3, "embodied": 7}, total=300, epochs=2, seed=5)
    head = [next(m).uid for _ in range(437)]  # crosses the epoch boundary at 300
    state = m.state_dict()
    m2 = DataMixer(pools, {"gui": 3, "embodied": 7}, total=300, epochs=2, seed=5)
    m2.load_state_dict(state)
    assert head + [x.uid for x in m2] == ref
    other = DataMixer(pools, {"gui": 3, "embodied": 7}, total=300, epochs=2, seed=6)
    with pytest.raises(ValueError, match="fingerprint"):
        other.load_state_dict(state)


def test_staged_schedules(pools):
    for order in (["gui", "embodied"], ["embodied", "gui"]):
        m = DataMixer(
            pools, {"gui": 5, "embodied": 5}, total=100, stages=[[order[0]], [order[1]]], epochs=2, seed=0
        )
        seq = list(m)
        first = Domain.GUI if order[0] == "gui" else Domain.EMBODIED
        assert len(seq) == 200
        assert all(x.domain == first for x in seq[:100]) and all(x.domain != first for x in seq[100:])
        assert m.locate(99) == (0, 1, 49) and m.locate(100) == (1, 0, 0)


def test_default_total_and_bad_configs(pools):
    m = DataMixer({"gui": pools["gui"][:100], "embodied": pools["embodied"]}, {"gui": 1, "embodied": 9})
    assert len(m) == 1000  # the GUI pool (100 at 10 %) limits N
    with pytest.raises(ValueError, match="unknown pools"):
        DataMixer(pools, {"web": 1})
    with pytest.raises(ValueError, match="pool 'gui' has 3000 items"):
        DataMixer(pools, {"gui": 9, "embodied": 1}, total=4000)
    with pytest.raises(ValueError, match="stage"):
        DataMixer(pools, {"gui": 0, "embodied": 1}, total=10, stages=[["gui"]])
    with pytest.raises(ValueError, match="epochs"):
        DataMixer(pools, {"gui": 1}, total=10, epochs=0)
    with pytest.raises(IndexError):
        m.locate(len(m))
