"""Online multi-turn advantages (online_advantages.py): a hand-computed group with revisited states, a slow
pure-Python transcription of the formulas, invariances, agreement with advantages.group_advantages, batching,
no retrace, and bad input."""

from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given, settings

from navimaster_jax import online_advantages as oa
from navimaster_jax.advantages import group_advantages
from navimaster_jax.online_advantages import (
    OnlineAdvantageConfig,
    compute_online_advantages,
    state_ids_from_keys,
)

G, T = 4, 5  # one shape for every hypothesis test: each (mode, ddof, scale) compiles once
SETTINGS = settings(max_examples=30, deadline=None)
MODES = ("episode", "step", "gigpo")
grid = st.lists(st.integers(-20, 20).map(lambda i: i * 0.05), min_size=G * T, max_size=G * T)
masks = st.lists(st.sampled_from([True, True, True, False]), min_size=G * T, max_size=G * T)
ids_st = st.lists(st.integers(0, 3), min_size=G * T, max_size=G * T)  # few ids: anchors are common


def run(r, m, ids=None, credit=None, **kw):
    return np.asarray(compute_online_advantages(r, m, ids, OnlineAdvantageConfig(**kw), credit), np.float64)


def arrays(rewards, mask, ids):
    return (
        np.asarray(rewards, np.float32).reshape(G, T),
        np.asarray(mask, bool).reshape(G, T),
        np.asarray(ids, np.int32).reshape(G, T),
    )


# ---- the slow reference: the formulas, one loop at a time -------------------------------------------------


def _norm(vals, eps, ddof, scale):
    """GRPO's (v − mean)/(std + ε) over one group; 0 for < 2 members or all equal."""
    if len(vals) < 2 or all(v == vals[0] for v in vals):
        return [0.0] * len(vals)
    mean = sum(vals) / len(vals)
    std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - ddof))
    return [(v - mean) if scale == "none" else (v - mean) / (std + eps) for v in vals]


def reference(r, m, ids, mode, eps=1e-6, ddof=1, scale="std", gamma=0.95, omega=1.0, credit=None):
    g_n, t_n = r.shape
    c = m if credit is None else (m | credit)  # the turns the returns sum
    r = [[float(r[i, t]) for t in range(t_n)] for i in range(g_n)]
    out = [[0.0] * t_n for _ in range(g_n)]
    valid_eps = [i for i in range(g_n) if any(m[i])]
    returns = [sum(r[i][t] for t in range(t_n) if c[i, t]) for i in valid_eps]
    a_e = dict(zip(valid_eps, _norm(returns, eps, ddof, scale)))
    if mode in ("episode", "gigpo"):
        for i in valid_eps:
            for t in range(t_n):
                if m[i, t]:
                    out[i][t] = a_e[i]
    if mode == "step":
        for t in range(t_n):
            rows = [i for i in range(g_n) if c[i, t]]  # the credited episodes compete, the taken ones learn
            for i, a in zip(rows, _norm([r[i][t] for i in rows], eps, ddof, scale)):
                out[i][t] = a if m[i, t] else 0.0
    if mode == "gigpo":

        def g_ret(i, t):  # the discounted return from step (i, t)
            return sum(gamma ** (k - t) * r[i][k] for k in range(t, t_n) if c[i, k])

        ret = [[g_ret(i, t) for t in range(t_n)] for i in range(g_n)]
        anchors: dict[int, list[tuple[int, int]]] = {}
        for i in range(g_n):
            for t in range(t_n):
                if m[i, t]:
                    anchors.setdefault(int(ids[i, t]), []).append((i, t))
        for steps in anchors.values():
            for (i, t), a in zip(steps, _norm([ret[i][t] for i, t in steps], eps, ddof, scale)):
                out[i][t] += omega * a
    return np.array(out)


# ---- a hand-computed group ---------------------------------------------------------------------------------

# Episode 0 visits state A twice (turns 0 and 2); every episode starts in A; episodes 0 and 2 both reach B.
# Episode 1 ends after 2 turns: its padded turn has reward 5 and id B, both of which must be ignored.
R = np.array([[1, 0, 1], [0, 1, 5], [0, 0, 0]], np.float32)
M = np.array([[1, 1, 1], [1, 1, 0], [1, 1, 1]], bool)
A_, B_, C_, D_ = 0, 1, 2, 3
IDS = np.array([[A_, B_, A_], [A_, C_, B_], [A_, B_, D_]], np.int32)
R3, R2 = math.sqrt(3), math.sqrt(2)


