"""The online rollout engine (train/online.py, train/online_rewards.py): scripted agents on the exact-reward path
(the expert's answers earn the kernel's maximum and succeed in both domains; garbage, wrong-domain and off-image
answers are wasted turns, counted; dead ends score dead_end_reward and stay in the episode), the tiny stand-in
in lockstep (one sampler call per turn, ended episodes masked, documented shapes, the sampler's log-probs equal
to the scorer's through the RolloutBatch adapter, advantages of every mode from the records), bad config."""

from __future__ import annotations

import itertools
import math

import jax
import numpy as np
import pytest
from toy import TOY_PARSER, one_room_scene

from navimaster_jax import schema
from navimaster_jax.actions import Action, ActionType, Domain, to_model_frame
from navimaster_jax.data import embodied_episodes as emb
from navimaster_jax.data.online_envs import ObjectNavEnv
from navimaster_jax.envs.embodied.camera import CameraConfig
from navimaster_jax.envs.embodied.scene import Category
from navimaster_jax.envs.embodied.simulator import SimConfig
from navimaster_jax.envs.gui import GuiSimulator, sample_task, solve
from navimaster_jax.envs.protocol import ExpertAdvice, GuiEnv
from navimaster_jax.models.policy import Generations, Policy
from navimaster_jax.models.standin import write_standin
from navimaster_jax.online_advantages import OnlineAdvantageConfig, compute_online_advantages
from navimaster_jax.rewards import RewardConfig
from navimaster_jax.train.config import MeshConfig
from navimaster_jax.train.local_rows import LocalPrompts
from navimaster_jax.train.loop import make_update_batch
from navimaster_jax.train.online import (
    OnlineConfig,
    OnlineRolloutEngine,
    PolicyTurns,
    ScriptedTurns,
    TurnOutput,
    rollout_metrics,
    to_rollout_batch,
    turn_seed,
)
from navimaster_jax.train.sharding import make_mesh

SEED = 3
RES, SCALE = (720, 1280), 0.2  # 144x256 screenshots
REWARD = RewardConfig()
MAX = REWARD.max_reward  # 2.1 = λ1 + λ2 + λ3
GS, TS = 3, 12  # every scripted group: one shape, so the reward and advantage kernels compile once


def _task(kind: str, p_start_in_app: float = 1.0):
    world = GuiSimulator(SEED, RES, SCALE).world
    return sample_task(np.random.default_rng(1), world, (kind,), p_start_in_app)


def _answer(action: Action) -> str:
    return f"<think>t</think><answer>{action.to_answer()}</answer>"


def _engine(turns, **kw) -> OnlineRolloutEngine:
    return OnlineRolloutEngine(turns, OnlineConfig(**kw), REWARD)


def _episode(sample) -> int:
    return int(sample.episode_id.split("/")[1])


# ---- scripted agents: the exact-reward path ------------------------------------------------------------
# Every test that runs a group is slow: whichever runs first compiles the reward and advantage kernels (≈2 s),
# the others then take 0.3-3 s each.


@pytest.mark.slow
def test_the_expert_succeeds_with_maximal_step_rewards():
    task = _task("send_message")
    ref, _ = solve(GuiSimulator(SEED, RES, SCALE), task)
    eng = _engine(ScriptedTurns.expert(), group_size=GS, max_turns=TS, success_reward=2.0, step_penalty=0.25)
    ro = eng.run(eng.make_batch(lambda: GuiEnv(RES, SCALE)), task, SEED)
    n = len(ref)
    assert ro.success.all() and not ro.truncated.any() and (ro.lengths == n).all() and ro.turns == n
    assert ro.mask.shape == (GS, TS) and (ro.mask[:, :n]).all() and not ro.mask[:, n:].any()
    np.testing.assert_allclose(ro.kernel_rewards[:, :n], MAX, rtol=1e-6)
    expected = np.where(ro.mask, MAX - 0.25, 0.0)
    expected[:, n - 1] += 2.0  # the success reward on the last turn
    np.testing.assert_allclose(ro.rewards, expected, rtol=1e-6)
    assert [ro.samples[0][t].action for t in range(n)] == [s.action for s in ref]  # the expert's own steps
    assert (ro.state_ids == ro.state_ids[0]).all()  # identical episodes pass through identical states
    assert not ro.advantages.any()  # equal returns: no signal
    m = rollout_metrics([ro])
    assert m["online/success"] == m["online/success/gui"] == 1.0 and m["online/episode_length"] == n
    assert m["online/invalid_fraction"] == 0.0 and m["online/dead_ends"] == 0.0 and m["parse/ok"] == 1.0
    assert m["reward/total/gui"] == pytest.approx(MAX) and m["online/anchor_fraction"] == 1.0
    assert {"time/online/env_s", "time/online/per_turn/sample_s", "time/online/env_share"} <= set(m)
    with pytest.raises(ValueError, match="run with a model"):
        to_rollout_batch([ro], None)


