"""Held-out metrics against hand-computed values, the stand-in workflow's config, and the workflow end to end
(stages, rerun that redoes nothing, the `make run` CLI)."""

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navimaster_jax.actions import Action, ActionType, Domain, ParseStatus
from navimaster_jax.data.samples import Sample
from navimaster_jax.data.trajectory import Step, Trajectory
from navimaster_jax.eval import heldout_reward as heldout
from navimaster_jax.eval.agents import Response
from navimaster_jax.rewards import RewardConfig
from navimaster_jax.workflows import standin as workflow
from navimaster_jax.workflows.config import StandinConfig
from navimaster_jax.workflows.kinds import STANDIN, workflow_for

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from configs import standin as standin_config  # noqa: E402


def _sample(action, domain, hw, depth=None, key="k"):
    return Sample(
        instruction="do it",
        history=[],
        image=np.zeros((*hw, 3), np.uint8),
        action=action,
        domain=domain,
        task="gui" if domain == Domain.GUI else "navigation",
        source="t",
        episode_id=key,
        step_index=0,
        depth=depth,
    )


def _answer(d: str) -> str:
    return f"<think>ok</think><answer>[{d}]</answer>"


def _fixed_case():
    depth = np.ones((50, 80), np.float32)
    depth[10, 10] = 3.0  # the predicted point sits 2 m off the target's depth: gated (θh = 1)
    samples = [
        _sample(Action(ActionType.CLICK, point=(100, 200)), Domain.GUI, (400, 200), key="a"),
        _sample(Action(ActionType.NAVIGATE_BACK), Domain.GUI, (400, 200), key="b"),
        _sample(Action(ActionType.STOP), Domain.EMBODIED, (50, 80), depth=depth, key="c"),
        _sample(Action(ActionType.MOVETO, point=(40, 25)), Domain.EMBODIED, (50, 80), depth=depth, key="d"),
        _sample(Action(ActionType.CLICK, point=(100, 200)), Domain.GUI, (400, 200), key="e"),
    ]
    responses = [
        Response(_answer('{"action": "click", "point": [55, 100]}'), (0.5, 0.5)),  # → (110, 200)
        Response("no tags at all"),
        Response(_answer('{"action": "stop"}')),
        Response(_answer('{"action": "moveto", "point": [10, 10]}')),
        Response(_answer('{"action": "long_press", "point": [50, 100]}'), (0.5, 0.5)),
    ]
    return samples, responses


def test_metrics_hand_computed():
    samples, responses = _fixed_case()
    reward = RewardConfig(theta_d=70.0)
    records = heldout.score(samples, responses, reward)
    r_click = 0.1 + 1 + (1 - 10 / 70)
    expected = [r_click, 0.0, 2.1, 1.1, 0.1]
    np.testing.assert_allclose([r.reward for r in records], expected, rtol=1e-6)
    assert records[1].status == ParseStatus.NO_TAGS
    assert records[0].distance == pytest.approx(10.0) and records[3].distance == pytest.approx(
        math.hypot(30, 15)
    )
    assert [r.located for r in records] == [True, False, False, True, True]
    m = heldout.summarize(records)
    assert m["n"] == 5 and m["n/gui"] == 3 and m["n/embodied"] == 2
    assert m["mean_reward"] == pytest.approx(sum(expected) / 5)
    assert m["mean_reward/gui"] == pytest.approx((r_click + 0.1) / 3)
    assert m["mean_reward/embodied"] == pytest.approx(1.6)
    assert m["format_rate"] == pytest.approx(0.8) and m["parse_failure_rate"] == pytest.approx(0.2)
    assert m["type_accuracy"] == pytest.approx(0.6)
    assert m["step_success_rate"] == pytest.approx(0.4)  # the close click and the stop
    assert m["grounding_success_rate"] == pytest.approx(1 / 3)  # located: a (hit), d (gated), e (wrong type)
    assert m["grounding_success_rate/embodied"] == 0.0
    assert m["mean_distance"] == pytest.approx((10 + math.hypot(30, 15)) / 2)
    assert m["parse/no_tags"] == 1
    with pytest.raises(ValueError, match="5 samples but 4 responses"):
        heldout.score(samples, responses[:4], reward)


