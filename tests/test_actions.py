"""Tests for the unified action space: Action validation and JSON, the response parser, text matching and
the host-side batch encoder (navimaster_jax/actions/, navimaster_jax/rewards/inputs.py,
navimaster_jax/text_match.py)."""

from __future__ import annotations

import ast
import json
import math
import random
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from navimaster_jax.actions import (
    ACTION_NAMES,
    MAX_ANSWER_CHARS,
    Action,
    ActionType,
    Direction,
    Domain,
    ParsedResponse,
    ParseStatus,
    action_from_dict,
    action_from_json,
    direction_from_swipe,
    parse_response,
    to_model_frame,
    to_original_frame,
)
from navimaster_jax.actions.parser import INVISIBLE
from navimaster_jax.rewards import RewardInputs, RewardTarget, encode_batch, encode_responses
from navimaster_jax.text_match import app_matches, text_matches, token_f1

OK, NO_TAGS, BAD_JSON = ParseStatus.OK, ParseStatus.NO_TAGS, ParseStatus.BAD_JSON
UNKNOWN, MISSING, BADC = ParseStatus.UNKNOWN_ACTION, ParseStatus.MISSING_FIELD, ParseStatus.BAD_COORDINATE
T = ActionType


def fast(n: int) -> settings:
    """Hypothesis settings for cheap examples: no deadline (the machine is shared), n examples."""
    return settings(deadline=None, max_examples=n, suppress_health_check=[HealthCheck.too_slow])


def wrap(answer: str, think: str = "reasoning") -> str:
    return f"<think>{think}</think>\n<answer>{answer}</answer>"


# ------------------------------------------------------------------------------------------ strategies

coord = st.one_of(
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=False, allow_infinity=False, width=64),
)
point = st.tuples(coord, coord)
NO_ARG = [t for t in T if t not in (T.CLICK, T.LONG_PRESS, T.MOVETO, T.INPUT_TEXT, T.SCROLL, T.OPEN_APP)]


@st.composite
def actions(draw) -> Action:
    t = draw(st.sampled_from(list(T)))
    if t in (T.CLICK, T.LONG_PRESS, T.MOVETO):
        return Action(t, point=draw(point))
    if t is T.INPUT_TEXT:
        return Action(t, text=draw(st.text()), point=draw(st.none() | point))
    if t is T.OPEN_APP:
        return Action(t, text=draw(st.text()))
    if t is T.SCROLL:
        kind = draw(st.sampled_from(["dir", "points", "both"]))
        d = draw(st.sampled_from([Direction.UP, Direction.DOWN, Direction.LEFT, Direction.RIGHT]))
        if kind == "dir":
            return Action(t, direction=d)
        s, e = draw(point), draw(point)
        return Action(t, point=s, end_point=e, direction=d if kind == "both" else Direction.NONE)
    return Action(t)


def same(a: Action, b: Action) -> bool:
    """Equality that also sees the sign of zero (dataclass == says 0.0 == -0.0)."""

    def sig(p):
        return None if p is None else tuple((v, math.copysign(1.0, v)) for v in p)

    return a == b and sig(a.point) == sig(b.point) and sig(a.end_point) == sig(b.end_point)


# ------------------------------------------------------------------------------------------ Action / JSON


@pytest.mark.slow
@fast(600)
@given(actions(), st.text().filter(lambda s: "</think>" not in s))
def test_answer_round_trip(a: Action, think: str) -> None:
    r = parse_response(wrap(a.to_answer(), think))
    assert r.status is OK, (a, a.to_answer())
    assert same(r.action, a)
    assert r.think == think.strip()
    assert same(action_from_dict(a.to_dict()), a)
    assert same(action_from_json(a.to_json()), a)
    assert a.to_json().isascii()


def test_to_dict_matches_the_prompts() -> None:
    assert Action(T.CLICK, point=(378, 871.0)).to_dict() == {"action": "click", "point": [378, 871]}
    assert Action(T.CLICK, point=(1.5, 2)).to_answer() == '[{"action": "click", "point": [1.5, 2]}]'
    assert Action(T.INPUT_TEXT, text="hi", point=(1, 2)).to_dict() == {
        "action": "input_text",
        "text": "hi",
        "point": [1, 2],
    }
    assert Action(T.INPUT_TEXT, text="hi").to_dict() == {"action": "input_text", "text": "hi"}
    sc = Action(T.SCROLL, point=(5, 900), end_point=(5, 100))
    assert sc.direction is Direction.DOWN
    assert sc.to_dict() == {"action": "scroll", "start_point": [5, 900], "end_point": [5, 100]}
    assert Action(T.SCROLL, direction=Direction.DOWN).to_dict() == {"action": "scroll", "direction": "down"}
    assert Action(T.OPEN_APP, text="Maps").to_dict() == {"action": "open_app", "app_name": "Maps"}
    assert Action(T.TURN_AROUND).to_answer() == '[{"action": "turn_around"}]'
    assert Action(T.INPUT_TEXT, text="é").to_answer() == '[{"action": "input_text", "text": "é"}]'
    # A text containing the closing tag cannot end the block early; the parser reads it back.
    a = Action(T.INPUT_TEXT, text="x</answer>y")
    assert "</answer>" not in a.to_answer()
    assert parse_response(wrap(a.to_answer())).action == a
    # Inconsistent explicit direction survives the round trip.
    b = Action(T.SCROLL, point=(5, 900), end_point=(5, 100), direction=Direction.UP)
    assert b.to_dict()["direction"] == "up" and action_from_dict(b.to_dict()) == b
    assert same(
        action_from_json(Action(T.CLICK, point=(-0.0, 0.1)).to_json()), Action(T.CLICK, point=(-0.0, 0.1))
    )


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(type=T.CLICK), "point"),
        (dict(type=T.MOVETO, point=(1.0, math.nan)), "point"),
        (dict(type=T.CLICK, point=(math.inf, 1)), "point"),
        (dict(type=T.CLICK, point=(True, 1)), "point"),
        (dict(type=T.CLICK, point=("1", 2)), "point"),
        (dict(type=T.CLICK, point=(1, 2, 3)), "point"),
        (dict(type=T.CLICK, point=(1, 2), text="x"), "text"),
        (dict(type=T.STOP, point=(1, 2)), "point"),
        (dict(type=T.INPUT_TEXT), "text"),
        (dict(type=T.INPUT_TEXT, text=5), "text"),
        (dict(type=T.OPEN_APP), "text"),
        (dict(type=T.SCROLL), "direction"),
        (dict(type=T.SCROLL, point=(1, 2)), "end_point"),
        (dict(type=T.SCROLL, direction=9), "direction"),
        (dict(type=T.CLICK, point=(1, 2), end_point=(3, 4)), "end_point"),
        (dict(type=T.TURN_LEFT, direction=Direction.UP), "direction"),
        (dict(type=99), "type"),
        (dict(type="click"), "type"),
    ],
)
def test_action_validation_names_the_field(kwargs, field) -> None:
    with pytest.raises(ValueError, match=rf"Action\.{field}"):
        Action(**kwargs)