def test_episode_mode_by_hand():
    # returns 2, 1, 0: mean 1, std (n − 1) 1
    want = np.array([[1, 1, 1], [0, 0, 0], [-1, -1, -1]]) * M
    np.testing.assert_allclose(run(R, M, mode="episode", eps=0.0), want, atol=1e-6)


def test_step_mode_by_hand():
    # turns 0 and 1: one 1 among three (mean 1/3, std 1/√3); turn 2: rewards 1, 0 of episodes 0 and 2 only
    want = [[2 / R3, -1 / R3, 1 / R2], [-1 / R3, 2 / R3, 0], [-1 / R3, -1 / R3, -1 / R2]]
    np.testing.assert_allclose(run(R, M, mode="step", eps=0.0), want, atol=1e-6)


def test_gigpo_by_hand():
    # γ = 0.5 discounted returns: episode 0 [1.25, 0.5, 1], episode 1 [0.5, 1, –], episode 2 [0, 0, 0].
    # Anchor A: (0,0) 1.25, (0,2) 1, (1,0) 0.5, (2,0) 0 → mean 0.6875; anchor B: (0,1) 0.5, (2,1) 0 → ±1/√2;
    # C (1,1) and D (2,2) are singletons → 0.
    devs = [0.5625, 0.3125, -0.1875, -0.6875]
    s = math.sqrt(sum(d * d for d in devs) / 3)
    a_s = [[devs[0] / s, 1 / R2, devs[1] / s], [devs[2] / s, 0, 0], [devs[3] / s, -1 / R2, 0]]
    a_e = [[1, 1, 1], [0, 0, 0], [-1, -1, -1]]
    for omega in (1.0, 0.5):
        want = (np.array(a_e) + omega * np.array(a_s)) * M
        got = run(R, M, IDS, mode="gigpo", eps=0.0, gamma=0.5, omega=omega)
        np.testing.assert_allclose(got, want, atol=1e-6)
    want = reference(R, M, IDS, "gigpo", 0.0, gamma=0.5)
    np.testing.assert_allclose(run(R, M, IDS, mode="gigpo", eps=0.0, gamma=0.5), want, atol=1e-6)


def test_discounted_returns_by_hand():
    got = np.asarray(oa.discounted_returns(R, M, 0.5))
    np.testing.assert_allclose(got, [[1.25, 0.5, 1], [0.5, 1, 0], [0, 0, 0]], atol=1e-7)
    np.testing.assert_allclose(np.asarray(oa.discounted_returns(R, M, 0.0)), R * M)  # γ = 0: the step reward


# ---- the reference on random groups ------------------------------------------------------------------------


@pytest.mark.slow
@SETTINGS
@given(
    rewards=grid,
    mask=masks,
    ids=ids_st,
    mode=st.sampled_from(MODES),
    ddof=st.sampled_from([0, 1]),
    scale=st.sampled_from(["std", "none"]),
    gamma=st.sampled_from([0.0, 0.5, 0.95, 1.0]),
    omega=st.sampled_from([0.0, 0.5, 1.0]),
    credit=st.one_of(st.none(), masks),
)
def test_matches_the_reference(rewards, mask, ids, mode, ddof, scale, gamma, omega, credit):
    r, m, s = arrays(rewards, mask, ids)
    c = None if credit is None else np.asarray(credit, bool).reshape(G, T)
    got = run(r, m, s, c, mode=mode, std_ddof=ddof, scale=scale, gamma=gamma, omega=omega)
    want = reference(r, m, s, mode, 1e-6, ddof, scale, gamma, omega, c)
    np.testing.assert_allclose(got, want, atol=2e-4, rtol=1e-4)
    assert (got[~m] == 0).all()  # masked turns get exactly 0


@SETTINGS
@given(rewards=grid, mask=masks, c=st.sampled_from([-1.0, 0.5, 3.0]))
def test_step_mode_ignores_a_constant_shift(rewards, mask, c):
    r, m, _ = arrays(rewards, mask, [0] * (G * T))
    np.testing.assert_allclose(run(r + c, m, mode="step"), run(r, m, mode="step"), atol=2e-4)


@SETTINGS
@given(rewards=grid, c=st.sampled_from([-1.0, 0.5, 3.0]))
def test_episode_mode_ignores_a_constant_shift_of_equal_length_episodes(rewards, c):
    r, _, _ = arrays(rewards, [True] * (G * T), [0] * (G * T))
    m = np.ones((G, T), bool)  # equal lengths: every return moves by c·T
    np.testing.assert_allclose(run(r + c, m, mode="episode"), run(r, m, mode="episode"), atol=2e-4)


