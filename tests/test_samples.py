"""Samples from trajectories, prompt messages and history truncation (vs a brute-force reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data import prompts
from navimaster_jax.data import samples as samples_mod
from navimaster_jax.data.samples import Rejected, fit_samples, samples_from_trajectory, truncate_history
from navimaster_jax.data.trajectory import Step, Trajectory

IMG = np.zeros((8, 6, 3), np.uint8)


def _traj(n=4, domain=Domain.GUI, source="gui_odyssey", thoughts=None, meta=None, step_meta=None):
    acts = (
        [
            Action(ActionType.CLICK, point=(10, 20)),
            Action(ActionType.SCROLL, point=(5, 50), end_point=(5, 10)),
        ]
        if domain == Domain.GUI
        else [Action(ActionType.MOVETO, point=(3, 4)), Action(ActionType.TURN_LEFT)]
    )
    thoughts = thoughts or [f"thought number {i}" for i in range(n)]
    steps = [
        Step(image=IMG + i, action=acts[i % 2], thought=thoughts[i], meta=(step_meta or (lambda i: {}))(i))
        for i in range(n)
    ]
    return Trajectory("book a flight", domain, steps, source, "ep1", meta=meta or {})


def _text(messages):
    return "".join(c.get("text", "") for m in messages for c in m["content"])


def test_samples_from_trajectory():
    t = _traj(4)
    ss = samples_from_trajectory(t)
    assert len(ss) == 4
    for i, s in enumerate(ss):
        assert s.step_index == i and s.key == ("gui_odyssey", "ep1", i) and s.task == "gui"
        assert [h[0] for h in s.history] == [f"thought number {j}" for j in range(i)]
        assert (
            s.action == t.steps[i].action and s.image is t.steps[i].image and s.thought == t.steps[i].thought
        )
        assert s.step_instruction is None and s.depth is None
    nav = samples_from_trajectory(_traj(3, Domain.EMBODIED, "embodied_sim"))
    assert {s.task for s in nav} == {"navigation"} and len(nav[2].history) == 2
    aff = samples_from_trajectory(_traj(2, Domain.EMBODIED, "robopoint", meta={"task": "affordance"}))
    assert {s.task for s in aff} == {"affordance"} and all(not s.history for s in aff)
    with pytest.raises(ValueError, match="meta\\['task'\\]"):
        samples_from_trajectory(_traj(2, Domain.EMBODIED, meta={"task": "dance"}))


def test_low_mode_step_instruction():
    t = _traj(
        2,
        source="android_control",
        meta={"instruction_mode": "low"},
        step_meta=lambda i: {"step_instruction": f"tap {i}"},
    )
    ss = samples_from_trajectory(t)
    assert [s.step_instruction for s in ss] == ["tap 0", "tap 1"]
    assert "Task: book a flight You need to: tap 1" in _text(prompts.build_messages(ss[1]))
    assert samples_from_trajectory(t, instruction_mode="high")[1].step_instruction is None
    with pytest.raises(ValueError, match="step_instruction"):
        samples_from_trajectory(_traj(2), instruction_mode="low")


def test_gui_messages():
    s = samples_from_trajectory(_traj(3))[2]
    msgs = prompts.build_messages(s)
    assert len(msgs) == 1 and msgs[0]["role"] == "user"
    content = msgs[0]["content"]
    assert [c["type"] for c in content] == ["text", "image", "text"]  # exactly ONE image, where <image> was
    assert content[0]["text"] == "In this photo "
    assert prompts.build_messages(s, with_image=True)[0]["content"][1]["image"] is s.image
    text = _text(msgs)
    assert "<image>" not in text and "{task}" not in text and "{history}" not in text
    assert text.endswith(
        "Task: book a flight\nHistory:\n"
        'Step 1: thought number 0 Action: {"action": "click", "point": [10, 20]}\n'
        'Step 2: thought number 1 Action: {"action": "scroll", "start_point": [5, 50], "end_point": [5, 10]}'
    )
    assert "open_app" not in text  # GUI-Odyssey prompt: the paper's action list only
    first = prompts.build_messages(s, image_position="first")[0]["content"]
    assert [c["type"] for c in first] == ["image", "text"] and first[1]["text"].startswith(
        "In this photo, A conversation"
    )
    scaled = _text(prompts.build_messages(s, scale=(0.5, 2.0)))
    assert '"point": [5, 40]' in scaled
    empty = _text(prompts.build_messages(samples_from_trajectory(_traj(1))[0]))
    assert empty.endswith("History:\nNone")
    with pytest.raises(ValueError, match="image_position"):
        prompts.build_messages(s, image_position="last")


def test_android_control_prompt_lists_extra_actions():
    t = _traj(1, source="android_control")
    t.steps[0].action = Action(ActionType.SCROLL, direction=Direction.DOWN)
    text = _text(prompts.build_messages(samples_from_trajectory(t)[0]))
    assert '"open_app", "app_name"' in text and '"action": "wait"' in text and '"direction"' in text
    assert "open_app" not in _text(
        prompts.build_messages(samples_from_trajectory(t)[0], extra_gui_actions=False)
    )


def test_navigation_and_affordance_messages():
    s = samples_from_trajectory(_traj(2, Domain.EMBODIED, "embodied_sim", thoughts=["", "x"]))[1]
    text = _text(prompts.build_messages(s))
    assert text.startswith("You are a Navigation Robot in an unfamiliar environment. In this photo ")
    assert (
        ', the task is \'book a flight\', with the history being \'Step 1: Action: {"action": "moveto", "point": [3, 4]}\''
        in text
    )
    a = samples_from_trajectory(_traj(1, Domain.EMBODIED, "robopoint", meta={"task": "affordance"}))[0]
    content = prompts.build_messages(a)[0]["content"]
    assert [c["type"] for c in content] == ["image", "text"]
    assert content[1]["text"].startswith("\nbook a flight\nYour answer should be formatted as a tuple")


def _brute_force(sample, count, max_len, build=prompts.build_messages):
    """Smallest number of dropped oldest steps that fits, by trying every length (the reference)."""
    for k in range(len(sample.history) + 1):
        trial = samples_mod._drop_oldest(sample, k)
        if count(build(trial)) <= max_len:
            return k
    return None


def _char_count(messages):
    return len(_text(messages)) + 64  # + a fixed number of image tokens


def _word_count(messages):
    return len(_text(messages).split()) + 16


@settings(max_examples=40, deadline=None)
@given(
    lens=st.lists(st.integers(0, 60), min_size=0, max_size=12),
    slack=st.integers(-200, 700),
    use_words=st.booleans(),
)
def test_truncation_matches_brute_force(lens, slack, use_words):
    n = len(lens) + 1
    thoughts = ["w " * k for k in lens] + ["last"]
    sample = samples_from_trajectory(_traj(n, thoughts=thoughts))[-1]
    count = _word_count if use_words else _char_count
    base = count(prompts.build_messages(samples_mod._drop_oldest(sample, len(sample.history))))
    max_len = max(1, base + slack)
    calls = []

    def counting(m):
        calls.append(1)
        return count(m)

    got = truncate_history(sample, counting, max_len)
    want = _brute_force(sample, count, max_len)
    if want is None:
        assert isinstance(got, Rejected) and got.key == sample.key and got.tokens == base
    else:
        assert not isinstance(got, Rejected)
        assert got.history_start == want and got.history == sample.history[want:]  # longest fitting suffix
        assert count(prompts.build_messages(got)) <= max_len
    assert len(calls) <= 3 + math.ceil(math.log2(max(2, len(sample.history))))  # binary search, not a scan


def test_truncation_keeps_step_numbers_and_rejects():
    sample = samples_from_trajectory(_traj(6))[-1]
    full = _char_count(prompts.build_messages(sample))
    got = truncate_history(sample, _char_count, full - 1)
    assert got.history_start == 1 and "Step 1:" not in _text(prompts.build_messages(got))
    assert "Step 2: thought number 1" in _text(prompts.build_messages(got))
    kept, rejected = fit_samples(samples_from_trajectory(_traj(3)), _char_count, 10)
    assert kept == [] and len(rejected) == 3 and "no history" in rejected[0].reason
    with pytest.raises(ValueError, match="max_prompt_length"):
        truncate_history(sample, _char_count, 0)


def test_truncation_with_the_standin_tokenizer(tmp_path):
    """The real counting path: AutoTokenizer + Qwen chat template + image tokens from a stand-in directory."""
    from navimaster_jax.models.standin import write_standin
    from navimaster_jax.models.tokenizer import PromptEncoder

    enc = PromptEncoder.from_pretrained(write_standin(tmp_path / "standin", "tiny"))
    sample = samples_from_trajectory(_traj(8))[-1]

    def count(messages):
        # The image travels in the message (with_image=True below), as the trainer will pass it.
        return len(enc.encode(messages).input_ids)

    def build(s):
        return prompts.build_messages(s, with_image=True)

    # Reference: the count at every history length, computed once.
    counts = [count(build(samples_mod._drop_oldest(sample, k))) for k in range(len(sample.history) + 1)]
    full, bare = counts[0], counts[-1]
    assert counts == sorted(counts, reverse=True) and full > bare > 16
    for budget in (full, full - 1, (full + bare) // 2, bare, bare - 1):
        got = truncate_history(sample, count, budget, build=build)
        want = next((k for k, c in enumerate(counts) if c <= budget), None)
        if want is None:
            assert isinstance(got, Rejected) and budget < bare
        else:
            assert got.history_start == want and counts[want] <= budget
    assert truncate_history(sample, count, full - 1, build=build).history_start == 1


def test_task_kind_maps_collection_labels_to_prompt_templates():
    from navimaster_jax.actions import Action, ActionType, Domain
    from navimaster_jax.data.samples import task_kind
    from navimaster_jax.data.trajectory import Step, Trajectory

    def traj(task):
        step = Step(image=np.zeros((4, 4, 3), np.uint8), action=Action(ActionType.STOP))
        return Trajectory("find the bed", Domain.EMBODIED, [step], "embodied_sim", "e", meta={"task": task})

    assert [task_kind(traj(t)) for t in ("objectnav", "waypoints", "navigation", "affordance")] == [
        "navigation", "navigation", "navigation", "affordance"]  # fmt: skip
    with pytest.raises(ValueError, match=r"meta\['task'\] must be one of"):
        task_kind(traj("dance"))