def test_action_normalises_inputs() -> None:
    a = Action(0, point=np.array([np.int64(3), np.float32(2.5)]))
    assert a.type is T.CLICK and a.point == (3.0, 2.5) and type(a.point[0]) is float
    assert Action(T.SCROLL, point=[0, 0], end_point=[0, 0]).direction is Direction.NONE
    assert hash(parse_response(wrap('[{"action": "click", "point": [3, 2.5]}]')).action) == hash(a)


@pytest.mark.parametrize(
    ("d", "field"),
    [
        ({"point": [1, 2]}, "'action'"),
        ({"action": "CLICK", "point": [1, 2]}, "'action'"),
        ({"action": "click"}, "'point'"),
        ({"action": "click", "point": [1]}, "'point'"),
        ({"action": "click", "point": [1, 2], "pointt": 1}, "'pointt'"),
        ({"action": "stop", "text": "x"}, "'text'"),
        ({"action": "open_app", "app_name": 3}, "'app_name'"),
        ({"action": "input_text"}, "'text'"),
        ({"action": "scroll", "direction": "Up"}, "'direction'"),
        ({"action": "scroll", "start_point": [1, 2]}, "'end_point'"),
        ({"action": "scroll", "start_point": [1, 2], "end_point": ["a", 2]}, "'end_point'"),
    ],
)
def test_from_dict_errors_name_the_field(d, field) -> None:
    with pytest.raises(ValueError, match=f"action_from_dict: .*{re.escape(field)}"):
        action_from_dict(d)


def test_from_dict_and_json_accept_trusted_forms_and_reject_garbage() -> None:
    assert action_from_dict({"action": "turn_back"}) == Action(T.TURN_AROUND)
    assert action_from_dict({"action": "click", "point": (np.int32(4), 5.5)}).point == (4.0, 5.5)
    rec = {"action": "scroll", "start_point": [1, 900], "end_point": [1, 100], "direction": "down"}
    assert action_from_dict(rec) == Action(T.SCROLL, point=(1, 900), end_point=(1, 100))
    with pytest.raises(ValueError, match="expected a dict"):
        action_from_dict([{"action": "stop"}])
    with pytest.raises(ValueError, match="not valid JSON"):
        action_from_json('{"action": "stop"')
    with pytest.raises(ValueError, match="not valid JSON"):
        action_from_json(None)


# ------------------------------------------------------------------------------------------ parse_response

CLICK = '[{"action": "click", "point": [10, 20]}]'


def F(name: str, text: str, status: ParseStatus) -> tuple[str, str, ParseStatus]:
    return name, text, status


def A(name: str, answer: str, status: ParseStatus) -> tuple[str, str, ParseStatus]:
    return name, wrap(answer), status


