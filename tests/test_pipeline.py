"""Held-out metrics against hand-computed values, the gui_sim source, and the stand-in pipeline end to end."""

import json
import math
import os
import sys

import numpy as np
import pytest

from navimaster_jax.actions import Action, ActionType, Direction, Domain, ParseStatus
from navimaster_jax.data.samples import Sample
from navimaster_jax.data.trajectory import Step, Trajectory
from navimaster_jax.rewards import RewardConfig
from navimaster_jax.train import heldout, pipeline

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from configs import standin as standin_config


def _sample(action, domain, hw, depth=None, key="k"):
    return Sample(instruction="do it", history=[], image=np.zeros((*hw, 3), np.uint8), action=action,
                  domain=domain, task="gui" if domain == Domain.GUI else "navigation", source="t",
                  episode_id=key, step_index=0, depth=depth)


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
    gens = [
        heldout.Generation(_answer('{"action": "click", "point": [55, 100]}'), (0.5, 0.5)),  # → (110, 200)
        heldout.Generation("no tags at all"),
        heldout.Generation(_answer('{"action": "stop"}')),
        heldout.Generation(_answer('{"action": "moveto", "point": [10, 10]}')),
        heldout.Generation(_answer('{"action": "long_press", "point": [50, 100]}'), (0.5, 0.5)),
    ]
    return samples, gens


def test_metrics_hand_computed():
    samples, gens = _fixed_case()
    reward = RewardConfig(theta_d=70.0)
    records = heldout.score(samples, gens, reward)
    r_click = 0.1 + 1 + (1 - 10 / 70)
    expected = [r_click, 0.0, 2.1, 1.1, 0.1]
    np.testing.assert_allclose([r.reward for r in records], expected, rtol=1e-6)
    assert records[1].status == ParseStatus.NO_TAGS
    assert records[0].distance == pytest.approx(10.0) and records[3].distance == pytest.approx(math.hypot(30, 15))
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


def test_evaluate_batches_by_shape_and_keeps_order():
    samples, gens = _fixed_case()
    by_key = {s.key: g for s, g in zip(samples, gens)}
    calls = []

    def fake(chunk):
        calls.append([s.image.shape for s in chunk])
        return [by_key[s.key] for s in chunk]

    m, records = heldout.evaluate(samples, fake, RewardConfig(theta_d=70.0), batch_size=2)
    assert [r.key for r in records] == [s.key for s in samples]
    assert all(len(set(c)) == 1 for c in calls) and sum(map(len, calls)) == 5
    assert m["mean_reward"] == pytest.approx(heldout.summarize(heldout.score(samples, gens, RewardConfig(
        theta_d=70.0)))["mean_reward"])
    with pytest.raises(ValueError, match="returned 0 generations"):
        heldout.evaluate(samples, lambda chunk: [], RewardConfig())


def test_to_original_frame_scroll_and_argless():
    a = Action(ActionType.SCROLL, point=(10, 20), end_point=(10, 5))
    b = heldout.to_original_frame(a, (0.5, 0.25))
    assert b.point == (20.0, 80.0) and b.end_point == (20.0, 20.0) and b.direction is a.direction
    assert heldout.to_original_frame(Action(ActionType.SCROLL, direction=Direction.UP), (0.5, 0.5)).direction \
        is Direction.UP
    assert heldout.to_original_frame(Action(ActionType.STOP), (0.3, 0.3)) == Action(ActionType.STOP)


def test_table_has_both_columns():
    t = heldout.table({"mean_reward": 0.5, "n": 3}, {"mean_reward": 0.75, "n": 3})
    assert "before" in t and "after" in t and "0.7500" in t and "\nn " not in t


def test_thoughts_and_navigation_task_label():
    step = Step(image=np.zeros((8, 8, 3), np.uint8), action=Action(ActionType.STOP))
    traj = Trajectory("find the chair", Domain.EMBODIED, [step], "embodied_sim", "x", {"task": "objectnav",
                                                                                     "target_category": "chair"})
    (out,) = pipeline.PipelineThoughts(0).annotate([traj])
    assert out.meta["task"] == "navigation" and out.meta["episode_task"] == "objectnav"
    assert out.steps[0].thought and "chair" in out.steps[0].thought


def test_config_args():
    c = standin_config.get_config("")
    assert c.pipeline.enabled and c.sft.enabled and c.reward.theta_d == standin_config.THETA_D
    assert standin_config.get_config("quick").total_steps < c.total_steps
    with pytest.raises(ValueError, match="unknown arg 'fast'"):
        standin_config.get_config("fast")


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


def test_pipeline_tiny_run_and_rerun_skips(tmp_path):
    c = _tiny_config()
    lines = []
    res = pipeline.run_standin(c, str(tmp_path), log=lines.append)
    saved = json.loads((tmp_path / "results.json").read_text())
    for key in ("mean_reward", "format_rate", "parse_failure_rate", "type_accuracy", "step_success_rate",
                "mean_reward/embodied", "n"):
        assert key in saved["before"] and key in saved["after"], key
    assert saved["before"]["n"] == 2 and isinstance(saved["improved"], bool)
    assert saved["paths"]["export"].endswith("grpo/export") and os.path.isdir(saved["paths"]["export"])
    assert saved["theta_d"] == c.reward.theta_d
    assert res["after"] == saved["after"]
    assert (tmp_path / "sft" / "model" / "config.json").is_file()
    steps_logged = (tmp_path / "grpo" / "metrics.jsonl").read_text().count("\n")
    assert steps_logged >= 1

    lines.clear()
    again = pipeline.run_standin(c, str(tmp_path), log=lines.append)
    text = "\n".join(lines)
    assert "[model] reusing stand-in" in text and "[sft] reusing warm start" in text
    assert text.count("[eval] reusing") == 2
    assert "train: 0 new annotated trajectories" in text and "heldout: 0 new" in text
    assert (tmp_path / "grpo" / "metrics.jsonl").read_text().count("\n") == steps_logged
    assert again["before"] == saved["before"] and again["after"] == saved["after"]
