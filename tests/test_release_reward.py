"""reward.variant = "release": the public NaviMaster reward (verl/utils/reward_score/agent.py) on response text.

The oracle below is a transcription of that function's behaviour as shared/reference/official_code.md §2.2
describes it, written in the public code's own shape: one try/except around everything, the staircase as a
ladder of ten comparisons that recomputes the distance each time, scroll levels short-circuiting on the start.
The implementation checks each case explicitly instead; hypothesis compares the two on generated answers.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data.trajectory import Sample
from navimaster_jax.eval import heldout_reward as heldout
from navimaster_jax.eval.agents import Response
from navimaster_jax.rewards import (
    RewardConfig,
    RewardTarget,
    compute_rewards,
    encode_batch,
    release,
    reward_metrics,
    score_rollouts,
)
from navimaster_jax.rewards.release import ReleaseTarget, release_target, score_response

# ---- the oracle ------------------------------------------------------------------------------------------

_TAG = r"<think>(.*?)</think>\s*<answer>(.*?)</answer>"
_LADDER = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)


def _oracle_f1(a, b):
    pa, pb = set(a.lower().split()), set(b.lower().split())
    common = pa.intersection(pb)
    p = 0 if len(pa) == 0 else len(common) / len(pa)
    r = 0 if len(pb) == 0 else len(common) / len(pb)
    return 0 if p + r == 0 else 2 * (p * r) / (p + r)


def _oracle_first(predict):
    import re

    m = re.search(_TAG, predict, re.DOTALL)
    if not m:
        raise LookupError("no answer")
    return json.loads(m.group(2).strip())[0]


def _ladder(within):
    for k, value in enumerate(_LADDER, 1):
        if within(k * 20):
            return value
    return 0.0


def _oracle_format(predict):
    try:
        a = _oracle_first(predict)
        if "action" not in a.keys():
            raise NameError("tag_reward")
        name = a["action"]
        if name in ["click", "long_press", "moveto"]:
            return 1.0 if len(a["point"]) == 2 else 0.0
        if name == "input_text":
            return 1.0 if "text" in a.keys() else 0.0
        if name == "open_app":
            return 1.0 if "app_name" in a.keys() else 0.0
        if name == "scroll":
            if "direction" in a.keys():
                return 1.0 if a["direction"] in ["up", "down", "left", "right"] else 0.0
            return 1.0 if len(a["start_point"]) == 2 and len(a["end_point"]) == 2 else 0.0
        names = ["navigate_home", "navigate_back", "turn_left", "turn_right", "turn_around", "look_down"]
        return 1.0 if name in [*names, "stop", "wait"] else 0.0
    except Exception:
        return 0.0


def _oracle_type(predict, gt):
    try:
        a = _oracle_first(predict)
        if a["action"] != gt["action"]:
            return 0.0
        if a["action"] == "input_text":
            ok = gt["text"] == a["text"] or _oracle_f1(gt["text"], a["text"]) > 0.5
            return 1.0 if ok else 0.5
        return 1.0
    except Exception:
        return 0.0


def _oracle_grounding(predict, gt):
    try:
        a = _oracle_first(predict)
        if a["action"] != gt["action"]:
            return 0.0
        b = gt["gt_bbox"]
        name = a["action"]
        if name in ("click", "long_press", "moveto"):
            x, y = a["point"][0], a["point"][1]
            return _ladder(lambda t: math.sqrt((x - b[0]) ** 2 + (y - b[1]) ** 2) <= t)
        if name == "input_text" and gt["task_type"] != "aguvis":
            x, y = a["point"][0], a["point"][1]
            if not (gt["text"] == a["text"] or _oracle_f1(gt["text"], a["text"]) > 0.5):
                return 0.0
            return _ladder(lambda t: math.sqrt((x - b[0]) ** 2 + (y - b[1]) ** 2) <= t)
        if name == "scroll" and gt["task_type"] != "aguvis":
            sx, sy = a["start_point"][0], a["start_point"][1]
            ex, ey = a["end_point"][0], a["end_point"][1]

            def both(t):
                return math.sqrt((sx - b[0]) ** 2 + (sy - b[1]) ** 2) <= t and (
                    math.sqrt((ex - b[2]) ** 2 + (ey - b[3]) ** 2) <= t
                )

            return _ladder(both)
        if name in [
            "navigate_home",
            "navigate_back",
            "turn_around",
            "turn_left",
            "turn_right",
            "stop",
            "wait",
        ]:
            return 1.0
        if name == "scroll":
            return 1.0 if gt["text"] == a["direction"] else 0.0
        if name == "open_app":
            return 1.0 if gt["text"] == a["app_name"] else 0.0
        return 0.0
    except Exception:
        return 0.0


def oracle(predict: str, gt: ReleaseTarget) -> tuple[float, float, float, float]:
    record = {"action": gt.action, "gt_bbox": gt.bbox, "text": gt.text, "task_type": gt.task_type}
    f, t, g = _oracle_format(predict), _oracle_type(predict, record), _oracle_grounding(predict, record)
    return g + 0.1 * f + t, f, t, g


# ---- generated answers -----------------------------------------------------------------------------------

_NAMES = [
    "click", "long_press", "input_text", "scroll", "navigate_home", "navigate_back", "open_app", "wait",
    "moveto", "turn_left", "turn_right", "turn_around", "look_down", "stop",
]  # fmt: skip
_WORDS = ["hello world", "Hello", "hello there world", "", "abc def", "World hello", "Gmail", "up", "down"]
_plain = st.one_of(st.integers(-60, 420), st.floats(-60, 420, allow_nan=False))
_odd = st.one_of(
    st.sampled_from([True, False, float("nan"), float("inf"), -float("inf"), 1e200, 10**400, 2**60, None]),
    st.text("ab1", max_size=2),
)
_numbers = st.one_of(_plain, _plain, _plain, _odd)
_pairs = st.lists(_numbers, min_size=2, max_size=3)
_points = st.one_of(
    _pairs,
    _pairs,
    _pairs,
    st.lists(_numbers, max_size=1),
    _numbers,
    st.dictionaries(st.sampled_from(["0", "x"]), _numbers, max_size=2),
)
_texts = st.one_of(st.sampled_from(_WORDS), st.sampled_from(_WORDS), _numbers)
_elements = st.fixed_dictionaries(
    {
        "action": st.one_of(
            st.sampled_from(_NAMES),
            st.sampled_from(["Click", "type", ""]),
            st.sampled_from([1, None, ["click"]]),
        )
    },
    optional={
        "text": _texts,
        "direction": st.one_of(st.sampled_from(["up", "down", "left", "right", "Up", ""]), _numbers),
        "app_name": _texts,
    },
)
_located = st.fixed_dictionaries(
    {}, optional={"point": _points, "start_point": _points, "end_point": _points}
)
_coords = st.integers(0, 360).map(float)


@st.composite
def _targets(draw, located=False):
    """A ground truth; `located`: a point action or scroll with its gt_bbox."""
    located_names = st.sampled_from(["click", "long_press", "moveto", "input_text", "scroll"])
    action = draw(located_names if located else st.one_of(located_names, st.sampled_from(_NAMES)))
    n = {"scroll": 4}.get(action, 2)
    if not (located or draw(st.booleans()) or draw(st.booleans())):
        n = draw(st.sampled_from([0, 2, 4]))
    bbox = tuple(draw(_coords) for _ in range(n)) or None
    text = draw(st.one_of(st.none(), st.sampled_from(_WORDS)))
    return ReleaseTarget(action, bbox, text, draw(st.sampled_from(release.TASK_TYPES)))


_near = st.one_of(st.integers(0, 360), st.floats(0, 360))
_wellformed_points = st.one_of(*[st.lists(_near, min_size=2, max_size=2)] * 4, _pairs, _points)


@st.composite
def _responses(draw, gt, wellformed=False):
    """A response to `gt`; `wellformed`: a JSON list in valid tags with mostly numeric points (the staircase,
    text and scroll rules), else any shape (the parse and format rules)."""
    points = _wellformed_points if wellformed else _points
    elem = {**draw(_elements), **draw(_located)}
    # Mostly the ground truth's action, so the grounding branches are reached (booleans, not integers: hypothesis
    # favours an integer range's bounds).
    if wellformed or draw(st.booleans()) or draw(st.booleans()):
        elem["action"] = gt.action
    name, keep = elem["action"], wellformed or draw(st.booleans())
    if name in ("click", "long_press", "moveto", "input_text") and keep:
        elem["point"] = draw(points)
    if name == "scroll" and keep:
        elem["start_point"], elem["end_point"] = draw(points), draw(points)
    if name == "input_text" and keep:
        elem["text"] = draw(_texts)
    kind = draw(
        st.sampled_from(
            ["list", "more"]
            if wellformed
            else ["list"] * 6 + ["dict", "more", "empty", "quotes", "junk", "string"]
        )
    )
    answer = {
        "list": json.dumps([elem]),
        "dict": json.dumps(elem),
        "more": json.dumps([elem, {"action": "stop"}]),
        "empty": "[]",
        "quotes": str([elem]),  # Python repr: single quotes, not JSON
        "junk": draw(st.text(max_size=12)),
        "string": json.dumps(draw(st.text(max_size=3))),
    }[kind]
    wrap = draw(st.sampled_from(["<think>t</think> <answer>{}</answer>", "<think>t</think><answer>{}</answer>",
                                 "pre <think>\nx</think>\n\n<answer> {} </answer> post",
                                 "<answer>{}</answer>", "<think>a</think>x<answer>{}</answer>"][: 3 if wellformed else 5]))  # fmt: skip
    return wrap.format(answer)


@settings(max_examples=1000, deadline=None)
@given(st.data(), st.booleans())
def test_release_score_equals_the_public_code(data, wellformed):
    gt = data.draw(_targets(located=wellformed))
    text = data.draw(_responses(gt, wellformed))
    got = score_response(text, gt)
    want = oracle(text, gt)
    assert (got.total, got.format, got.type, got.grounding) == want, text


# ---- hand-computed cases ---------------------------------------------------------------------------------


def _a(body: str, think="ok") -> str:
    return f"<think>{think}</think> <answer>[{body}]</answer>"


_CLICK = ReleaseTarget("click", (100.0, 100.0), None, "mygui")


@pytest.mark.parametrize(
    "dx, level",
    [
        (0, 1.0),
        (20, 1.0),
        (20.5, 0.9),
        (40, 0.9),
        (41, 0.8),
        (100, 0.6),
        (180.25, 0.1),
        (200, 0.1),
        (200.01, 0.0),
    ],
)
def test_staircase_levels_are_the_public_literals(dx, level):
    s = score_response(_a(f'{{"action": "click", "point": [{100 + dx}, 100]}}'), _CLICK)
    assert s.grounding == level and s.distance == pytest.approx(dx)
    assert s.total == level + 0.1 * 1.0 + 1.0  # the public order: grounding + 0.1·format + type


def test_hand_cases():
    assert score_response(_a('{"action": "click", "point": [100, 100]}'), _CLICK).total == 2.1
    # Single quotes, a dict instead of a list, a missing think: all 0.
    assert (
        score_response(
            "<think>x</think><answer>[{'action': 'click', 'point': [100, 100]}]</answer>", _CLICK
        ).total
        == 0
    )
    assert (
        score_response(
            '<think>x</think><answer>{"action": "click", "point": [100, 100]}</answer>', _CLICK
        ).total
        == 0
    )
    assert score_response('<answer>[{"action": "click", "point": [100, 100]}]</answer>', _CLICK).total == 0
    # Text around the tags is allowed (search, not fullmatch); only the first element counts.
    s = score_response(
        "so: " + _a('{"action": "click", "point": [100, 100]}, {"action": "stop"}') + " bye", _CLICK
    )
    assert s.total == 2.1
    # A point of three numbers grounds (the first two) but fails the format check; a bool is an int.
    s = score_response(_a('{"action": "click", "point": [100, 100, 7]}'), _CLICK)
    assert (s.format, s.type, s.grounding) == (0.0, 1.0, 1.0)
    assert score_response(_a('{"action": "click", "point": [true, 100]}'), _CLICK).grounding == 0.6  # d = 99
    # NaN and infinite coordinates (json accepts NaN / Infinity) ground to 0; so does an int beyond the floats.
    for bad in ("NaN", "Infinity", "-Infinity", "1" + "0" * 400, "1e200"):
        assert score_response(_a(f'{{"action": "click", "point": [{bad}, 100]}}'), _CLICK).grounding == 0.0
    # A string point of length 2 passes the format check and grounds to 0.
    s = score_response(_a('{"action": "click", "point": "ab"}'), _CLICK)
    assert (s.format, s.type, s.grounding) == (1.0, 1.0, 0.0)
    # look_down: format and type 1, grounding 0 (missing from the public list): 1.1, not 2.1.
    look = ReleaseTarget("look_down", None, None, "navigation")
    assert score_response(_a('{"action": "look_down"}'), look).total == 1.1
    stop = ReleaseTarget("stop", None, None, "navigation")
    assert score_response(_a('{"action": "stop"}'), stop).total == 2.1
    # input_text: a wrong text keeps type 0.5 and grounds to 0; F1 > 0.5 passes the gate.
    typing = ReleaseTarget("input_text", (50.0, 50.0), "hello world", "mygui")
    s = score_response(_a('{"action": "input_text", "text": "goodbye", "point": [50, 50]}'), typing)
    assert (s.type, s.grounding, s.total) == (0.5, 0.0, 0.5 + 0.1)
    s = score_response(_a('{"action": "input_text", "text": "Hello World there", "point": [50, 75]}'), typing)
    assert (s.type, s.grounding) == (1.0, 0.9)  # F1 = 0.8; d = 25
    # aguvis input_text grounds to 0 whatever the text (the best total is 1.1); a scroll by direction grounds
    # on the GT text there.
    aguvis = typing._replace(task_type="aguvis")
    assert (
        score_response(_a('{"action": "input_text", "text": "hello world", "point": [50, 50]}'), aguvis).total
        == 1.1
    )
    scroll = ReleaseTarget("scroll", None, "up", "aguvis")
    assert score_response(_a('{"action": "scroll", "direction": "up"}'), scroll).total == 2.1
    assert score_response(_a('{"action": "scroll", "direction": "Up"}'), scroll).total == 1.0
    # A start/end scroll (mygui): the farther endpoint decides.
    swipe = ReleaseTarget("scroll", (10.0, 10.0, 10.0, 300.0), None, "mygui")
    s = score_response(_a('{"action": "scroll", "start_point": [10, 15], "end_point": [10, 250]}'), swipe)
    assert (s.grounding, s.distance) == (0.8, 50.0)
    for end in ("[10, NaN]", "[NaN, 300]", "[10, 1e200]", "[10]", '"ab"'):  # a bad end zeroes it, start exact
        assert (
            score_response(
                _a(f'{{"action": "scroll", "start_point": [10, 10], "end_point": {end}}}'), swipe
            ).grounding
            == 0
        )


def test_answer_frame_scale_maps_points_back_before_the_distance():
    # The model saw the image at (0.5, 0.25): its (60, 25) is the original (120, 100), 20 px from the target.
    s = score_response(_a('{"action": "click", "point": [60, 25]}'), _CLICK, (0.5, 0.25))
    assert (s.grounding, s.distance) == (1.0, 20.0)
    assert (
        score_response(_a('{"action": "click", "point": [60, 25]}'), _CLICK).grounding == 0.6
    )  # 85 px unscaled


def test_release_target_from_the_project_ground_truth():
    def target(action, domain=Domain.GUI):
        return RewardTarget(action, (400, 300), domain)

    assert release_target(target(Action(ActionType.CLICK, point=(3, 4)))) == ReleaseTarget(
        "click", (3.0, 4.0), None, "mygui"
    )
    assert release_target(target(Action(ActionType.STOP), Domain.EMBODIED)).task_type == "navigation"
    swipe = Action(ActionType.SCROLL, point=(1, 200), end_point=(1, 20))
    assert release_target(target(swipe)) == ReleaseTarget(
        "scroll", (1.0, 200.0, 1.0, 20.0), swipe.direction.name.lower(), "mygui"
    )
    by_dir = release_target(target(Action(ActionType.SCROLL, direction=Direction.DOWN)), "aguvis")
    assert (by_dir.bbox, by_dir.text, by_dir.task_type) == (None, "down", "aguvis")
    assert release_target(target(Action(ActionType.OPEN_APP, text="Gmail"))).text == "Gmail"
    with pytest.raises(ValueError, match="task_type must be one of"):
        release_target(target(Action(ActionType.STOP)), "robopoint")


# ---- config, batch entry point, trainer and evaluator wiring --------------------------------------------

RELEASE = RewardConfig(variant="release", theta_h=None)


def test_config_refuses_what_the_public_code_hard_codes():
    assert RELEASE.max_reward == pytest.approx(2.1)
    with pytest.raises(ValueError, match="theta_h must be None for variant='release'"):
        RewardConfig(variant="release")
    with pytest.raises(ValueError, match="theta_d must be 200 for variant='release'"):
        RewardConfig(variant="release", theta_h=None, theta_d=100.0)
    with pytest.raises(ValueError, match=r"lambdas must be \(0.1, 1, 1\) for variant='release'"):
        RewardConfig(variant="release", theta_h=None, lambdas=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match=r"known variants: .*'release'"):
        RewardConfig(variant="relase")


def _batch():
    targets = [
        RewardTarget(Action(ActionType.CLICK, point=(100, 100)), (400, 300), Domain.GUI),
        RewardTarget(
            Action(ActionType.MOVETO, point=(30, 40)),
            (80, 60),
            Domain.EMBODIED,
            np.ones((60, 80), np.float32),
        ),
    ]
    texts = [
        [_a('{"action": "click", "point": [130, 100]}'), "no tags", _a('{"action": "stop"}')],
        [_a('{"action": "moveto", "point": [30, 40]}'), _a('{"action": "moveto", "point": [300, 40]}')],
    ]
    from navimaster_jax.actions import parse_response

    parsed = [[parse_response(t) for t in group] for group in texts]
    inputs = encode_batch(parsed, targets, batch_size=3, group_size=3)
    return texts, targets, inputs


def test_batch_rewards_match_per_response_scores_and_log():
    texts, targets, inputs = _batch()
    total, comps = score_rollouts(inputs, RELEASE, texts=texts, targets=targets, scales=[(1.0, 1.0)] * 2)
    assert total.shape == (3, 3) and total.dtype == np.float32
    for b, group in enumerate(texts):
        gt = release_target(targets[b])
        for g, text in enumerate(group):
            s = score_response(text, gt)
            assert total[b, g] == np.float32(s.total)  # verl's float32 reward tensor
            assert (comps["format"][b, g], comps["grounding"][b, g]) == (s.format, np.float32(s.grounding))
    assert total[0, 0] == np.float32(0.9 + 0.1 + 1.0) and comps["distance"][0, 0] == 30.0
    assert total[1, 1] == np.float32(1.1) and total[1, 2] == 0 and not total[2].any()  # padding slots score 0
    metrics = reward_metrics(total, comps, inputs)
    assert metrics["reward/grounding/embodied"] == pytest.approx(0.5)
    assert metrics["reward/depth_gate_blocked"] == 0.0
    # The kernel refuses the text variant rather than scoring parsed inputs with some other rule.
    with pytest.raises(ValueError, match=r"call rewards\.score_rollouts"):
        compute_rewards(inputs, RELEASE)
    with pytest.raises(ValueError, match="2 text groups, 2 targets and 1 scales"):
        score_rollouts(inputs, RELEASE, texts=texts, targets=targets, scales=[(1.0, 1.0)])


def test_heldout_score_uses_the_release_reward():
    sample = Sample(
        instruction="do it", history=[], image=np.zeros((300, 400, 3), np.uint8),
        action=Action(ActionType.CLICK, point=(100, 100)), domain=Domain.GUI, task="gui", source="t",
        episode_id="k", step_index=0,
    )  # fmt: skip
    (rec,) = heldout.score(
        [sample], [Response(_a('{"action": "click", "point": [50, 100]}'), (1.0, 1.0))], RELEASE
    )
    assert (rec.reward, rec.grounding, rec.distance) == (
        pytest.approx(0.8 + 0.1 + 1.0),
        pytest.approx(0.8),
        50.0,
    )


def test_online_trainer_refuses_the_text_variant():
    from navimaster_jax.train.config import TrainConfig
    from navimaster_jax.train.online_rewards import OnlineConfig

    with pytest.raises(ValueError, match="variant='release' scores whole response texts"):
        TrainConfig(online=OnlineConfig(enabled=True), reward=RELEASE, total_steps=2)