CASES = [
    # tags
    F("no tags", '[{"action": "stop"}]', NO_TAGS),
    F("unclosed think", '<think>x <answer>[{"action": "stop"}]</answer>', NO_TAGS),
    F("unclosed answer", '<think>x</think><answer>[{"action": "stop"}]', NO_TAGS),
    F("wrong order", '<answer>[{"action": "stop"}]</answer><think>x</think>', NO_TAGS),
    F("text between tags", '<think>x</think> so <answer>[{"action": "stop"}]</answer>', NO_TAGS),
    F("extra text around", "Sure! <think>x</think>  \n\t<answer>" + CLICK + "</answer> bye", OK),
    F("empty think", "<think></think><answer>" + CLICK + "</answer>", OK),
    F("unicode whitespace between", "<think>x</think>\u2003\t \r<answer>" + CLICK + "</answer>", OK),
    F("later close think", "<think>a</think> b </think> <answer>" + CLICK + "</answer>", OK),
    # JSON
    A("single quotes", "[{'action': 'click', 'point': [1, 2]}]", BAD_JSON),
    A("bare object", '{"action": "click", "point": [1, 2]}', OK),
    A("empty list", "[]", BAD_JSON),
    A("list of list", '[["action", "click"]]', BAD_JSON),
    A("first not dict", '[1, {"action": "stop"}]', BAD_JSON),
    A("truncated", '[{"action": "click", "point": [1, 2', BAD_JSON),
    A("trailing garbage", '[{"action": "stop"}] x', BAD_JSON),
    A("two lists", '[{"action": "stop"}][{"action": "stop"}]', BAD_JSON),
    A("NaN literal", '[{"action": "click", "point": [NaN, 2]}]', BAD_JSON),
    A("Infinity literal", '[{"action": "click", "point": [1, Infinity]}]', BAD_JSON),
    A("-Infinity literal", '[{"action": "click", "point": [-Infinity, 1]}]', BAD_JSON),
    A("empty answer", "", BAD_JSON),
    A("huge int literal", '[{"action": "click", "point": [' + "9" * 5000 + ", 1]}]", BAD_JSON),
    # fields
    A("missing action", '[{"point": [1, 2]}]', MISSING),
    A("null action", '[{"action": null}]', MISSING),
    A("unknown action", '[{"action": "fly"}]', UNKNOWN),
    A("upper-case action", '[{"action": "CLICK", "point": [1, 2]}]', UNKNOWN),
    A("non-str action", '[{"action": ["click"]}]', UNKNOWN),
    A("click no point", '[{"action": "click"}]', MISSING),
    A("point len 1", '[{"action": "click", "point": [1]}]', BADC),
    A("point len 3", '[{"action": "click", "point": [1, 2, 3]}]', BADC),
    A("point strings", '[{"action": "click", "point": ["1", "2"]}]', BADC),
    A("point string", '[{"action": "moveto", "point": "(1, 2)"}]', BADC),
    A("point bools", '[{"action": "long_press", "point": [true, 2]}]', BADC),
    A("point null", '[{"action": "click", "point": null}]', MISSING),
    A("point nested", '[{"action": "click", "point": [[1, 2], [3, 4]]}]', BADC),
    A("1e400", '[{"action": "click", "point": [1e400, 2]}]', BADC),
    A("-1e400", '[{"action": "click", "point": [1, -1e400]}]', BADC),
    A("10**400 int", '[{"action": "click", "point": [1' + "0" * 400 + ", 2]}]", BADC),
    A("input_text no text", '[{"action": "input_text", "point": [1, 2]}]', MISSING),
    A("input_text int text", '[{"action": "input_text", "text": 5}]', MISSING),
    A("input_text bad point", '[{"action": "input_text", "text": "a", "point": [1]}]', BADC),
    A("input_text null point", '[{"action": "input_text", "text": "a", "point": null}]', OK),
    A("scroll nothing", '[{"action": "scroll"}]', MISSING),
    A("scroll Up", '[{"action": "scroll", "direction": "UP"}]', MISSING),
    A("scroll dir int", '[{"action": "scroll", "direction": 1}]', MISSING),
    A("scroll one point", '[{"action": "scroll", "start_point": [1, 2]}]', MISSING),
    A("scroll bad point", '[{"action": "scroll", "start_point": [1, 2], "end_point": [1]}]', BADC),
    A("open_app no name", '[{"action": "open_app", "text": "Maps"}]', MISSING),
    A("extra keys ignored", '[{"action": "stop", "point": [1, 2], "why": "done"}]', OK),
    A("turn_back alias", '[{"action": "turn_back"}]', OK),
    A("unicode text", '[{"action": "input_text", "text": "日本語 😀 \\u00e9"}]', OK),
]


@pytest.mark.parametrize(("name", "text", "status"), CASES, ids=[c[0] for c in CASES])
def test_parse_status_cases(name: str, text: str, status: ParseStatus) -> None:
    r = parse_response(text)
    assert r.status is status, r
    assert (r.action is not None) == (status is OK)
    if status is not NO_TAGS:
        assert r.answer is not None and r.think is not None


def test_parse_values() -> None:
    r = parse_response(wrap(CLICK, "  I see it  "))
    assert r == ParsedResponse(OK, Action(T.CLICK, point=(10, 20)), "I see it", CLICK)
    assert parse_response(wrap('[{"action": "turn_back"}]')).action == Action(T.TURN_AROUND)
    u = parse_response(wrap('[{"action": "input_text", "text": "日本語 😀 \\u00e9"}]')).action
    assert u.text == "日本語 😀 é"
    sc = parse_response(
        wrap('[{"action": "scroll", "start_point": [100, 50], "end_point": [600, 60]}]')
    ).action
    assert sc == Action(T.SCROLL, point=(100, 50), end_point=(600, 60)) and sc.direction is Direction.LEFT
    both = '[{"action": "scroll", "start_point": [1, 900], "end_point": [1, 100], "direction": "up"}]'
    assert parse_response(wrap(both)).action.direction is Direction.UP  # explicit direction wins
    two = wrap(CLICK) + wrap('[{"action": "stop"}]')
    assert parse_response(two).action.type is T.CLICK  # the first answer block is used
    later = "<think>a</think> b </think> <answer>" + CLICK + "</answer>"
    assert parse_response(later).think == "a</think> b"  # as the public regex's lazy group


def _json_path(answer: str) -> Action | None:
    """The general decoder on the same answer (what parse_response does when no fast path applies)."""
    from navimaster_jax.actions.codec import _decode_element

    out = _decode_element(json.loads(answer)[0], False)
    return out if isinstance(out, Action) else None


@fast(400)
@given(
    st.sampled_from(["click", "long_press", "moveto"]),
    st.one_of(st.integers(-(10**17), 10**17), st.sampled_from([0, -1, 10**15 - 1, 10**15, -(10**15)])),
    st.integers(-5000, 5000),
    st.sampled_from(["{x}", "-0", "0{x}"]),
)
def test_canonical_fast_path_equals_json_path(name: str, x: int, y: int, xform: str) -> None:
    xs = xform.format(x=abs(x)) if xform != "{x}" else str(x)
    answer = f'[{{"action": "{name}", "point": [{xs}, {y}]}}]'
    r = parse_response(wrap(answer))
    try:
        want = _json_path(answer)
    except ValueError:  # "0123" is not JSON
        assert r.status is BAD_JSON
        return
    assert r.status is OK and same(r.action, want)
    assert all(type(v) is float for v in r.action.point)


@pytest.mark.parametrize("name", [*ACTION_NAMES.values(), "turn_back"])
def test_bare_fast_path_equals_json_path(name: str) -> None:
    answer = f'[{{"action": "{name}"}}]'
    r = parse_response(wrap(answer))
    try:
        want = _json_path(answer)
    except Exception:
        want = None
    assert r.action == want and (r.status is OK) == (want is not None)


