"""Model response → ParsedResponse(status, action, think, answer). Never raises: a malformed response is a
status, not an error.

The hot path of the reward, so it is written for speed: str.find for the tags; answers printed exactly as
the prompts' examples (integer points, argument-free actions) skip JSON, others take one C-scanner call and
the codec's lenient element decoder; Action's constructor checks are not repeated.
"""

from __future__ import annotations

import enum
import json
import re
from collections.abc import Callable
from typing import Any, NamedTuple

from navimaster_jax.actions.codec import _BARE_ACTIONS, _NAME_TO_TYPE, DecodeFailure, _decode_element
from navimaster_jax.actions.space import Action, Direction, to_original_frame

__all__ = [
    "MAX_ANSWER_CHARS",
    "PARSERS",
    "ParseStatus",
    "ParsedResponse",
    "in_original_frame",
    "parse_response",
    "register_parser",
]

#: Longest `<answer>` content we hand to json (characters); longer answers are BAD_JSON without decoding.
MAX_ANSWER_CHARS = 64 * 1024


class ParseStatus(enum.IntEnum):
    """Outcome of parsing a model response; only OK earns the format reward."""

    OK = 0
    NO_TAGS = 1
    BAD_JSON = 2
    UNKNOWN_ACTION = 3
    MISSING_FIELD = 4
    BAD_COORDINATE = 5


class ParsedResponse(NamedTuple):
    """A parsed model response.

    Attributes:
      status: ParseStatus.OK, or why the response earns no format reward.
      action: the action when status is OK, else None.
      think: the stripped `<think>` content when the tags were found, else None.
      answer: the stripped `<answer>` content when the tags were found (None for NO_TAGS and for answers
        over MAX_ANSWER_CHARS).
    """

    status: ParseStatus
    action: Action | None
    think: str | None
    answer: str | None


class _Constant(ValueError):
    """NaN / Infinity / -Infinity literal: not strict JSON (RFC 8259)."""


def _refuse_constant(name: str) -> Any:
    raise _Constant(name)


# One decoder for all calls: json.loads(s, parse_constant=...) would build a new JSONDecoder every call.
_DECODER = json.JSONDecoder(parse_constant=_refuse_constant)
# The C scanner directly: raw_decode only wraps it (StopIteration → JSONDecodeError) at ~40% extra cost.
_scan_once = _DECODER.scan_once
# NamedTuple.__new__ is a Python-level wrapper; tuple.__new__ builds the same object in half the time.
_tuple_new = tuple.__new__
_ANSWER_OPEN = re.compile(r"\s*<answer>")  # matched at one position only; \s as in the public reward
_NO_TAGS = ParsedResponse(ParseStatus.NO_TAGS, None, None, None)
_OK, _NONE, _new = ParseStatus.OK, Direction.NONE, object.__new__
# The codec's failure kinds → the statuses of the same name, indexed by value (a tuple index is C-level;
# an Enum's __hash__ is Python).
_FAILURE_STATUS = tuple(ParseStatus[DecodeFailure(i).name] for i in range(len(DecodeFailure)))

# Fast paths for the prompts' canonical answers, exactly as the examples print them; each gives the same
# result as the JSON path (tested), at about half the cost. Argument-free answers are looked up whole.
_BARE_ANSWERS: dict[str, Action] = {
    f'[{{"action": "{n}"}}]': a for n, t in _NAME_TO_TYPE.items() if (a := _BARE_ACTIONS.get(t)) is not None
}
# click / long_press / moveto with integer pixels. No leading zeros and no "-0" (JSON's int 0 has no sign),
# at most 15 digits, so float(digits) equals float(int(digits)) exactly.
_CANONICAL_INT = r"(0|-?[1-9][0-9]{0,14})"
_CANONICAL_POINT = re.compile(
    r'\[\{"action": "(click|long_press|moveto)", "point": \['
    + _CANONICAL_INT
    + ", "
    + _CANONICAL_INT
    + r"\]\}\]"
)