def test_score_maps_answers_back_to_the_original_frame():
    # A start/end scroll answered in a frame scaled by (0.5, 0.25): the start maps exactly onto the ground
    # truth, the end 12 px off; the worse endpoint decides the distance. A point that overflows when mapped
    # back is a parse failure scored 0, not a crash.
    gt = Action(ActionType.SCROLL, point=(100, 360), end_point=(100, 120))
    samples = [
        _sample(gt, Domain.GUI, (400, 200), key="s"),
        _sample(Action(ActionType.CLICK, point=(10, 10)), Domain.GUI, (400, 200), key="x"),
    ]
    responses = [
        Response(
            _answer('{"action": "scroll", "start_point": [50, 90], "end_point": [50, 33]}'), (0.5, 0.25)
        ),
        Response(_answer('{"action": "click", "point": [1e308, 5]}'), (0.1, 0.1)),
    ]
    scroll, overflow = heldout.score(samples, responses, RewardConfig(theta_d=70.0))
    assert scroll.status == ParseStatus.OK and scroll.located and scroll.type == 1.0
    assert scroll.distance == pytest.approx(12.0)
    assert scroll.reward == pytest.approx(0.1 + 1 + (1 - 12 / 70))
    assert overflow.status == ParseStatus.BAD_COORDINATE and overflow.reward == 0.0


class _ScriptedAgent:
    """Answers each sample with a fixed Response and records every `act` call's record ids."""

    name = "scripted"

    def __init__(self, by_key):
        self.by_key, self.calls = by_key, []

    def act(self, queries):
        self.calls.append([q.record_id for q in queries])
        return [self.by_key[q.sample.key] for q in queries]


def test_evaluate_asks_the_agent_once_and_keeps_order():
    samples, responses = _fixed_case()
    reward = RewardConfig(theta_d=70.0)
    agent = _ScriptedAgent({s.key: r for s, r in zip(samples, responses)})
    m, records = heldout.evaluate_heldout(samples, agent, reward)
    # One call with every query (a PolicyAgent batches by image shape itself), in sample order.
    assert agent.calls == [[f"{i}/0" for i in range(5)]]
    assert [r.key for r in records] == [s.key for s in samples]
    assert m == heldout.summarize(heldout.score(samples, responses, reward))
    # k answers per sample: k consecutive records each, every one scored (here identical, so the same means).
    m2, records2 = heldout.evaluate_heldout(samples, agent, reward, repeats=2)
    assert agent.calls[-1] == [f"{i}/{r}" for i in range(5) for r in range(2)]
    assert [r.key for r in records2] == [s.key for s in samples for _ in range(2)]
    assert m2["n"] == 10 and m2["mean_reward"] == pytest.approx(m["mean_reward"])

    class Silent(_ScriptedAgent):
        def act(self, queries):
            return []

    with pytest.raises(ValueError, match="returned 0 responses for 5 queries"):
        heldout.evaluate_heldout(samples, Silent({}), reward)
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        heldout.evaluate_heldout(samples, agent, reward, repeats=0)


def _rec(key, reward, grounding, located=True):
    return heldout.ScoredSample(
        key, Domain.GUI, "", ParseStatus.OK, reward, 1.0, 1.0, grounding, None, located
    )