@pytest.mark.parametrize("bad", [None, 5, b"<think>x</think><answer>[]</answer>", ["<think>"], 3.5])
def test_non_str_input_is_no_tags(bad) -> None:
    assert parse_response(bad) == ParsedResponse(NO_TAGS, None, None, None)


def test_bounded_inputs() -> None:
    deep = "[" * 100_000 + "]" * 100_000  # over the answer cap
    assert parse_response(wrap(deep)).status is BAD_JSON
    deep_in_cap = "[" * 30_000 + "]" * 30_000  # under the cap: json's RecursionError is caught
    assert 2 * 30_000 < MAX_ANSWER_CHARS
    assert parse_response(wrap(deep_in_cap)).status is BAD_JSON
    assert parse_response(wrap('[{"a": ' * 20_000 + "1" + "}" * 20_000 + "]")).status is BAD_JSON
    big = "x" * 5_000_000
    assert parse_response(big).status is NO_TAGS
    assert parse_response(wrap(CLICK, big)).status is OK
    r = parse_response(wrap(f'[{{"action": "input_text", "text": "{big}"}}]'))
    assert r.status is BAD_JSON and r.answer is None
    assert parse_response("<think>" + " </think>" * 200_000 + " nope").status is NO_TAGS


# The public regex, with the parser's INVISIBLE characters counted as space between the tags as well.
SPACE = rf"[\s{INVISIBLE}]*"
PUBLIC_TAGS = re.compile(rf"<think>(.*?)</think>{SPACE}<answer>(.*?)</answer>", re.DOTALL)
EDGES = re.compile(rf"^{SPACE}|{SPACE}$")
FRAGMENTS = [
    "<think>",
    "</think>",
    "<answer>",
    "</answer>",
    " ",
    "\n",
    "\u2003",
    "\u200b",
    "\ufeff",
    "a",
    "[",
    "{",
]
FRAGMENTS += ["<", "think>"]


@pytest.mark.slow
@fast(1500)
@given(st.lists(st.sampled_from(FRAGMENTS), max_size=14))
def test_tag_spans_match_the_public_regex(parts: list[str]) -> None:
    text = "".join(parts)
    m = PUBLIC_TAGS.search(text)
    r = parse_response(text)
    if m is None:
        assert r.status is NO_TAGS
    else:
        assert r.status is not NO_TAGS
        assert r.think == m.group(1).strip()
        assert r.answer in (m.group(2).strip(), EDGES.sub("", m.group(2)))  # invisibles at the edges go too


# ------------------------------------------------------------------------------------------ fuzz


def check_never_raises(text) -> None:
    r = parse_response(text)
    assert isinstance(r.status, ParseStatus)
    assert (r.action is None) == (r.status is not OK)
    if r.action is not None:
        assert isinstance(r.action, Action)
        for p in (r.action.point, r.action.end_point):
            assert p is None or all(type(v) is float and math.isfinite(v) for v in p)


@pytest.mark.slow
@fast(3000)
@given(st.text(max_size=80))
def test_fuzz_text(text: str) -> None:
    check_never_raises(text)
    check_never_raises("<think>" + text + "</think><answer>" + text + "</answer>")


@pytest.mark.slow
@fast(1500)
@given(actions(), st.data())
def test_fuzz_structured_mutations(a: Action, data) -> None:
    text = wrap(a.to_answer())
    cut = data.draw(st.integers(0, len(text)))
    check_never_raises(text[:cut])
    i = data.draw(st.integers(0, len(text)))
    check_never_raises(text[:i] + data.draw(st.text(max_size=3)) + text[i:])
    check_never_raises(text[:i] + text[i + 1 :])


def test_fuzz_seeded_mutations() -> None:
    rng = random.Random(1234)
    alphabet = [*'[]{}",:.-+eE0123456789 \n\tabcdefghijklmnopqrstuvwxyz_<>/\\', "NaN", "true", "null", "é"]
    seeds = [wrap(a.to_answer()) for a in _examples()]
    n_ok = 0
    for _ in range(10_000):
        s = list(rng.choice(seeds))
        for _ in range(rng.randint(1, 4)):
            op, i = rng.random(), rng.randrange(len(s) + 1)
            if op < 0.4:
                s.insert(i, rng.choice(alphabet))
            elif op < 0.8 and s:
                del s[min(i, len(s) - 1)]
            else:
                s = s[:i]
        text = "".join(s)
        check_never_raises(text)
        n_ok += parse_response(text).status is OK
    assert 0 < n_ok < 10_000  # the mutations reach both outcomes


def _examples() -> list[Action]:
    return [
        Action(T.CLICK, point=(10, 20)),
        Action(T.MOVETO, point=(1.5, 300)),
        Action(T.INPUT_TEXT, text="hello world", point=(3, 4)),
        Action(T.SCROLL, point=(5, 900), end_point=(5, 100)),
        Action(T.SCROLL, direction=Direction.LEFT),
        Action(T.OPEN_APP, text="Maps"),
        Action(T.TURN_LEFT),
    ]


# ------------------------------------------------------------------------------------------ scroll rule, F1


@pytest.mark.parametrize(
    ("start", "end", "direction"),
    [
        ((500, 1500), (500, 500), Direction.DOWN),  # finger up → content down
        ((500, 500), (500, 1500), Direction.UP),
        ((900, 500), (100, 500), Direction.RIGHT),  # finger left → content right
        ((100, 500), (900, 500), Direction.LEFT),
        ((100, 100), (150, 40), Direction.DOWN),  # vertical dominant
        ((100, 100), (30, 150), Direction.RIGHT),  # horizontal dominant
        ((0, 0), (10, -10), Direction.DOWN),  # tie → vertical
        ((7, 7), (7, 7), Direction.NONE),
    ],
)
def test_direction_from_swipe(start, end, direction) -> None:
    assert direction_from_swipe(start, end) is direction