@pytest.mark.slow
def test_answers_in_the_model_frame_are_mapped_back_before_the_reward_and_the_step():
    """A policy that sees a resized image answers in its pixels; the engine maps them back (scale_xy)."""
    scale = (2.0, 4.0)  # integer factors: the rounding to model pixels is exact

    def resized_expert(samples, seed, state=None):
        texts = [_answer(to_model_frame(s.action, scale)) for s in samples]
        return TurnOutput(texts, [scale] * len(samples))

    eng = _engine(resized_expert, group_size=GS, max_turns=TS)
    ro = eng.run(eng.make_batch(lambda: GuiEnv(RES, SCALE)), _task("switch"), SEED)
    assert ro.success.all() and ro.parsed[0][0].action == ro.samples[0][0].action  # original pixels again
    np.testing.assert_allclose(ro.kernel_rewards[ro.mask], MAX, rtol=1e-6)


@pytest.mark.slow
def test_wasted_turns_are_counted_and_scored_by_the_kernel():
    """Episode 0 writes garbage, 1 a moveto (the other domain), 2 a click off the screen: nothing moves."""
    task = _task("switch", p_start_in_app=0.0)

    def respond(sample):
        g = _episode(sample)
        if g == 0:
            return "garbage"
        if g == 1:
            return _answer(Action(ActionType.MOVETO, point=(10.0, 10.0)))
        return _answer(Action(ActionType.CLICK, point=(500.0, 10.0)))  # the screen is 144 px wide

    eng = _engine(ScriptedTurns(respond), group_size=GS, max_turns=TS)
    ro = eng.run(eng.make_batch(lambda: GuiEnv(RES, SCALE)), task, SEED)
    assert ro.mask.all() and ro.truncated.all() and not ro.success.any() and ro.turns == TS
    assert [set(row) for row in ro.invalid] == [{"unparsed"}, {"wrong_domain"}, {"off_image"}]
    assert (ro.state_ids == ro.state_ids[0, 0]).all()  # every turn acts from the start state
    assert ro.samples[0][0].action.type is ActionType.CLICK  # what the expert advises there
    np.testing.assert_array_equal(ro.rewards[0], 0.0)  # unparsable: no format credit
    np.testing.assert_allclose(ro.rewards[1], REWARD.lambdas[0])  # format only: the type is wrong
    np.testing.assert_allclose(ro.rewards[2], REWARD.lambdas[0] + REWARD.lambdas[1])  # off the image: no R_G
    assert (ro.components["in_image"][2] == 0).all() and (ro.components["type"][2] == 1).all()
    m = rollout_metrics([ro])
    assert (
        m["online/invalid/unparsed"]
        == m["online/invalid/wrong_domain"]
        == m["online/invalid/off_image"]
        == TS
    )
    assert (
        m["online/invalid/refused"] == 0
        and m["online/invalid_fraction"] == 1.0
        and m["online/truncated"] == 1
    )
    assert m["parse/no_tags"] == pytest.approx(1 / 3)
    # Different returns: each mode's advantages are those of the records, and not zero.
    for mode in ("episode", "step", "gigpo"):
        cfg = OnlineAdvantageConfig(mode=mode)
        adv = np.asarray(compute_online_advantages(ro.rewards, ro.mask, ro.state_ids, cfg))
        assert np.abs(adv).max() > 0.5 and np.argmax(adv[:, 0]) == 2 and np.argmin(adv[:, 0]) == 0, mode


class _DeadEndGui(GuiEnv):
    """GuiEnv whose expert has no move at turn 1 (then recovers)."""

    def _expert(self) -> ExpertAdvice:
        if self.turns == 1:
            return ExpertAdvice(None, dead_end="scripted dead end")
        return super()._expert()