def test_headroom_hand_computed():
    # Three located GUI samples and one unlocated, k = 2 sampled answers each.
    keys = [("gui_grounding", "a", 0), ("gui_grounding", "b", 0), ("embodied_affordance", "c", 0)]
    greedy = [_rec(keys[0], 2.0, 0.9), _rec(keys[1], 1.1, 0.0), _rec(keys[2], 1.1, 0.0)]
    greedy.append(_rec(("gui_sim", "d", 0), 1.1, 0.0, located=False))  # not located: left out
    sampled = [
        _rec(keys[0], 2.0, 0.5), _rec(keys[0], 1.1, 0.0),  # one hit of two
        _rec(keys[1], 1.1, 0.0), _rec(keys[1], 1.1, 0.0),  # no hit, equal rewards
        _rec(keys[2], 1.5, 0.4), _rec(keys[2], 1.6, 0.5),  # two hits: a greedy failure GRPO can fix
        _rec(("gui_sim", "d", 0), 1.1, 0.0), _rec(("gui_sim", "d", 0), 1.1, 0.0),
    ]  # fmt: skip
    h = heldout.headroom(greedy, sampled, 2)
    assert set(h) == {"gui_grounding", "embodied_affordance", "all"}
    assert h["gui_grounding"] == {
        "n": 2.0, "greedy": 0.5, "sampled": 0.25, "pass@2": 0.5,
        "greedy_fail_with_sampled_hit": 0.0, "equal_reward_groups": 0.5,
    }  # fmt: skip
    a = h["all"]
    assert (a["n"], a["greedy"], a["sampled"], a["pass@2"]) == (3.0, 1 / 3, 1.5 / 3, 2 / 3)
    assert a["greedy_fail_with_sampled_hit"] == 0.5 and a["equal_reward_groups"] == 1 / 3
    with pytest.raises(ValueError, match="expected k=2"):
        heldout.headroom(greedy, sampled[:-1], 2)
    with pytest.raises(ValueError, match="not sample"):
        heldout.headroom(greedy, sampled[2:4] + sampled[:2] + sampled[4:], 2)


def test_table_has_the_shared_rows_and_columns():
    before = {
        "mean_reward": 0.5,
        "n": 3,
        "parse/no_tags": 1,
        "sampled/mean_reward": 0.25,
        "sampled/other": 1.0,
    }
    after = {"mean_reward": 0.75, "n": 3, "sampled/mean_reward": 0.5, "sampled/other": 2.0}
    head, _, *rows = heldout.table(before, after, extra={"init": {"mean_reward": 0.125}}).splitlines()
    assert head.split() == ["metric", "init", "before", "after"]
    assert [r.split() for r in rows] == [
        ["mean_reward", "0.1250", "0.5000", "0.7500"],
        ["sampled/mean_reward", "-", "0.2500", "0.5000"],
    ]


def test_thoughts_and_navigation_task_label():
    step = Step(image=np.zeros((8, 8, 3), np.uint8), action=Action(ActionType.STOP))
    traj = Trajectory(
        "find the chair",
        Domain.EMBODIED,
        [step],
        "embodied_sim",
        "x",
        {"task": "objectnav", "target_category": "chair"},
    )
    (out,) = workflow.PipelineThoughts(0).annotate([traj])
    assert out.meta["task"] == "navigation" and out.meta["episode_task"] == "objectnav"
    assert out.steps[0].thought and "chair" in out.steps[0].thought
    (short,) = workflow.PipelineThoughts(0, max_words=2).annotate([traj])
    assert short.steps[0].thought.split() == out.steps[0].thought.split()[:2]
    (empty,) = workflow.PipelineThoughts(0, max_words=0).annotate([traj])
    assert empty.steps[0].thought == ""  # an empty <think></think>
    with pytest.raises(ValueError, match="thought_words must be None or >= 0"):
        workflow.PipelineThoughts(0, max_words=-1)