def _slow_f1(pred: str, gt: str) -> float:
    p, g = set(pred.lower().split()), set(gt.lower().split())
    common = sum(1 for w in p if w in g)
    if not p or not g or not common:
        return 0.0
    prec, rec = common / len(p), common / len(g)
    return 2 * prec * rec / (prec + rec)


def test_token_f1_and_matching() -> None:
    assert token_f1("", "") == 0.0 and token_f1("a", "") == 0.0 and token_f1("  ", "a") == 0.0
    assert token_f1("a a b", "b a") == 1.0  # sets: duplicates count once
    assert token_f1("Hello World", "hello world") == 1.0
    assert token_f1("a b c", "a b d") == pytest.approx(2 / 3)
    assert token_f1("a b", "a b c d") == pytest.approx(2 * 1 * 0.5 / 1.5)
    assert token_f1("hello,", "hello") == 0.0  # punctuation stays on the token
    assert text_matches("", "") and text_matches(" hi ", "hi") and text_matches("HI", "hi")
    assert not text_matches("a b", "a c")  # F1 exactly 0.5 is not > 0.5
    assert text_matches("a b c", "a b d")
    assert app_matches(" Maps", "maps ") and app_matches("STRASSE", "straße")
    assert not app_matches("Google Maps", "Maps")


@fast(300)
@given(st.text(alphabet="abAB c\t", max_size=12), st.text(alphabet="abAB c\t", max_size=12))
def test_token_f1_matches_slow_formula(a: str, b: str) -> None:
    assert token_f1(a, b) == pytest.approx(_slow_f1(a, b))
    assert token_f1(a, b) == pytest.approx(token_f1(b, a))


# ------------------------------------------------------------------------------------------ encode_batch


def _ref_depth(depth, p, w, h) -> float:
    if depth is None or p is None or not (0 <= p[0] < w and 0 <= p[1] < h):
        return 0.0
    return float(depth[math.floor(p[1]), math.floor(p[0])])


def reference_encode(parsed, targets, B, G) -> dict[str, np.ndarray]:
    """Slow, obvious per-element encoder the fast one must agree with."""
    out = {f: None for f in RewardInputs._fields}
    z = lambda *s, dt=np.float32: np.zeros(s, dt)  # noqa: E731
    out.update(
        valid=z(B, G, dt=bool), format_ok=z(B, G, dt=bool), pred_type=np.full((B, G), -1, np.int32),
        pred_point=z(B, G, 2), pred_end=z(B, G, 2), pred_has_point=z(B, G, dt=bool),
        pred_has_end=z(B, G, dt=bool), pred_direction=z(B, G, dt=np.int32), pred_text_match=z(B, G, dt=bool),
        pred_depth=z(B, G), pred_end_depth=z(B, G), prompt_valid=z(B, dt=bool),
        gt_type=np.full((B,), -1, np.int32), gt_point=z(B, 2), gt_end=z(B, 2), gt_has_point=z(B, dt=bool),
        gt_has_end=z(B, dt=bool), gt_direction=z(B, dt=np.int32), gt_depth=z(B), gt_end_depth=z(B),
        gt_box=z(B, 4), gt_has_box=z(B, dt=bool), image_size=z(B, 2), domain=z(B, dt=np.int32),
    )  # fmt: skip
    for b, (group, tg) in enumerate(zip(parsed, targets)):
        gt, (w, h) = tg.action, tg.image_size
        out["prompt_valid"][b] = True
        out["gt_type"][b] = int(gt.type)
        out["image_size"][b] = (w, h)
        out["domain"][b] = int(tg.domain)
        d = gt.direction
        if gt.type is T.SCROLL and d is Direction.NONE and gt.point is not None:
            d = direction_from_swipe(gt.point, gt.end_point)
        out["gt_direction"][b] = int(d)
        if gt.point is not None:
            out["gt_has_point"][b], out["gt_point"][b] = True, gt.point
        if gt.end_point is not None:
            out["gt_has_end"][b], out["gt_end"][b] = True, gt.end_point
        out["gt_depth"][b] = _ref_depth(tg.depth, gt.point, w, h)
        out["gt_end_depth"][b] = _ref_depth(tg.depth, gt.end_point, w, h)
        if tg.box is not None:
            out["gt_has_box"][b], out["gt_box"][b] = True, tg.box
        for g, r in enumerate(group):
            out["valid"][b, g] = True
            if r.status is not OK:
                continue
            a = r.action
            out["format_ok"][b, g] = True
            out["pred_type"][b, g] = int(a.type)
            out["pred_direction"][b, g] = int(a.direction)
            if a.point is not None:
                out["pred_has_point"][b, g], out["pred_point"][b, g] = True, a.point
            if a.end_point is not None:
                out["pred_has_end"][b, g], out["pred_end"][b, g] = True, a.end_point
            out["pred_depth"][b, g] = _ref_depth(tg.depth, a.point, w, h)
            out["pred_end_depth"][b, g] = _ref_depth(tg.depth, a.end_point, w, h)
            if a.type is gt.type is T.INPUT_TEXT:
                out["pred_text_match"][b, g] = text_matches(a.text, gt.text)
            if a.type is gt.type is T.OPEN_APP:
                out["pred_text_match"][b, g] = app_matches(a.text, gt.text)
    return out


W_, H_ = 6, 4
grid = st.one_of(st.integers(-2, 8), st.sampled_from([0.0, 5.999, 6.0, 3.999, 4.0, -0.001, 2.5]))
small_pt = st.tuples(grid, grid)
small_text = st.sampled_from(["a b", "a b c", "A B", "maps", "Maps ", "x"])