@pytest.mark.slow
def test_a_dead_end_scores_dead_end_reward_and_stays_in_the_episode():
    task = _task("switch")
    eng = _engine(ScriptedTurns.expert(), group_size=GS, max_turns=TS, dead_end_reward=-0.5, step_weight=2.0)
    ro = eng.run(eng.make_batch(lambda: _DeadEndGui(RES, SCALE)), task, SEED)
    assert ro.dead_end[:, 1].all() and ro.dead_end.sum() == GS and ro.mask[:, 1].all()
    assert ro.samples[0][1].action.type is ActionType.WAIT  # the placeholder target, answered by the stub
    assert (ro.kernel_rewards[:, 1] == 0.0).all() and (ro.rewards[:, 1] == -1.0).all()
    np.testing.assert_allclose(ro.rewards[:, 0], 2 * MAX)
    row = ro.mask.shape[1] + 1  # episode 1, turn 1 among the G·T rows
    assert ro.reward_inputs.valid[row, 0] and not ro.reward_inputs.prompt_valid[row]
    assert ro.success.all()  # the expert's next advice recovers
    m = rollout_metrics([ro])
    assert m["online/dead_ends"] == GS and m["reward/total"] == pytest.approx(MAX)  # dead ends unscored


@pytest.mark.slow
def test_the_expert_finds_the_bed_with_maximal_step_rewards():
    room = one_room_scene()  # the bed at (3, 5); its view points a disc around (3.05, 3.05)
    cam = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)
    views = np.array([(3.05 + 0.1 * i, 3.05 + 0.1 * j) for i in (-1, 0, 1) for j in (-1, 0, 1)])
    ep = emb.ObjectNavEpisode(-1, (3.05, 1.05, 0.0), Category.BED, [4], views, 1.9)
    eng = _engine(ScriptedTurns.expert(), group_size=GS, max_turns=TS)
    envs = eng.make_batch(lambda: ObjectNavEnv(SimConfig(camera=cam), scene_fn=lambda seed: room))
    ro = eng.run(envs, ep, -1)
    assert ro.domain is Domain.EMBODIED and ro.success.all() and (ro.lengths == 3).all()
    assert [ro.samples[0][t].action.type for t in range(3)] == [ActionType.MOVETO] * 2 + [ActionType.STOP]
    assert all(ro.samples[0][t].depth is not None for t in range(3))  # the depth gate reads the observation
    np.testing.assert_allclose(ro.kernel_rewards[:, :3], MAX, rtol=1e-6)
    np.testing.assert_allclose(ro.rewards[:, 2], MAX + 1.0, rtol=1e-6)
    m = rollout_metrics([ro])
    assert m["online/success/embodied"] == 1.0 and m["online/distance_to_goal"] < 0.1
    assert m["reward/depth_ok/embodied"] == 1.0


@pytest.mark.slow
def test_run_many_answers_every_groups_live_episodes_in_one_call_per_turn():
    # A GUI group (send_message: several turns) and an embodied one (3 turns) in the same lockstep: one
    # scripted call per turn over both groups' live episodes, then the GUI group's alone; each group's
    # rollout equals the one `run` gives it by itself.
    room = one_room_scene()
    cam = CameraConfig(width=64, height=48, hfov_deg=90.0, camera_height=1.25, base_pitch_deg=25.0)
    views = np.array([(3.05 + 0.1 * i, 3.05 + 0.1 * j) for i in (-1, 0, 1) for j in (-1, 0, 1)])
    ep = emb.ObjectNavEpisode(-1, (3.05, 1.05, 0.0), Category.BED, [4], views, 1.9)
    task = _task("send_message")
    sizes = []
    expert = ScriptedTurns.expert()

    def counted(samples, seed, state=None):
        sizes.append(len(samples))
        return expert(samples, seed, state)

    eng = _engine(counted, group_size=GS, max_turns=TS)
    gui = lambda: eng.make_batch(lambda: GuiEnv(RES, SCALE))  # noqa: E731
    house = lambda: eng.make_batch(  # noqa: E731
        lambda: ObjectNavEnv(SimConfig(camera=cam), scene_fn=lambda seed: room)
    )
    a, b = eng.run_many([(gui(), task, SEED, "g"), (house(), ep, -1, "e")], sampler_seed=5)
    n = a.turns
    assert n > 3 and b.turns == 3 and sizes == [2 * GS] * 3 + [GS] * (n - 3)
    sizes.clear()
    alone = [eng.run(gui(), task, SEED, source="g"), eng.run(house(), ep, -1, source="e")]
    assert sizes == [GS] * n + [GS] * 3  # one call per turn per group
    for got, want in zip((a, b), alone):
        np.testing.assert_array_equal(got.mask, want.mask)
        np.testing.assert_array_equal(got.rewards, want.rewards)
        assert got.texts == want.texts and got.domain is want.domain
    share = a.timings["sample_s"] + b.timings["sample_s"]  # the shared calls' seconds, shared out
    assert share > 0 and a.timings["sample_s"] > b.timings["sample_s"]
    envs = gui()
    with pytest.raises(ValueError, match="its own EnvBatch"):
        eng.run_many([(envs, task, SEED, "g"), (envs, task, SEED, "g")])