@SETTINGS
@given(rewards=grid, mask=masks, ids=ids_st, mode=st.sampled_from(MODES), k=st.sampled_from([0.5, 2.0, 4.0]))
def test_std_scaled_advantages_ignore_a_reward_scale(rewards, mask, ids, mode, k):
    r, m, s = arrays(rewards, mask, ids)
    np.testing.assert_allclose(run(k * r, m, s, mode=mode), run(r, m, s, mode=mode), atol=1e-3)


@SETTINGS
@given(rewards=st.lists(st.integers(-20, 20).map(lambda i: i * 0.05), min_size=T, max_size=T),
       length=st.integers(1, T), mode=st.sampled_from(MODES))  # fmt: skip
def test_identical_episodes_give_zero(rewards, length, mode):
    r = np.tile(np.asarray(rewards, np.float32), (G, 1))
    m = np.tile(np.arange(T) < length, (G, 1))
    ids = np.tile(np.arange(T, dtype=np.int32), (G, 1))  # the same state path, no state twice in one episode
    assert (run(r, m, ids, mode=mode) == 0).all()


def test_a_revisit_within_identical_episodes_is_not_zero_for_gigpo():
    """Identical episodes that pass one state twice with different returns: A^E = 0, A^S ≠ 0 (by the formula)."""
    r = np.tile(np.array([1, 0, 0], np.float32), (2, 1))
    m = np.ones((2, 3), bool)
    ids = np.tile(np.array([0, 1, 0], np.int32), (2, 1))
    assert (run(r, m, ids, mode="episode") == 0).all()
    adv = run(r, m, ids, mode="gigpo", gamma=1.0)
    assert adv[0, 0] > 0 > adv[0, 2] and adv[0, 1] == 0 and (adv[0] == adv[1]).all()


@pytest.mark.slow
@SETTINGS
@given(rewards=grid, mask=masks, ddof=st.sampled_from([0, 1]), scale=st.sampled_from(["std", "none"]))
def test_agrees_with_group_advantages(rewards, mask, ddof, scale):
    """The normalisation is advantages.py's: episode = group_advantages over returns, step = over each turn."""
    r, m, _ = arrays(rewards, mask, [0] * (G * T))
    ret, has = np.where(m, r, 0).sum(1), m.any(1)
    a_e = np.asarray(group_advantages(ret[None], has[None], 1e-6, ddof, scale))[0]
    np.testing.assert_allclose(
        run(r, m, mode="episode", std_ddof=ddof, scale=scale), a_e[:, None] * m, atol=1e-5
    )
    a_s = np.asarray(group_advantages(r.T, m.T, 1e-6, ddof, scale)).T
    np.testing.assert_allclose(run(r, m, mode="step", std_ddof=ddof, scale=scale), a_s, atol=1e-5)


@SETTINGS
@given(rewards=grid, mask=masks, ids=ids_st)
def test_gigpo_special_cases(rewards, mask, ids):
    r, m, s = arrays(rewards, mask, ids)
    episode = run(r, m, mode="episode")
    np.testing.assert_allclose(run(r, m, s, mode="gigpo", omega=0.0), episode, atol=1e-6)  # ω = 0
    distinct = np.arange(G * T, dtype=np.int32).reshape(G, T)  # no anchor group has two members
    np.testing.assert_allclose(run(r, m, distinct, mode="gigpo"), episode, atol=1e-6)
    turn = np.tile(np.arange(T, dtype=np.int32), (G, 1))  # anchor = turn index and γ = 0: the step mode
    np.testing.assert_allclose(
        run(r, m, turn, mode="gigpo", gamma=0.0), episode + run(r, m, mode="step"), atol=1e-5
    )


def test_batched_groups_equal_one_at_a_time():
    rng = np.random.default_rng(0)
    r = rng.integers(0, 4, (3, G, T)).astype(np.float32)
    m = rng.random((3, G, T)) < 0.8
    s = rng.integers(0, 3, (3, G, T)).astype(np.int32)
    for mode in ("step", "gigpo"):  # gigpo holds the episode kernel; one vmap serves every mode
        batched = run(r, m, s, mode=mode)
        single = np.stack([run(r[b], m[b], s[b], mode=mode) for b in range(3)])
        np.testing.assert_allclose(batched, single, atol=1e-6)


def test_no_retrace_for_new_values():
    r, m = np.zeros((G, T), np.float32), np.ones((G, T), bool)
    s = np.zeros((G, T), np.int32)
    run(r, m, s, mode="gigpo")
    before = oa.TRACE_COUNTS["compute_online_advantages"]
    run(r + 1, ~m, s + 1, mode="gigpo", eps=1e-3, gamma=0.5, omega=2.0)  # eps, γ and ω are traced
    assert oa.TRACE_COUNTS["compute_online_advantages"] == before