@st.composite
def small_actions(draw) -> Action:
    t = draw(st.sampled_from([T.CLICK, T.MOVETO, T.INPUT_TEXT, T.SCROLL, T.OPEN_APP, T.STOP]))
    if t in (T.CLICK, T.MOVETO):
        return Action(t, point=draw(small_pt))
    if t is T.INPUT_TEXT:
        return Action(t, text=draw(small_text), point=draw(st.none() | small_pt))
    if t is T.OPEN_APP:
        return Action(t, text=draw(small_text))
    if t is T.SCROLL:
        if draw(st.booleans()):
            return Action(t, direction=draw(st.sampled_from(list(Direction)[1:])))
        return Action(t, point=draw(small_pt), end_point=draw(small_pt))
    return Action(t)


responses = st.one_of(
    small_actions().map(lambda a: ParsedResponse(OK, a, "", a.to_answer())),
    st.sampled_from([NO_TAGS, BAD_JSON, BADC]).map(lambda s: ParsedResponse(s, None, None, None)),
)
DEPTH = np.arange(W_ * H_, dtype=np.float32).reshape(H_, W_) + 0.5


@st.composite
def batches(draw):
    n = draw(st.integers(0, 4))
    targets = [
        RewardTarget(draw(small_actions()), (W_, H_), d, DEPTH if d is Domain.EMBODIED else None)
        for d in draw(st.lists(st.sampled_from(list(Domain)), min_size=n, max_size=n))
    ]
    parsed = [draw(st.lists(responses, max_size=4)) for _ in range(n)]
    return parsed, targets, draw(st.integers(0, 2)), draw(st.integers(0, 2))


@pytest.mark.slow
@fast(300)
@given(batches())
def test_encode_batch_matches_reference(batch) -> None:
    parsed, targets, extra_b, extra_g = batch
    G = max((len(g) for g in parsed), default=0) + extra_g
    B = len(targets) + extra_b
    got = encode_batch(parsed, targets, batch_size=B, group_size=G)
    want = reference_encode(parsed, targets, B, G)
    for f in RewardInputs._fields:
        x = getattr(got, f)
        assert x.dtype == want[f].dtype and x.shape == want[f].shape, f
        np.testing.assert_array_equal(x, want[f], err_msg=f)


def test_encode_batch_shapes_dtypes_and_depth_boundaries() -> None:
    gt = Action(T.MOVETO, point=(5.9, 3.9))  # last pixel → depth[3, 5]
    tg = RewardTarget(gt, (6, 4), Domain.EMBODIED, DEPTH)
    preds = [Action(T.MOVETO, point=p) for p in [(0, 0), (6.0, 1), (1, 4.0), (-0.5, 1), (2.7, 1.2)]]
    parsed = [[ParsedResponse(OK, a, "", "") for a in preds] + [ParsedResponse(BAD_JSON, None, "", "")]]
    ri = encode_batch(parsed, [tg], batch_size=3, group_size=8)
    b, i, f = np.dtype(bool), np.dtype(np.int32), np.dtype(np.float32)
    want = dict(
        valid=b, format_ok=b, pred_type=i, pred_point=f, pred_end=f, pred_has_point=b, pred_has_end=b,
        pred_direction=i, pred_text_match=b, pred_depth=f, pred_end_depth=f, prompt_valid=b, gt_type=i,
        gt_point=f, gt_end=f, gt_has_point=b, gt_has_end=b, gt_direction=i, gt_depth=f, gt_end_depth=f,
        gt_box=f, gt_has_box=b, image_size=f, domain=i,
    )  # fmt: skip
    assert set(want) == set(RewardInputs._fields)
    for name in RewardInputs._fields:
        x = getattr(ri, name)
        shape = (3, 8) if name.startswith(("pred_", "valid", "format")) else (3,)
        if name in ("pred_point", "pred_end", "gt_point", "gt_end", "image_size"):
            shape += (2,)
        shape += (4,) if name == "gt_box" else ()
        assert x.dtype == want[name] and x.shape == shape, name
    assert ri.pred_depth[0, :6].tolist() == [0.5, 0.0, 0.0, 0.0, DEPTH[1, 2], 0.0]  # x = W, y = H outside
    assert ri.gt_depth.tolist() == [DEPTH[3, 5], 0.0, 0.0]
    assert ri.valid[0].tolist() == [True] * 6 + [False] * 2 and not ri.valid[1:].any()
    assert ri.pred_type[0].tolist() == [8] * 5 + [-1] * 3 and (ri.pred_type[1:] == -1).all()
    assert ri.gt_type.tolist() == [8, -1, -1] and ri.prompt_valid.tolist() == [True, False, False]
    assert ri.image_size[0].tolist() == [6.0, 4.0] and ri.domain[0] == 1
    assert not ri.format_ok[0, 5] and ri.pred_point[0, 5].tolist() == [0.0, 0.0]


def test_encode_gt_direction_and_text_match() -> None:
    # A hand-built GT scroll with points but no direction (bypassing Action's own derivation).
    gt = Action(T.SCROLL, point=(5, 900), end_point=(5, 100))
    object.__setattr__(gt, "direction", Direction.NONE)
    texts = [
        wrap('[{"action": "scroll", "direction": "down"}]'),
        wrap('[{"action": "scroll", "start_point": [0, 0], "end_point": [90, 10]}]'),
    ]
    ri, parsed = encode_responses([texts], [RewardTarget(gt, (1080, 2400), Domain.GUI)])
    assert ri.gt_direction.tolist() == [Direction.DOWN]
    assert ri.pred_direction.tolist() == [[Direction.DOWN, Direction.LEFT]]
    assert ri.pred_has_end.tolist() == [[False, True]] and ri.gt_has_end.tolist() == [True]
    assert [r.status for r in parsed[0]] == [OK, OK]
    tg = RewardTarget(Action(T.INPUT_TEXT, text="hello world"), (100, 100), Domain.GUI)
    texts = [
        wrap('[{"action": "input_text", "text": "Hello  World"}]'),
        wrap('[{"action": "input_text", "text": "hello"}]'),  # F1 = 2/3
        wrap('[{"action": "input_text", "text": "goodbye"}]'),
        wrap('[{"action": "open_app", "app_name": "hello world"}]'),  # type differs from GT
    ]
    ri, _ = encode_responses([texts], [tg], group_size=5)
    assert ri.pred_text_match.tolist() == [[True, True, False, False, False]]
    tg = RewardTarget(Action(T.OPEN_APP, text="Maps"), (100, 100), Domain.GUI)
    ri, _ = encode_responses([[wrap('[{"action": "open_app", "app_name": " maps"}]')]], [tg])
    assert ri.pred_text_match.tolist() == [[True]]