def parse_response(text: str) -> ParsedResponse:
    """Parses `<think>…</think> <answer>[{JSON}]</answer>` into an Action. Never raises.

    Tags: the first `<think>`, then the first `</think>` after it that is followed (whitespace allowed) by
    `<answer>`, then the first `</answer>` — the same span as the public reward's
    `re.search(r"<think>(.*?)</think>\\s*<answer>(.*?)</answer>", re.DOTALL)`. Text around is ignored; a
    second answer block is ignored. Missing or unclosed tags, or a non-str input → NO_TAGS.

    Answer (stripped): strict JSON, at most MAX_ANSWER_CHARS characters, a non-empty list whose first element
    is an object; otherwise BAD_JSON. NaN/Infinity literals are not strict JSON → BAD_JSON; numbers that
    overflow to infinity (1e400) → BAD_COORDINATE. Too-deep nesting → BAD_JSON.

    Element: `action` absent → MISSING_FIELD; not exactly one of the lower-case vocabulary names (or
    `turn_back`, read as turn_around) → UNKNOWN_ACTION ("CLICK" is unknown). Per type:
      * click / long_press / moveto: `point` = [x, y] of finite numbers (not bools, not strings);
      * input_text: `text` string, optional `point` (null counts as absent);
      * scroll: `direction` ∈ up/down/left/right, or both `start_point` and `end_point` (direction then
        derived by `direction_from_swipe`; an explicit direction wins when both are given);
      * open_app: `app_name` string; every other type needs nothing.
    A required argument absent, or of the wrong kind for a non-coordinate (text not a string, unknown
    direction) → MISSING_FIELD; a coordinate that is not a pair of finite numbers → BAD_COORDINATE.
    Extra keys are ignored.

    Args:
      text: the decoded model response.

    Returns:
      ParsedResponse; `action` is None unless status is OK.
    """
    if type(text) is not str:
        return _NO_TAGS
    t0 = text.find("<think>")
    if t0 < 0:
        return _NO_TAGS
    e = text.find("</think>", t0 + 7)
    while e >= 0:
        # Fast paths for the usual "</think><answer>" and "</think>\n<answer>"; the regex handles the rest.
        if text.startswith("<answer>", e + 8):
            a = e + 16
            break
        if text.startswith("<answer>", e + 9) and text[e + 8].isspace():
            a = e + 17
            break
        m = _ANSWER_OPEN.match(text, e + 8)
        if m is not None:
            a = m.end()
            break
        e = text.find("</think>", e + 8)  # "</think>" cannot overlap itself
    else:
        return _NO_TAGS
    close = text.find("</answer>", a)
    if close < 0:
        return _NO_TAGS
    think = text[t0 + 7 : e].strip()
    if close - a > MAX_ANSWER_CHARS:
        return ParsedResponse(ParseStatus.BAD_JSON, None, think, None)
    answer = text[a:close].strip()
    # A JSON list starts with "[" and ends with "]": reject the rest before json raises (~1.5 µs per raise).
    if answer[:1] != "[" or answer[-1:] != "]":
        return _tuple_new(ParsedResponse, (ParseStatus.BAD_JSON, None, think, answer))
    bare = _BARE_ANSWERS.get(answer)
    if bare is not None:
        return _tuple_new(ParsedResponse, (_OK, bare, think, answer))
    m = _CANONICAL_POINT.fullmatch(answer)
    if m is not None:
        name, x, y = m.groups()
        act = _new(Action)
        ad = act.__dict__
        ad["type"] = _NAME_TO_TYPE[name]
        ad["point"] = (float(x), float(y))
        ad["end_point"] = None
        ad["direction"] = _NONE
        ad["text"] = None
        return _tuple_new(ParsedResponse, (_OK, act, think, answer))
    try:
        obj, end = _scan_once(answer, 0)
    except (StopIteration, ValueError, RecursionError):  # ValueError includes _Constant, the digits limit
        return _tuple_new(ParsedResponse, (ParseStatus.BAD_JSON, None, think, answer))
    if end != len(answer) or type(obj) is not list or not obj or type(obj[0]) is not dict:
        return _tuple_new(ParsedResponse, (ParseStatus.BAD_JSON, None, think, answer))
    out = _decode_element(obj[0], False)
    if type(out) is Action:
        return _tuple_new(ParsedResponse, (_OK, out, think, answer))
    return _tuple_new(ParsedResponse, (_FAILURE_STATUS[out[0]], None, think, answer))


def in_original_frame(parsed: ParsedResponse, scale_xy: tuple[float, float]) -> ParsedResponse:
    """The parsed answer with its action's points mapped from the answer's frame (x_answer = sx · x_original)
    back to the original frame (`space.to_original_frame`), the one path from a model answer to an
    original-frame action. A point that does not map to finite pixels (an answer like 1e308 in a frame
    scaled by 0.1) makes the answer BAD_COORDINATE instead of raising."""
    if parsed.action is None:
        return parsed
    try:
        return parsed._replace(action=to_original_frame(parsed.action, scale_xy))
    except ValueError:
        return parsed._replace(status=ParseStatus.BAD_COORDINATE, action=None)


#: Response parsers by name (config.rollout.parser); tests register stand-ins with `register_parser`.
PARSERS: dict[str, Callable[[str], ParsedResponse]] = {"answer": parse_response}


def register_parser(name: str, fn: Callable[[str], ParsedResponse]) -> Callable[[str], ParsedResponse]:
    """Adds a parser under `name` (a name already taken by another function is refused)."""
    if PARSERS.get(name, fn) is not fn:
        raise ValueError(f"a different parser is already registered as {name!r}")
    PARSERS[name] = fn
    return fn