# ---- state ids and bad input -------------------------------------------------------------------------------


def test_state_ids_from_keys():
    keys = [[("a", 1), "b", ("a", 1)], ["b"], []]
    ids = state_ids_from_keys(keys, 4)
    np.testing.assert_array_equal(ids, [[0, 1, 0, -1], [1, -1, -1, -1], [-1, -1, -1, -1]])
    assert ids.dtype == np.int32 and state_ids_from_keys(keys).shape == (3, 3)
    with pytest.raises(ValueError, match=r"keys\[0\] has 3 turns > num_turns=2"):
        state_ids_from_keys(keys, 2)
    with pytest.raises(TypeError, match=r"keys\[1\]\[0\]"):
        state_ids_from_keys([["a"], [["unhashable"]]])


def test_bad_input_names_the_field():
    r, m, s = R, M, IDS
    with pytest.raises(
        ValueError, match=r"OnlineAdvantageConfig.mode='grpo' is unknown.*episode.*gigpo.*step"
    ):
        OnlineAdvantageConfig(mode="grpo")
    bad_fields = (("gamma", 1.5), ("omega", -1.0), ("eps", float("nan")), ("std_ddof", 2), ("scale", "max"))
    for field, value in bad_fields:
        with pytest.raises(ValueError, match=f"OnlineAdvantageConfig.{field}"):
            OnlineAdvantageConfig(**{field: value})
    cfg = OnlineAdvantageConfig(mode="gigpo")
    with pytest.raises(ValueError, match="state_ids are required"):
        compute_online_advantages(r, m, None, cfg)
    with pytest.raises(ValueError, match="mask must be bool"):
        compute_online_advantages(r, m[:, :2], s, cfg)
    with pytest.raises(ValueError, match="mask must be bool"):
        compute_online_advantages(r, m.astype(np.float32), s, cfg)
    with pytest.raises(ValueError, match="state_ids must be integers"):
        compute_online_advantages(r, m, s.astype(np.float32), cfg)
    with pytest.raises(ValueError, match="rewards must be"):
        compute_online_advantages(r[0], m[0], s[0], cfg)
    with pytest.raises(ValueError, match=r"state_ids\[2, 1\] = -1 < 0"):
        compute_online_advantages(r, m, np.array([[0, 0, 0], [0, 0, -1], [0, -1, 0]], np.int32), cfg)
    bad = r.copy()
    bad[1, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite reward nan at rewards\[1, 1\]"):
        compute_online_advantages(bad, m, s, cfg)
    bad[1, 1], bad[1, 2] = r[1, 1], np.inf  # a masked turn may hold anything
    for mode in MODES:
        got = run(bad, m, s, mode=mode, eps=0.0, gamma=0.5)
        np.testing.assert_allclose(got, run(r, m, s, mode=mode, eps=0.0, gamma=0.5), atol=1e-6)
    with pytest.raises(ValueError, match="config must be an OnlineAdvantageConfig"):
        compute_online_advantages(r, m, s, {"mode": "gigpo"})


# ---- the absorbing-goal credit: putting the goal off never pays -------------------------------------------


def _online(mode="episode", credit="absorbing", **kw):
    from navimaster_jax.train.online_rewards import OnlineConfig

    return OnlineConfig(advantage=OnlineAdvantageConfig(mode=mode), success_credit=credit, **kw)


def _advantages(kernel, lengths, success, ids, config, max_reward=2.1):
    from navimaster_jax.train.online_rewards import step_rewards, turn_advantages

    mask = np.arange(kernel.shape[1])[None, :] < np.asarray(lengths)[:, None]
    dead = np.zeros(mask.shape, bool)
    rewards = step_rewards(kernel, mask, dead, np.asarray(success, bool), config)
    return turn_advantages(rewards, mask, ids, np.asarray(success, bool), config, max_reward)


def test_lingering_pays_without_the_credit_and_not_with_it():
    # Episode 0 succeeds at once (one perfect turn, the stop: 2.1 + success 1); episode 1 never stops and
    # earns 1.5 a turn for 5 turns. Summed step rewards: 3.1 < 7.5, so without the credit the lingering
    # episode gets the positive advantage. With it, episode 0's 4 untaken turns count 2.1 each: 11.5 > 7.5.
    kernel = np.array([[2.1, 0, 0, 0, 0], [1.5] * 5], np.float32)
    ids = np.array([[0, 9, 9, 9, 9], [0, 1, 2, 3, 4]], np.int32)
    for mode in ("episode", "gigpo"):
        plain = _advantages(kernel, [1, 5], [True, False], ids, _online(mode, "none"))
        assert plain[1, 0] > 0 > plain[0, 0], mode
        credited = _advantages(kernel, [1, 5], [True, False], ids, _online(mode))
        assert credited[0, 0] > 0 > credited[1, 0], mode
        assert (credited[0, 1:] == 0).all()  # the credited turns get no advantage themselves
    # The step mode: without the credit the lingering episode is alone at turns 1-4 (advantage 0); with it,
    # it is compared there with the episode at the goal (2.1 > 1.5): negative.
    plain = _advantages(kernel, [1, 5], [True, False], ids, _online("step", "none"))
    credited = _advantages(kernel, [1, 5], [True, False], ids, _online("step"))
    assert (plain[1, 1:] == 0).all() and (credited[1, 1:] < 0).all() and (credited[0, 1:] == 0).all()
    np.testing.assert_array_equal(plain[:, 0], credited[:, 0])
    # The credit is the best a turn can earn: step_weight · max(max_reward, dead_end_reward) − step_penalty.
    from navimaster_jax.train.online_rewards import turn_advantages

    got = turn_advantages(np.array([[1.0, 0.0], [0.5, 0.5]], np.float32), np.array([[1, 0], [1, 1]], bool),
                          np.zeros((2, 2), np.int32), np.array([True, False]), _online(step_weight=2.0,
                          step_penalty=0.5, dead_end_reward=3.0), 2.1)  # fmt: skip
    # Returns 1 + (2·3 − 0.5) = 6.5 and 1.0: one group of two, so ±1/√2 (Bessel) each.
    np.testing.assert_allclose(
        got, [[1 / math.sqrt(2), 0], [-1 / math.sqrt(2), -1 / math.sqrt(2)]], rtol=1e-5
    )
    with pytest.raises(ValueError, match=r"OnlineConfig\.success_credit must be one of"):
        _online(credit="bonus")
    with pytest.raises(ValueError, match="credit must be None or bool"):
        compute_online_advantages(R, M, IDS, OnlineAdvantageConfig(), M.astype(np.int32))


@settings(max_examples=60, deadline=None)
@given(
    t_n=st.integers(2, 6),
    data=st.data(),
    mode=st.sampled_from(MODES),
    penalty=st.sampled_from([0.0, 0.3]),
    gamma=st.sampled_from([0.5, 0.95, 1.0]),
)
def test_succeeding_now_is_never_worth_less_than_going_on(t_n, data, mode, penalty, gamma):
    # Episodes 0 and 1 share turns 0 … L−2 (the same states and scores). At turn L−1 episode 0 stops on the
    # expert's advice (the best score) and succeeds; episode 1 does anything else there and goes on for any
    # number of turns with any scores, succeeding or not. A third episode is arbitrary. Episode 0's advantage
    # is at least episode 1's at every shared turn, in every mode.
    best = 2.1
    length = data.draw(st.integers(1, t_n), label="L")
    scores = st.floats(0, best, allow_nan=False)
    prefix = data.draw(st.lists(scores, min_size=length - 1, max_size=length - 1))
    other_len = data.draw(st.integers(length, t_n), label="episode 1's length")
    tail = data.draw(st.lists(scores, min_size=other_len - length + 1, max_size=other_len - length + 1))
    third_len = data.draw(st.integers(1, t_n))
    third = data.draw(st.lists(scores, min_size=third_len, max_size=third_len))
    pad = lambda xs: xs + [0.0] * (t_n - len(xs))  # noqa: E731
    kernel = np.array([pad([*prefix, best]), pad(prefix + tail), pad(third)], np.float32)
    success = [True, data.draw(st.booleans()) and other_len > length, data.draw(st.booleans())]
    ids = np.array([pad(list(range(length)))] * 2 + [[100 + t for t in range(t_n)]], np.int32)
    ids[0, length:] = 50  # untaken turns: never read as states
    ids[1, length:] = [60 + t for t in range(t_n - length)]
    config = _online(mode, step_penalty=penalty)
    config = config.__class__(
        **{**config.__dict__, "advantage": OnlineAdvantageConfig(mode=mode, gamma=gamma)}
    )
    adv = _advantages(kernel, [length, other_len, third_len], success, ids, config, best)
    assert (adv[0, :length] >= adv[1, :length] - 1e-5).all(), (adv, kernel, success)