# ---- the tiny stand-in ----------------------------------------------------------------------------------

G, T, NEW = 3, 3, 8


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    policy = Policy.from_pretrained(
        write_standin(tmp_path_factory.mktemp("tiny"), "tiny", 0), buckets=(1024,)
    )
    calls = []
    generate = policy.generate

    def counted(*args, **kwargs):
        calls.append(len(kwargs["prompts"]))
        return generate(*args, **kwargs)

    policy.generate = counted
    turns = PolicyTurns(policy, batch_size=G, max_new_tokens=NEW, max_prompt_length=1024)
    cfg = OnlineConfig(group_size=G, max_turns=T, advantage=OnlineAdvantageConfig(mode="gigpo"))
    eng = OnlineRolloutEngine(turns, cfg, REWARD, parser=TOY_PARSER)  # toy: every answer parses

    def group():
        budgets = itertools.count(1)  # episode g may take g + 1 turns: they end one after another
        envs = eng.make_batch(lambda: GuiEnv(RES, SCALE, max_steps=next(budgets)))
        live = []

        def spy(samples, seed, state=None):  # the live samples of each turn
            live.append(len(samples))
            return turns(samples, seed, state)

        eng.turns = spy
        return eng.run(envs, _task("switch", 0.0), SEED, sampler_seed=11), live

    ro, live = group()
    return policy, eng, ro, live, calls, group


def test_policy_turns_pad_to_the_smallest_row_bucket():
    """The joint turn call pads to the smallest row bucket that holds the live samples (the trainer's: the
    multiples of G), a call over the largest bucket makes a bigger call, and bad buckets are refused."""

    class FakePolicy:
        class encoder:  # an attribute bag standing in for the policy's encoder
            prompt_style = "compact"

        def __init__(self):
            self.rows = []

        def generate(self, *, prompts, **kwargs):
            self.rows.append(len(prompts))
            z = np.zeros((len(prompts), 1, 2), np.int32)
            return Generations([["a"] for _ in prompts], z, z.astype(np.float32), z, None, None, 2)

    policy = FakePolicy()
    turns = PolicyTurns(policy, batch_size=15, max_new_tokens=2, row_buckets=(5, 10, 15))
    turns.encode = lambda sample: (sample, (1.0, 1.0))  # no encoder: the sample stands for its prompt
    for n in (1, 5, 6, 11, 15, 17):
        out = turns(list(range(n)), seed=0)
        assert len(out.texts) == n
    assert policy.rows == [5, 5, 10, 15, 15, 17]
    assert PolicyTurns(policy, batch_size=4, max_new_tokens=2).row_buckets == (4,)  # the old fixed padding
    for bad in ((), (5, 3, 15), (0, 15), (5, 10)):
        with pytest.raises(ValueError, match="row_buckets"):
            PolicyTurns(policy, batch_size=15, max_new_tokens=2, row_buckets=bad)