def test_encode_batch_bad_arguments() -> None:
    tg = RewardTarget(Action(T.STOP), (10, 10), Domain.EMBODIED, None)
    one = [[parse_response(wrap('[{"action": "stop"}]'))] * 3]
    with pytest.raises(ValueError, match="len\\(parsed\\)=1 != len\\(targets\\)=2"):
        encode_batch(one, [tg, tg])
    with pytest.raises(ValueError, match="batch_size=0"):
        encode_batch(one, [tg], batch_size=0)
    with pytest.raises(ValueError, match="group_size=2 < longest group 3"):
        encode_batch(one, [tg], group_size=2)
    with pytest.raises(ValueError, match=r"targets\[0\]\.depth must be an \(H, W\)=\(10, 10\)"):
        encode_batch(one, [tg._replace(depth=np.zeros((10, 11), np.float32))])
    with pytest.raises(ValueError, match=r"targets\[0\]\.image_size"):
        encode_batch(one, [tg._replace(image_size=(0, 10))])
    with pytest.raises(ValueError, match=r"targets\[0\]\.image_size"):
        encode_batch(one, [tg._replace(image_size="big")])
    with pytest.raises(ValueError, match=r"targets\[0\]\.action"):
        encode_batch(one, [tg._replace(action={"action": "stop"})])
    with pytest.raises(ValueError, match=r"targets\[0\] must be a RewardTarget"):
        encode_batch(one, [(Action(T.STOP), (10, 10), Domain.GUI, None)])
    empty = encode_batch([], [])
    assert empty.valid.shape == (0, 0) and empty.gt_type.shape == (0,)


def test_encode_responses_mixed_names() -> None:
    names = {n for n in ACTION_NAMES.values()}
    assert "turn_around" in names and len(names) == len(T)
    tg = RewardTarget(Action(T.CLICK, point=(1, 1)), (10, 10), Domain.GUI)
    ri, parsed = encode_responses([["junk", wrap(CLICK)], []], [tg, tg], batch_size=2)
    assert ri.valid.tolist() == [[True, True], [False, False]]
    assert ri.format_ok.tolist() == [[False, True], [False, False]]
    assert json.loads(parsed[0][1].answer)[0]["point"] == [10, 20]


def test_public_names() -> None:
    import navimaster_jax.actions as actions_mod
    import navimaster_jax.rewards as rewards_mod

    for mod in (actions_mod, rewards_mod):
        assert all(hasattr(mod, n) for n in mod.__all__)
    for n in ("Action", "ParseStatus", "parse_response", "action_from_dict", "to_original_frame"):
        assert n in actions_mod.__all__
    for n in ("RewardInputs", "RewardTarget", "encode_batch", "encode_responses", "compute_rewards"):
        assert n in rewards_mod.__all__ and n not in actions_mod.__all__