def test_config_args_and_validation():
    c = standin_config.get_config("")
    cfg = workflow.load_config(c)
    assert isinstance(cfg, StandinConfig) and workflow_for(c) is STANDIN  # a `pipeline` block: the workflow's
    assert cfg.sft.enabled and cfg.reward.theta_d == standin_config.THETA_D
    assert cfg.pipeline.eval.num_samples is None and cfg.prep_seed == cfg.seed == 0  # None: all, config.seed
    assert workflow.load_config(cfg) is cfg
    assert standin_config.get_config("quick").total_steps < c.total_steps
    sparse = workflow.load_config(standin_config.get_config("quick,reward=sparse,seed=3"))
    assert (sparse.reward.variant, sparse.reward.sparse_radius, sparse.seed) == ("sparse", 7.0, 3)
    assert sparse.prep_seed == 3
    c.pipeline.prep_seed = 5
    assert workflow.load_config(c).prep_seed == 5
    with pytest.raises(ValueError, match="unknown config argument 'fast'"):
        standin_config.get_config("fast")
    bad = standin_config.get_config("tiny")
    bad.pipeline.eval.num_samples = 0  # the old "all" sentinel is now an error
    with pytest.raises(ValueError, match=r"config\.pipeline\.eval\.num_samples must be None \(all\) or ≥ 1"):
        workflow.load_config(bad)
    typo = standin_config.get_config("tiny")
    with typo.unlocked():
        typo.pipeline.train_sources["gui_simm"] = 1
    with pytest.raises(
        ValueError,
        match=r"config\.pipeline\.train_sources\.gui_simm: unknown field; did you mean "
        r"'gui_sim'",
    ):
        workflow.load_config(typo)


def test_heldout_subset_is_fixed_by_seed_and_ordered():
    samples = [_sample(Action(ActionType.STOP), Domain.EMBODIED, (4, 4), key=str(i)) for i in range(10)]

    def keys(n, seed):
        return [s.episode_id for s in workflow.heldout_subset(samples, n, seed)]

    picked = keys(4, 0)
    assert len(picked) == 4 and picked == keys(4, 0) and picked == sorted(picked, key=int)
    assert picked != keys(4, 1)
    assert keys(None, 0) == keys(99, 0) == [s.episode_id for s in samples]  # None: all


def _tiny_config():
    c = standin_config.get_config("tiny")
    # Affordance-only (the shortest prompt) at a small frame: one compiled shape per stage.
    c.pipeline.embodied["camera"].update(width=112, height=84)
    c.pipeline.train_sources = {"embodied_affordance": 3}
    c.pipeline.heldout_sources = {"embodied_affordance": 2}
    c.pipeline.eval.num_samples = 2
    c.pipeline.eval.batch_size = 2
    c.pipeline.eval.max_new_tokens = 8
    c.data.mix_ratio = "0:1"
    c.rollout.group_size = 2
    c.rollout.max_new_tokens = 8
    c.train.micro_batch_size = 2
    c.total_steps = 1
    c.sft.steps = 2
    return c


def _must_not_run(what):
    def fail(*a, **k):
        raise AssertionError(f"a rerun must not {what}")

    return fail


def _weights(path):
    from flax import nnx

    from navimaster_jax.models.loading import load_pretrained

    return jax.tree.leaves(nnx.split(load_pretrained(path, jnp.float32)[0])[1])