@pytest.mark.slow
def test_tiny_policy_runs_the_group_in_lockstep(tiny):
    _, _, ro, live, calls, group = tiny
    assert live == [3, 2, 1] and calls[:3] == [G, G, G]  # one padded sampler call per turn, live rows only
    np.testing.assert_array_equal(ro.mask, np.tril(np.ones((G, T), bool)))
    assert ro.tokens.shape == ro.logprobs.shape == ro.response_mask.shape == (G, T, NEW)
    assert ro.rewards.shape == ro.advantages.shape == ro.state_ids.shape == ro.kernel_rewards.shape == (G, T)
    for name in ("tokens", "logprobs", "response_mask", "rewards", "advantages"):
        assert not getattr(ro, name)[~ro.mask].any(), name
    assert (ro.state_ids[~ro.mask] == -1).all() and (ro.state_ids[:, 0] == ro.state_ids[0, 0]).all()
    assert ro.samples[0][1] is None and ro.prompts[0][1] is None and ro.parsed[2][2] is not None
    assert ro.truncated.all() and (ro.response_mask.sum(-1)[ro.mask] > 0).all()
    assert (ro.rewards[ro.mask] >= REWARD.lambdas[0] - 1e-6).all()  # the toy parser: every answer has format
    # A group is a pure function of (params, task, seed, sampler seed).
    again, _ = group()
    np.testing.assert_array_equal(again.tokens, ro.tokens)
    np.testing.assert_array_equal(again.rewards, ro.rewards)
    assert len(calls) == 6 and turn_seed(11, 0) != turn_seed(11, 1)


@pytest.mark.slow
def test_sampler_logprobs_equal_the_scorer_through_the_rollout_batch(tiny):
    policy, _, ro, *_ = tiny
    rb = to_rollout_batch([ro], policy, pad_rows_to=4)  # 6 turns taken → 8 rows, 2 fillers
    gen = rb.generations
    assert gen.tokens.shape == (8, 1, NEW) and rb.advantages.shape == rb.rewards.shape == (8, 1)
    assert not gen.mask[6:].any() and not rb.reward_inputs.valid[6:].any() and not rb.advantages[6:].any()
    rows = list(zip(*np.nonzero(ro.mask)))
    for r, (g, t) in enumerate(rows):
        assert rb.advantages[r, 0] == ro.advantages[g, t] and rb.rewards[r, 0] == ro.rewards[g, t]
        np.testing.assert_array_equal(gen.tokens[r, 0], ro.tokens[g, t])
        assert rb.samples[r] is ro.samples[g][t]
    scored = policy.score(gen)  # (R, 1, NEW) teacher-forced, the prompts re-batched across turns
    m = gen.mask.astype(bool)
    np.testing.assert_allclose(scored[m], gen.logprobs[m], atol=2e-4)
    assert rb.metrics["online/rows"] == 6.0 and rb.metrics["online/filler_rows"] == 2.0
    # The offline update's batch builder takes it as it is (1 response per prompt).
    ub = make_update_batch(rb, np.arange(4), gen.logprobs, None, policy.config)
    assert ub.old_logp.shape == (4, NEW) and ub.advantages.shape == (4,)


@pytest.mark.slow
def test_per_process_rows_give_the_host_paths_group_and_update_batch(tiny):
    """PolicyTurns with a mesh (the trainer's path with several processes: train/local_rows.py, here one
    process on a 1-device mesh, so it owns every row) samples the host path's group exactly, and
    to_rollout_batch with the mesh gives the update the host batch's inputs, also where a row's prompt was
    built by another process (None in this one's records: encoded again)."""
    policy, eng, ro, *_ = tiny
    mesh = make_mesh(MeshConfig(data=1, fsdp=1), jax.devices()[:1])
    turns = PolicyTurns(policy, batch_size=G, max_new_tokens=NEW, max_prompt_length=1024, mesh=mesh)
    local = OnlineRolloutEngine(turns, eng.config, REWARD, parser=TOY_PARSER)
    budgets = itertools.count(1)
    envs = local.make_batch(lambda: GuiEnv(RES, SCALE, max_steps=next(budgets)))
    lr = local.run(envs, _task("switch", 0.0), SEED, sampler_seed=11)
    for name in ("tokens", "logprobs", "response_mask", "rewards", "advantages", "mask"):
        np.testing.assert_array_equal(getattr(lr, name), getattr(ro, name), err_msg=name)
    assert lr.texts == ro.texts
    for g, t in zip(*np.nonzero(lr.mask)):
        np.testing.assert_array_equal(lr.prompts[g][t].input_ids, ro.prompts[g][t].input_ids)
    lr.prompts[1][0] = None  # as if another process had built it
    host = to_rollout_batch([ro], policy, pad_rows_to=4)
    rb = to_rollout_batch([lr], policy, pad_rows_to=4, mesh=mesh, encode=turns.encode)
    assert isinstance(rb.generations.inputs, LocalPrompts)
    for idx in (np.arange(4), np.arange(4, 8)):
        a = make_update_batch(host, idx, host.generations.logprobs, None, policy.config)
        b = make_update_batch(rb, idx, rb.generations.logprobs, None, policy.config)
        for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=str(path))
    with pytest.raises(ValueError, match="PolicyTurns row bucket=3"):
        PolicyTurns(policy, batch_size=3, max_new_tokens=2, mesh=_FourShards())