def _imported(path: Path) -> set[str]:
    """Every module `path` imports, at any depth (function bodies and TYPE_CHECKING blocks included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path.name}: relative import"
            out.add(node.module)
    return out


def test_layering_of_actions_and_rewards() -> None:
    pkg = Path(__file__).resolve().parents[1] / "navimaster_jax"
    ours = {  # module → the project modules it may import (a DAG: no cycles)
        "actions/space.py": set(),
        "actions/codec.py": {"navimaster_jax.actions.space"},
        "actions/parser.py": {"navimaster_jax.actions.space", "navimaster_jax.actions.codec"},
        "actions/__init__.py": {f"navimaster_jax.actions.{m}" for m in ("space", "codec", "parser")},
        "rewards/kernel.py": {
            "navimaster_jax.actions.space",
            "navimaster_jax.schema",
        },  # the finite-number check
        "rewards/inputs.py": {
            "navimaster_jax.actions",
            "navimaster_jax.rewards.kernel",
            "navimaster_jax.text_match",
        },
        "rewards/metrics.py": {"navimaster_jax.actions.space", "navimaster_jax.rewards.kernel"},
        "rewards/variants.py": {"navimaster_jax.rewards.kernel"},  # registers into kernel.VARIANTS
        # the public code's reward on the text: registers into kernel.TEXT_VARIANTS
        "rewards/release.py": {
            "navimaster_jax.actions.space",
            "navimaster_jax.rewards.inputs",
            "navimaster_jax.rewards.kernel",
        },
        "rewards/__init__.py": {
            f"navimaster_jax.rewards.{m}" for m in ("kernel", "inputs", "metrics", "variants", "release")
        },
    }
    assert {str(p.relative_to(pkg)) for p in (pkg / "actions").glob("*.py")} | {
        str(p.relative_to(pkg)) for p in (pkg / "rewards").glob("*.py")
    } == set(ours)
    for rel, allowed in ours.items():
        got = _imported(pkg / rel)
        project = {m for m in got if m.split(".")[0] == "navimaster_jax"}
        assert project <= allowed, (rel, project - allowed)
        if rel == "rewards/kernel.py":  # the kernel: jax, numpy, the action enums (and schema's number check)
            other = {m.split(".")[0] for m in got - project} - set(sys.stdlib_module_names) - {"__future__"}
            assert other <= {"jax", "numpy"}, other


# ------------------------------------------------------------------------------------------ frame mapping


def test_frame_mapping_hand_computed() -> None:
    s = (0.5, 0.3)
    m = to_model_frame(Action(T.CLICK, point=(108, 354)), s)
    assert m == Action(T.CLICK, point=(54, 106))  # 354 · 0.3 = 106.2 → 106
    assert m.to_answer() == '[{"action": "click", "point": [54, 106]}]'  # the prompts' integer form
    o = to_original_frame(m, s)
    assert o.type is T.CLICK and o.point == pytest.approx((108, 106 / 0.3))
    assert to_model_frame(Action(T.MOVETO, point=(640.4, 10.0)), (1.0, 1.0)).point == (640.0, 10.0)
    assert to_model_frame(Action(T.INPUT_TEXT, text="hi", point=(14, 20)), s) == Action(
        T.INPUT_TEXT, text="hi", point=(7, 6)
    )
    sc = to_model_frame(Action(T.SCROLL, point=(100, 900), end_point=(100, 300)), s)  # finger up: DOWN
    assert sc == Action(T.SCROLL, point=(50, 270), end_point=(50, 90)) and sc.direction is Direction.DOWN
    back = to_original_frame(sc, s)
    assert back.point == pytest.approx((100, 900)) and back.end_point == pytest.approx((100, 300))
    assert back.direction is Direction.DOWN
    for a in (
        Action(T.STOP),
        Action(T.SCROLL, direction=Direction.LEFT),
        Action(T.OPEN_APP, text="Maps"),
        Action(T.INPUT_TEXT, text="hi"),
    ):
        assert to_model_frame(a, s) is a and to_original_frame(a, s) is a
    c = Action(T.CLICK, point=(1.5, 2.5))
    assert to_original_frame(c, (1.0, 1.0)) is c and to_original_frame(c, (1, 1)) is c


def test_frame_mapping_keeps_the_scroll_direction() -> None:
    # The finger moves 40 px right and 30 px up: x dominates → LEFT. Halving x makes y dominate (DOWN).
    a = Action(T.SCROLL, point=(100, 500), end_point=(140, 470))
    assert a.direction is Direction.LEFT
    m = to_model_frame(a, (0.5, 1.0))
    assert m.point == (50.0, 500.0) and m.end_point == (70.0, 470.0)
    assert direction_from_swipe(m.point, m.end_point) is Direction.DOWN and m.direction is Direction.LEFT
    assert m.to_dict()["direction"] == "left"  # written out, since the points now imply another direction
    assert parse_response(wrap(m.to_answer())).action == m
    assert to_original_frame(m, (0.5, 1.0)) == a
    # A model answer the other way round: DOWN in the model frame stays DOWN in the original frame.
    answer = '[{"action": "scroll", "start_point": [50, 500], "end_point": [70, 470]}]'
    p = parse_response(wrap(answer)).action
    o = to_original_frame(p, (0.5, 1.0))
    assert o.point == (100, 500) and o.end_point == (140, 470) and o.direction is Direction.DOWN
    # Rounding can collapse a short swipe to no motion; the direction is kept.
    z = to_model_frame(Action(T.SCROLL, point=(10, 10), end_point=(10.8, 10)), (0.5, 0.5))
    assert z.point == z.end_point == (5.0, 5.0) and z.direction is Direction.LEFT


frame_coord = st.one_of(st.integers(-5000, 5000), st.floats(-5000, 5000))
frame_scale = st.tuples(st.floats(0.05, 4.0), st.floats(0.05, 4.0))


@st.composite
def frame_actions(draw, coord=frame_coord) -> Action:
    """Any action, with coordinates of image size (so scaling stays finite); a scroll's direction may
    disagree with its points."""
    a = draw(actions())

    def pt(p):
        return None if p is None else draw(st.tuples(coord, coord))

    return Action(a.type, pt(a.point), pt(a.end_point), a.direction, a.text)


@fast(300)
@given(frame_actions(), frame_scale)
def test_frame_mapping_round_trip(a: Action, s: tuple[float, float]) -> None:
    m = to_model_frame(a, s)
    back = to_original_frame(m, s)
    for b in (m, back):
        assert (b.type, b.direction, b.text) == (a.type, a.direction, a.text)
    if a.point is None:
        assert m is a and back is a
        return
    assert parse_response(wrap(m.to_answer())).action == m  # integer pixels: the prompts' answer format
    for p, q in ((a.point, back.point), (a.end_point, back.end_point)):
        assert (p is None) == (q is None)
        for i in range(2 if p is not None else 0):
            assert abs(q[i] - p[i]) <= 0.5 / s[i] + 1e-9 * max(1.0, abs(p[i]))  # within the rounding


@fast(200)
@given(frame_actions(coord=st.integers(-5000, 5000)), frame_scale)
def test_frame_mapping_of_integer_answers_is_exact(a: Action, s: tuple[float, float]) -> None:
    assert to_model_frame(to_original_frame(a, s), s) == a


@pytest.mark.parametrize(
    "scale",
    [(0, 1), (1, -2), (math.nan, 1), (1, math.inf), (True, 1), ("1", 1), (1,), 2.0, None, (10**400, 1)],
)
def test_frame_mapping_rejects_a_bad_scale(scale) -> None:
    for fn in (to_model_frame, to_original_frame):
        for a in (Action(T.CLICK, point=(1, 2)), Action(T.STOP)):
            with pytest.raises(ValueError, match=f"{fn.__name__}: scale_xy"):
                fn(a, scale)


def test_frame_mapping_errors() -> None:
    with pytest.raises(ValueError, match="to_model_frame: action must be an Action"):
        to_model_frame({"action": "stop"}, (1.0, 1.0))
    with pytest.raises(ValueError, match="to_original_frame: action must be an Action"):
        to_original_frame(None, (1.0, 1.0))
    with pytest.raises(ValueError, match=r"to_model_frame: point .* not finite"):
        to_model_frame(Action(T.CLICK, point=(1e308, 0)), (10.0, 1.0))
    with pytest.raises(ValueError, match=r"to_original_frame: Action\.end_point must be finite"):
        to_original_frame(Action(T.SCROLL, point=(0, 0), end_point=(0, 1e308)), (1.0, 0.1))