@pytest.mark.e2e
def test_pipeline_tiny_run_and_rerun_skips(tmp_path, monkeypatch):
    c = _tiny_config()
    c.pipeline.eval.random_init = True  # the "init" column: a third model through the same Policy
    cfg = workflow.load_config(c)
    written, evaluated = [], []
    real_datasets = workflow.ensure_datasets

    def recording_datasets(*a, **k):
        written.append(real_datasets(*a, **k))
        return written[-1]

    class RecordingEvaluator(workflow.HeldoutEvaluator):
        def __call__(self, model_path, cache=None):
            out = super().__call__(model_path, cache)
            evaluated.append((model_path, self.policy, self.policy and self.policy.state))
            return out

    monkeypatch.setattr(workflow, "ensure_datasets", recording_datasets)
    monkeypatch.setattr(workflow, "HeldoutEvaluator", RecordingEvaluator)
    res = workflow.run_standin(cfg, str(tmp_path), log=lambda s: None)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert written == [{"train": 3, "heldout": 2}]
    for key in (
        "mean_reward",
        "format_rate",
        "parse_failure_rate",
        "type_accuracy",
        "step_success_rate",
        "mean_reward/embodied",
        "n",
        "sampled/mean_reward",
    ):  # tiny: 1 sampled answer per sample
        assert key in saved["before"] and key in saved["after"] and key in saved["init"], key
    assert saved["before"]["n"] == saved["after"]["n"] == 2 and saved["before"]["sampled/n"] == 2
    assert saved["improved"] == (saved["after"]["mean_reward"] > saved["before"]["mean_reward"])
    assert saved["improvement"]["mean_reward"] == pytest.approx(
        saved["after"]["mean_reward"] - saved["before"]["mean_reward"]
    )
    assert saved["paths"]["export"].endswith("grpo/export") and os.path.isdir(saved["paths"]["export"])
    assert saved["theta_d"] == cfg.reward.theta_d and saved["num_train_samples"] == 3
    assert res == saved
    assert (tmp_path / "sft" / "model" / "config.json").is_file()
    models = {
        "init": str(tmp_path / "standin"),
        "before": str(tmp_path / "sft" / "model"),
        "after": str(tmp_path / "grpo" / "export"),
    }
    for name, model in models.items():
        cached = json.loads((tmp_path / "eval" / f"{name}.json").read_text())
        assert cached["model_path"] == model and cached["metrics"] == saved[name]
    # One Policy answered for all three models, each time with that model's weights (Policy.load_weights).
    assert [m for m, _, _ in evaluated] == list(models.values())
    assert evaluated[0][1] is evaluated[1][1] is evaluated[2][1]
    for model, _, state in evaluated:
        assert all(
            np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state), _weights(model), strict=True)
        ), model
    assert not all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(evaluated[0][2]), jax.tree.leaves(evaluated[1][2]))
    )  # SFT moved them
    metrics = (tmp_path / "grpo" / "metrics.jsonl").read_text()
    assert [json.loads(line)["step"] for line in metrics.splitlines()] == [1]

    # The sampling headroom of the trained policy on the same held-out samples (workflows/headroom.py).
    from navimaster_jax.workflows.headroom import measure_headroom

    room = measure_headroom(cfg, str(tmp_path), model_path=models["after"], k=2)
    assert room["num_samples"] == 2 and room["k"] == 2 and room["model"] == models["after"]
    if "grounding_success_rate" in saved["after"]:  # the greedy half is the held-out evaluation's answer
        assert room["families"]["all"]["greedy"] == pytest.approx(saved["after"]["grounding_success_rate"])
        assert 0.0 <= room["families"]["all"]["sampled"] <= room["families"]["all"]["pass@2"] <= 1.0
    else:  # no located sample among the two
        assert room["families"] == {}

    # The rerun redoes no stage: no stand-in written, no episode collected, no SFT, no GRPO step, no eval.
    monkeypatch.setattr("navimaster_jax.models.standin.write_standin", _must_not_run("write a stand-in"))
    monkeypatch.setattr("navimaster_jax.sft.train_sft", _must_not_run("train SFT"))
    monkeypatch.setattr(
        "navimaster_jax.eval.heldout_reward.evaluate_heldout", _must_not_run("evaluate_heldout")
    )
    again = workflow.run_standin(cfg, str(tmp_path), log=lambda s: None)
    assert written[-1] == {"train": 0, "heldout": 0}
    assert (tmp_path / "grpo" / "metrics.jsonl").read_text() == metrics
    assert {k: again[k] for k in models} == {k: saved[k] for k in models}


@pytest.mark.e2e
def test_make_run_cli_refuses_a_bad_value_before_any_work(tmp_path):
    # experiments/standin.py is `make run`: a bad config value ends the run with one line naming the field
    # (the config is validated before any stage), and no workdir is created.
    proc = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "experiments", "standin.py"),
            "--config=configs/standin.py:tiny",
            "--config.reward.theta_h=0.0",
            f"--workdir={tmp_path / 'wd'}",
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": ROOT},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        "error: config.reward.theta_h must be None (gate off) or a finite number > 0, got 0.0"
    ), proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "wd").exists()