class _FourShards:
    """A stand-in mesh of four batch shards on one process (PolicyTurns checks its row buckets on it)."""

    devices = np.array([[type("Device", (), {"process_index": 0})() for _ in range(2)] for _ in range(2)])


@pytest.mark.slow
def test_advantages_of_every_mode_come_out_of_the_records(tiny):
    _, eng, ro, *_ = tiny
    np.testing.assert_allclose(
        ro.advantages, compute_online_advantages(ro.rewards, ro.mask, ro.state_ids, eng.config.advantage)
    )
    returns = ro.rewards.sum(-1)
    for mode in ("episode", "step", "gigpo"):
        adv = np.asarray(
            compute_online_advantages(ro.rewards, ro.mask, ro.state_ids, OnlineAdvantageConfig(mode=mode))
        )
        assert not adv[~ro.mask].any() and np.isfinite(adv).all(), mode
        if mode == "episode":  # one value per episode, ordered as the returns
            for g in range(G):
                assert (adv[g, ro.mask[g]] == adv[g, 0]).all()
            assert np.array_equal(np.argsort(adv[:, 0], kind="stable"), np.argsort(returns, kind="stable"))
        if mode == "step":  # turn 2 has one episode: nothing to compare with
            assert adv[2, 2] == 0.0 and math.isclose(adv[:, 0].sum(), 0.0, abs_tol=1e-5)


# ---- bad input ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field,value",
    [
        ("enabled", 1),
        ("group_size", 1),
        ("group_size", 2.0),
        ("max_turns", 0),
        ("success_reward", -1.0),
        ("step_weight", float("nan")),
        ("step_penalty", -0.1),
        ("dead_end_reward", float("inf")),
        ("advantage", "gigpo"),
    ],
)
def test_bad_config_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"OnlineConfig\.{field}"):
        OnlineConfig(**{field: value})


def test_the_config_is_a_schema_block():
    cfg = schema.from_config(OnlineConfig, schema.to_config_dict(OnlineConfig(max_turns=4)))
    assert cfg == OnlineConfig(max_turns=4) and set(schema.field_docs(OnlineConfig)) >= {
        "group_size",
        "advantage",
    }
    with pytest.raises(ValueError, match=r"config\.online\.step_penalty"):
        schema.from_config(OnlineConfig, {"step_penalty": -1.0}, path="config.online")
    with pytest.raises(ValueError, match=r"config\.online\.advantage\.mode"):
        schema.from_config(OnlineConfig, {"advantage": {"mode": "turn"}}, path="config.online")


def test_a_batch_of_the_wrong_shape_or_a_bad_parser_is_refused():
    eng = _engine(ScriptedTurns.expert(), group_size=2, max_turns=5)
    envs = OnlineRolloutEngine(
        ScriptedTurns.expert(), OnlineConfig(group_size=3, max_turns=5), REWARD
    ).make_batch(lambda: GuiEnv(RES, SCALE))
    with pytest.raises(ValueError, match=r"OnlineConfig\.group_size=2"):
        eng.run(envs, _task("switch"), SEED)
    with pytest.raises(ValueError, match="parser 'nope' is not registered"):
        OnlineRolloutEngine(ScriptedTurns.expert(), OnlineConfig(), REWARD, parser="nope")
    short = OnlineRolloutEngine(ScriptedTurns(lambda s: "x"), OnlineConfig(group_size=2, max_turns=5), REWARD)
    short.turns = lambda samples, seed, state=None: ScriptedTurns(lambda s: "x")(samples[:1], seed)
    with pytest.raises(ValueError, match="answered 1 of 2"):
        short.run(short.make_batch(lambda: GuiEnv(RES, SCALE)), _task("switch"), SEED)
