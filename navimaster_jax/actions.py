"""The unified action space of GUI and embodied navigation (paper appendix D, plus AndroidControl's
open_app and wait), response parsing, and host-side encoding into fixed-shape arrays for the reward kernel.

Conventions every loader and simulator converts to:
  * Coordinates are pixels of the image the action refers to, x to the right, y down.
  * Scroll `direction` is the CONTENT direction (AndroidControl / AndroidWorld / the NaviMaster evaluator):
    `down` reveals content further down, i.e. the finger moves UP (start_y > end_y). GUI-Odyssey names the
    finger direction and is flipped in its loader.

Three parts, one vocabulary:
  * `Action`, validated on construction, and its JSON: `to_dict` / `to_answer` (the prompts' answer
    element and `[...]` list), `from_dict` (trusted records; raises naming the field), `to_json` / `from_json`.
  * `parse_response`: model text → ParsedResponse(status, action, think, answer). Never raises: a malformed
    response is a status, not an error. The hot path of the reward, so it is written for speed: str.find
    for the tags; answers printed exactly as the prompts' examples (integer points, argument-free actions)
    skip JSON, others take one C-scanner call; Action's constructor checks are not repeated.
  * `encode_batch` / `encode_responses`: parsed rollouts + RewardTargets → RewardInputs, numpy [B, G].
"""

from __future__ import annotations

import array
import dataclasses
import enum
import json
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.text_match import app_matches, text_matches, token_f1

__all__ = [
    "ACTION_NAMES",
    "EMBODIED_ACTIONS",
    "GUI_ACTIONS",
    "MAX_ANSWER_CHARS",
    "NUM_ACTION_TYPES",
    "POINT_ACTIONS",
    "Action",
    "ActionType",
    "Direction",
    "Domain",
    "ParseStatus",
    "ParsedResponse",
    "RewardInputs",
    "RewardTarget",
    "app_matches",
    "direction_from_swipe",
    "encode_batch",
    "encode_responses",
    "parse_response",
    "text_matches",
    "token_f1",
]


class ActionType(enum.IntEnum):
    """Action-type ids shared by the encoder, the reward kernel and the metrics."""

    CLICK = 0
    LONG_PRESS = 1
    INPUT_TEXT = 2
    SCROLL = 3
    NAVIGATE_HOME = 4
    NAVIGATE_BACK = 5
    OPEN_APP = 6
    WAIT = 7
    MOVETO = 8
    TURN_LEFT = 9
    TURN_RIGHT = 10
    TURN_AROUND = 11
    LOOK_DOWN = 12
    STOP = 13


NUM_ACTION_TYPES = len(ActionType)
#: JSON names, as the prompts spell them.
ACTION_NAMES: dict[ActionType, str] = {t: t.name.lower() for t in ActionType}
GUI_ACTIONS = frozenset(
    {
        ActionType.CLICK,
        ActionType.LONG_PRESS,
        ActionType.INPUT_TEXT,
        ActionType.SCROLL,
        ActionType.NAVIGATE_HOME,
        ActionType.NAVIGATE_BACK,
        ActionType.OPEN_APP,
        ActionType.WAIT,
    }
)
EMBODIED_ACTIONS = frozenset(set(ActionType) - GUI_ACTIONS)
#: Types whose grounding is a point on the image.
POINT_ACTIONS = frozenset({ActionType.CLICK, ActionType.LONG_PRESS, ActionType.MOVETO})


class Direction(enum.IntEnum):
    """Scroll direction (content direction, see the module docstring). 0 means none/unknown."""

    NONE = 0
    UP = 1
    DOWN = 2
    LEFT = 3
    RIGHT = 4


class Domain(enum.IntEnum):
    GUI = 0
    EMBODIED = 1


class ParseStatus(enum.IntEnum):
    """Outcome of parsing a model response; only OK earns the format reward."""

    OK = 0
    NO_TAGS = 1
    BAD_JSON = 2
    UNKNOWN_ACTION = 3
    MISSING_FIELD = 4
    BAD_COORDINATE = 5


class RewardInputs(NamedTuple):
    """Fixed-shape arrays the reward kernel consumes: B prompts (ground truth) × G rollouts (predictions).

    Everything is numpy on the host; padding slots have `valid=False` / `prompt_valid=False` and score 0.
    Depth values are read on the host from the step's depth map at the predicted and true points (0 for GUI
    screenshots, whose depth map is all zero, and for points outside the image), so the kernel never
    indexes a variable-size image.
    """

    # predictions, (B, G)
    valid: np.ndarray  # bool: a real rollout (not padding)
    format_ok: np.ndarray  # bool: ParseStatus.OK
    pred_type: np.ndarray  # int32 ActionType, -1 when unparsed
    pred_point: np.ndarray  # float32 (B, G, 2): point / start point, 0 when absent
    pred_end: np.ndarray  # float32 (B, G, 2): scroll end point, 0 when absent
    pred_has_point: np.ndarray  # bool
    pred_has_end: np.ndarray  # bool
    pred_direction: np.ndarray  # int32 Direction (given, or derived from start/end)
    pred_text_match: np.ndarray  # bool: input_text token-F1 > 0.5 / open_app name match vs ground truth
    pred_depth: np.ndarray  # float32: depth at pred_point (metres)
    pred_end_depth: np.ndarray  # float32: depth at pred_end
    # ground truth, (B,)
    prompt_valid: np.ndarray  # bool
    gt_type: np.ndarray  # int32 ActionType
    gt_point: np.ndarray  # float32 (B, 2)
    gt_end: np.ndarray  # float32 (B, 2)
    gt_has_point: np.ndarray  # bool
    gt_has_end: np.ndarray  # bool
    gt_direction: np.ndarray  # int32 Direction
    gt_depth: np.ndarray  # float32
    gt_end_depth: np.ndarray  # float32
    image_size: np.ndarray  # float32 (B, 2): (width, height) of the frame the coordinates live in
    domain: np.ndarray  # int32 Domain


@dataclasses.dataclass(frozen=True)
class Action:
    """One action of the unified space.

    Construction validates and normalises: coordinates become tuples of two finite Python floats, `type` and
    `direction` become their enums, and a scroll given as start/end without a direction gets the direction
    `direction_from_swipe` derives. Fields a type does not use must be left at their defaults. A bad value
    raises ValueError naming the field.

    Attributes:
      type: the action type.
      point: (x, y) pixel for click / long_press / moveto / input_text (optional) / scroll start.
      end_point: (x, y) scroll end point, when the scroll is given as start/end.
      direction: scroll direction (content direction), when given (or derivable from start/end).
      text: typed text for input_text, app name for open_app.
    """

    type: ActionType
    point: tuple[float, float] | None = None
    end_point: tuple[float, float] | None = None
    direction: Direction = Direction.NONE
    text: str | None = None

    def __post_init__(self) -> None:
        # Frozen: normalised values are written with object.__setattr__, as dataclasses itself does.
        t = _coerce_enum(ActionType, self.type, "type")
        direction = _coerce_enum(Direction, self.direction, "direction")
        point = _coerce_point(self.point, "point")
        end = _coerce_point(self.end_point, "end_point")
        name = ACTION_NAMES[t]
        if self.text is not None and not isinstance(self.text, str):
            raise ValueError(f"Action.text of {name} must be a str, got {type(self.text).__name__}")
        if t in POINT_ACTIONS and point is None:
            raise ValueError(f"Action.point is required for {name}")
        if t in (ActionType.INPUT_TEXT, ActionType.OPEN_APP) and self.text is None:
            raise ValueError(f"Action.text is required for {name}")
        if t is ActionType.SCROLL:
            if (point is None) != (end is None):
                raise ValueError("Action.point and Action.end_point of scroll must be given together")
            if point is None and direction is Direction.NONE:
                raise ValueError("Action.direction (or point and end_point) is required for scroll")
            if point is not None and direction is Direction.NONE:
                direction = direction_from_swipe(point, end)
        uses_point = t in POINT_ACTIONS or t is ActionType.INPUT_TEXT or t is ActionType.SCROLL
        for field, unused in (
            ("point", point is not None and not uses_point),
            ("end_point", end is not None and t is not ActionType.SCROLL),
            ("direction", direction is not Direction.NONE and t is not ActionType.SCROLL),
            ("text", self.text is not None and t not in (ActionType.INPUT_TEXT, ActionType.OPEN_APP)),
        ):
            if unused:
                raise ValueError(f"Action.{field} is not used by {name}; leave it unset")
        object.__setattr__(self, "type", t)
        object.__setattr__(self, "direction", direction)
        object.__setattr__(self, "point", point)
        object.__setattr__(self, "end_point", end)

    def to_dict(self) -> dict[str, Any]:
        """The prompts' answer element, e.g. `{"action": "click", "point": [378, 871]}`.

        Integer-valued coordinates are written as ints. A scroll with start/end writes `direction` only when
        it differs from the one the points imply, so `from_dict(to_dict())` is lossless.

        Returns:
          A JSON-serialisable dict (the element of the `<answer>` list).
        """
        t = self.type
        d: dict[str, Any] = {"action": ACTION_NAMES[t]}
        if t is ActionType.INPUT_TEXT:
            d["text"] = self.text
        elif t is ActionType.OPEN_APP:
            d["app_name"] = self.text
        if t is ActionType.SCROLL:
            if self.point is not None:
                d["start_point"] = _json_point(self.point)
                d["end_point"] = _json_point(self.end_point)
            if self.point is None or direction_from_swipe(self.point, self.end_point) is not self.direction:
                d["direction"] = _DIRECTION_NAMES[self.direction]
        elif self.point is not None:
            d["point"] = _json_point(self.point)
        return d

    def to_answer(self) -> str:
        """The `<answer>` content for this action: a JSON list with one element, e.g. `[{"action": "stop"}]`.

        Non-ASCII text is written as is. A `</` inside a string is written `<\\/` (the same JSON string), so a
        text containing `</answer>` cannot end the answer block early.

        Returns:
          The JSON list string.
        """
        s = json.dumps([self.to_dict()], ensure_ascii=False, allow_nan=False)
        return s.replace("</", "<\\/") if "</" in s else s

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Action:
        """Builds an Action from an answer element / stored record (trusted data: errors raise).

        Accepts exactly the keys `to_dict` writes (and `direction` alongside a scroll's start/end, and the
        `turn_back` alias of turn_around); an unknown or unused key is an error.

        Args:
          d: the dict, e.g. `{"action": "input_text", "text": "hi", "point": [10, 20]}`.

        Returns:
          The Action.

        Raises:
          ValueError: naming the bad field.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"Action.from_dict: expected a dict, got {type(d).__name__}")
        out = _decode_element(d, True)
        if isinstance(out, Action):
            return out
        raise ValueError(f"Action.from_dict: {out[1]}")

    def to_json(self) -> str:
        """Storage form: `json.dumps(to_dict())`, ASCII-escaped (safe for any file encoding), lossless.

        Returns:
          The JSON object string.
        """
        return json.dumps(self.to_dict(), allow_nan=False)

    @classmethod
    def from_json(cls, s: str) -> Action:
        """Inverse of `to_json`.

        Args:
          s: a JSON object string.

        Returns:
          The Action.

        Raises:
          ValueError: on invalid JSON or a bad field (named).
        """
        try:
            d = json.loads(s)
        except (TypeError, ValueError, RecursionError) as e:
            raise ValueError(f"Action.from_json: not valid JSON ({e})") from None
        return cls.from_dict(d)


def direction_from_swipe(start: Sequence[float], end: Sequence[float]) -> Direction:
    """The content direction a finger swipe from `start` to `end` scrolls (the one place this rule lives).

    The dominant axis decides (a tie goes to the vertical axis, the common scroll). A finger moving up
    (start_y > end_y) reveals content below → DOWN; moving down → UP; moving left (start_x > end_x) → RIGHT;
    moving right → LEFT. No motion → NONE.

    Args:
      start: (x, y) where the finger goes down.
      end: (x, y) where it lifts.

    Returns:
      The Direction.
    """
    dx = end[0] - start[0]
    dy = end[1] - start[1]
    if dx == 0 and dy == 0:
        return Direction.NONE
    if abs(dy) >= abs(dx):
        return Direction.DOWN if dy < 0 else Direction.UP
    return Direction.RIGHT if dx < 0 else Direction.LEFT


# ---------------------------------------------------------------------------------------------------------
# Shared decoding of one answer element (parser: status codes; from_dict: messages).

#: Lower-case JSON names → type; `turn_back` is the public navigation data's label for turn_around.
_NAME_TO_TYPE: dict[str, ActionType] = {n: t for t, n in ACTION_NAMES.items()} | {
    "turn_back": ActionType.TURN_AROUND
}
_DIRECTION_NAMES: dict[Direction, str] = {d: d.name.lower() for d in Direction if d is not Direction.NONE}
_NAME_TO_DIRECTION: dict[str, Direction] = {n: d for d, n in _DIRECTION_NAMES.items()}
_POINT_KEY_TYPES = frozenset({ActionType.CLICK, ActionType.LONG_PRESS, ActionType.MOVETO})
_ALLOWED_KEYS: dict[ActionType, frozenset[str]] = {
    t: frozenset({"action"})
    | (
        {"point"}
        if t in _POINT_KEY_TYPES
        else {"text", "point"}
        if t is ActionType.INPUT_TEXT
        else {"start_point", "end_point", "direction"}
        if t is ActionType.SCROLL
        else {"app_name"}
        if t is ActionType.OPEN_APP
        else set()
    )
    for t in ActionType
}
_OK, _MISSING, _BADC = ParseStatus.OK, ParseStatus.MISSING_FIELD, ParseStatus.BAD_COORDINATE


_new = object.__new__
# Enum members as module constants: `ActionType.SCROLL` is a ~80 ns class-attribute lookup in 3.11.
_NONE = Direction.NONE
_SCROLL, _INPUT_TEXT, _OPEN_APP = ActionType.SCROLL, ActionType.INPUT_TEXT, ActionType.OPEN_APP


def _fast_action(t: ActionType, point: Any, end: Any, direction: Direction, text: str | None) -> Action:
    # The decoder has already validated every field; skipping __init__/__post_init__ saves ~2 µs per
    # response on the reward path. Frozen dataclasses without slots keep their fields in __dict__.
    a = _new(Action)
    d = a.__dict__
    d["type"] = t
    d["point"] = point
    d["end_point"] = end
    d["direction"] = direction
    d["text"] = text
    return a


#: Argument-free actions are immutable, so every parse shares one instance per type.
_BARE_ACTIONS: dict[ActionType, Action] = {
    t: _fast_action(t, None, None, _NONE, None) for t, keys in _ALLOWED_KEYS.items() if keys == {"action"}
}


def _pair(v: Any, strict: bool) -> tuple[float, float] | None:
    """A list of 2 finite JSON numbers (bool is not a number) as a float pair, else None.

    `strict` (from_dict: trusted Python data) also accepts tuples and numpy scalars, as Action() does.
    """
    if strict:
        try:
            return _coerce_point(v, "point")
        except ValueError:
            return None
    if type(v) is not list or len(v) != 2:
        return None
    x, y = v
    tx, ty = type(x), type(y)
    if tx is float:
        if x - x != 0.0:  # inf or nan
            return None
    elif tx is int:
        if not -_FMAX <= x <= _FMAX:  # float(x) would overflow
            return None
        x = float(x)
    else:
        return None
    if ty is float:
        if y - y != 0.0:
            return None
    elif ty is int:
        if not -_FMAX <= y <= _FMAX:
            return None
        y = float(y)
    else:
        return None
    return (x, y)


_FMAX = 1.7976931348623157e308


def _decode_element(d: Mapping[str, Any], strict: bool) -> Action | tuple[ParseStatus, str]:
    """One answer element → Action, or (status, message).

    `strict` (from_dict) also rejects unknown/unused keys; only then are messages quoting the bad value
    built (a repr per failure would cost the parser ~1 µs, and it only needs the status).
    """
    name = d.get("action")
    if name is None:
        return _MISSING, "field 'action' is missing"
    t = _NAME_TO_TYPE.get(name) if type(name) is str else None
    if t is None:
        return ParseStatus.UNKNOWN_ACTION, (
            f"field 'action': unknown action {_short(name)}" if strict else ""
        )
    if strict:
        extra = d.keys() - _ALLOWED_KEYS[t]
        if extra:
            return _MISSING, f"field {sorted(extra)[0]!r} is not used by {ACTION_NAMES[t]}"
    if t in _POINT_KEY_TYPES:
        # The hot path (most answers are clicks / movetos): _pair and _fast_action inlined, ~0.3 µs saved.
        v = d.get("point")
        if v is None:
            return _MISSING, f"field 'point' is required for {name}"
        if type(v) is list and len(v) == 2:
            x, y = v
            tx, ty = type(x), type(y)
            if (tx is int or (tx is float and x - x == 0.0)) and (
                ty is int or (ty is float and y - y == 0.0)
            ):
                if -_FMAX <= x <= _FMAX and -_FMAX <= y <= _FMAX:  # huge ints would overflow float()
                    a = _new(Action)
                    ad = a.__dict__
                    ad["type"] = t
                    ad["point"] = (float(x), float(y))
                    ad["end_point"] = None
                    ad["direction"] = _NONE
                    ad["text"] = None
                    return a
        p = _pair(v, strict)
        if p is None:
            return _BADC, (
                f"field 'point' must be [x, y] with finite numbers, got {_short(v)}" if strict else ""
            )
        return _fast_action(t, p, None, _NONE, None)
    if t is _INPUT_TEXT:
        text = d.get("text")
        if type(text) is not str:
            return _MISSING, (
                f"field 'text' of input_text must be a string, got {_short(text)}" if strict else ""
            )
        v = d.get("point")  # optional; null counts as absent
        p = None
        if v is not None:
            p = _pair(v, strict)
            if p is None:
                return _BADC, (
                    f"field 'point' must be [x, y] with finite numbers, got {_short(v)}" if strict else ""
                )
        return _fast_action(t, p, None, _NONE, text)
    if t is _SCROLL:
        return _decode_scroll(d, strict)
    if t is _OPEN_APP:
        app = d.get("app_name")
        if type(app) is not str:
            return _MISSING, (
                f"field 'app_name' of open_app must be a string, got {_short(app)}" if strict else ""
            )
        return _fast_action(t, None, None, _NONE, app)
    return _BARE_ACTIONS[t]


def _decode_scroll(d: Mapping[str, Any], strict: bool) -> Action | tuple[ParseStatus, str]:
    direction = _NONE
    if "direction" in d:
        v = d["direction"]
        direction = _NAME_TO_DIRECTION.get(v, _NONE) if type(v) is str else _NONE
        if direction is _NONE:
            return _MISSING, (
                f"field 'direction' must be one of up/down/left/right, got {_short(v)}" if strict else ""
            )
    s, e = d.get("start_point"), d.get("end_point")
    if s is None and e is None:
        if direction is _NONE:
            return _MISSING, "scroll needs 'direction' or both 'start_point' and 'end_point'"
        return _fast_action(_SCROLL, None, None, direction, None)
    if s is None or e is None:
        return _MISSING, f"field {'start_point' if s is None else 'end_point'!r} is required with the other"
    ps, pe = _pair(s, strict), _pair(e, strict)
    if ps is None or pe is None:
        bad, v = ("start_point", s) if ps is None else ("end_point", e)
        return _BADC, (f"field {bad!r} must be [x, y] with finite numbers, got {_short(v)}" if strict else "")
    if direction is _NONE:
        direction = direction_from_swipe(ps, pe)
    return _fast_action(_SCROLL, ps, pe, direction, None)


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _coerce_enum(enum_cls: type[enum.IntEnum], v: Any, field: str) -> Any:
    if isinstance(v, enum_cls):
        return v
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise ValueError(f"Action.{field} must be a {enum_cls.__name__}, got {_short(v)}")
    try:
        return enum_cls(int(v))
    except ValueError:
        raise ValueError(f"Action.{field}: {int(v)} is not a valid {enum_cls.__name__}") from None


def _coerce_point(v: Any, field: str) -> tuple[float, float] | None:
    if v is None:
        return None
    try:
        x, y = v
    except (TypeError, ValueError):
        raise ValueError(f"Action.{field} must be an (x, y) pair, got {_short(v)}") from None
    out = []
    for c in (x, y):
        if isinstance(c, (bool, np.bool_)) or not isinstance(c, numbers.Real):
            raise ValueError(f"Action.{field} must hold numbers, got {_short(v)}")
        try:
            f = float(c)
        except OverflowError:
            f = math.inf
        if not math.isfinite(f):
            raise ValueError(f"Action.{field} must be finite, got {_short(v)}")
        out.append(f)
    return (out[0], out[1])


def _json_number(x: float) -> int | float:
    # Integer-valued floats print as ints in answers; -0.0 stays a float so the round trip keeps its sign.
    if x.is_integer() and (x != 0.0 or math.copysign(1.0, x) > 0):
        return int(x)
    return x


def _json_point(p: tuple[float, float] | None) -> list[int | float]:
    assert p is not None
    return [_json_number(p[0]), _json_number(p[1])]


# ---------------------------------------------------------------------------------------------------------
# Parsing model responses.

#: Longest `<answer>` content we hand to json (characters); longer answers are BAD_JSON without decoding.
MAX_ANSWER_CHARS = 64 * 1024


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
    return _tuple_new(ParsedResponse, (out[0], None, think, answer))


# ---------------------------------------------------------------------------------------------------------
# Host-side batch encoding for the reward kernel.


class RewardTarget(NamedTuple):
    """What one prompt's rollouts are scored against.

    Attributes:
      action: the ground-truth action, coordinates in pixels of the frame the predictions are mapped to.
      image_size: (W, H) of that frame.
      domain: Domain.GUI or Domain.EMBODIED.
      depth: float32 (H, W) metres (embodied), or None (GUI: read as zeros).
    """

    action: Action
    image_size: tuple[int, int]
    domain: Domain
    depth: np.ndarray | None = None


def encode_batch(
    parsed: Sequence[Sequence[ParsedResponse]],
    targets: Sequence[RewardTarget],
    *,
    batch_size: int | None = None,
    group_size: int | None = None,
) -> RewardInputs:
    """Encodes parsed rollouts and their ground truth into fixed-shape RewardInputs.

    Unparsed rollouts and padding slots get pred_type -1 and zeros; padding prompts get gt_type -1 and
    zeros. `pred_text_match` is True only when the predicted type equals the GT type and its text matches:
    `text_matches` for input_text, `app_matches` for open_app. Depths are read at
    `(int(floor(y)), int(floor(x)))` for points inside [0, W) × [0, H), else 0 (and 0 with no depth map).

    Args:
      parsed: per prompt, its rollouts' ParsedResponse (groups may differ in length).
      targets: per prompt, its RewardTarget; same length as `parsed`.
      batch_size: B to pad to (default len(targets)).
      group_size: G to pad to (default the longest group).

    Returns:
      RewardInputs of numpy arrays: bool / int32 / float32, (B, G[, 2]) and (B[, 2]).

    Raises:
      ValueError: mismatched lengths, sizes too small, or a malformed target (named by index).
    """
    n = len(targets)
    if len(parsed) != n:
        raise ValueError(f"encode_batch: len(parsed)={len(parsed)} != len(targets)={n}")
    longest = max((len(g) for g in parsed), default=0)
    B = n if batch_size is None else batch_size
    G = longest if group_size is None else group_size
    if B < n:
        raise ValueError(f"encode_batch: batch_size={batch_size} < number of prompts {n}")
    if G < longest:
        raise ValueError(f"encode_batch: group_size={group_size} < longest group {longest}")
    # Flat C buffers filled by index, wrapped by numpy once at the end (no per-sample numpy objects).
    # array "i" is a C int: 4 bytes (int32) on every platform numpy/JAX support; checked at import below.
    bg = B * G
    valid, fmt, php, phe, tmatch = (bytearray(bg) for _ in range(5))
    ptype = array.array("i", [-1]) * bg
    pdir = array.array("i", bytes(4 * bg))
    ppt, pend = array.array("f", bytes(8 * bg)), array.array("f", bytes(8 * bg))
    pdep, pedep = array.array("f", bytes(4 * bg)), array.array("f", bytes(4 * bg))
    pvalid, ghp, ghe = bytearray(B), bytearray(B), bytearray(B)
    gtype = array.array("i", [-1]) * B
    gdir, dom = array.array("i", bytes(4 * B)), array.array("i", bytes(4 * B))
    gpt, gend, isize = (array.array("f", bytes(8 * B)) for _ in range(3))
    gdep, gedep = array.array("f", bytes(4 * B)), array.array("f", bytes(4 * B))
    ones = b"\x01" * G

    for b in range(n):
        gt, W, H, domain, depth = _check_target(targets[b], b)
        pvalid[b] = 1
        gtype[b] = gt.type
        dom[b] = domain
        isize[2 * b], isize[2 * b + 1] = W, H
        gdir[b] = gt.direction
        if gt.type is _SCROLL and gt.direction is _NONE and gt.point is not None:
            gdir[b] = direction_from_swipe(gt.point, gt.end_point)
        if gt.point is not None:
            ghp[b] = 1
            gpt[2 * b], gpt[2 * b + 1] = gt.point
            if depth is not None:
                gdep[b] = _depth_at(depth, gt.point, W, H)
        if gt.end_point is not None:
            ghe[b] = 1
            gend[2 * b], gend[2 * b + 1] = gt.end_point
            if depth is not None:
                gedep[b] = _depth_at(depth, gt.end_point, W, H)
        gtt, gtext = gt.type, gt.text
        group = parsed[b]
        i, k = b * G, len(group)
        valid[i : i + k] = ones if k == G else ones[:k]
        for r in group:
            a = r[1]
            if a is not None and r[0] is _OK:
                t = a.type
                fmt[i] = 1
                ptype[i] = t
                p = a.point
                if p is not None:
                    php[i] = 1
                    x, y = p
                    ppt[2 * i] = x
                    ppt[2 * i + 1] = y
                    if depth is not None and 0.0 <= x < W and 0.0 <= y < H:  # _depth_at, inlined
                        pdep[i] = depth.item(int(y), int(x))
                if t is _SCROLL:
                    pdir[i] = a.direction
                    q = a.end_point
                    if q is not None:
                        phe[i] = 1
                        pend[2 * i], pend[2 * i + 1] = q
                        if depth is not None:
                            pedep[i] = _depth_at(depth, q, W, H)
                elif t is gtt and gtext is not None:
                    if t is _INPUT_TEXT:
                        tmatch[i] = text_matches(a.text, gtext)
                    elif t is _OPEN_APP:
                        tmatch[i] = app_matches(a.text, gtext)
            i += 1

    def arr(buf: Any, dtype: Any, *shape: int) -> np.ndarray:
        return np.frombuffer(buf, dtype=dtype).reshape(shape)

    return RewardInputs(
        valid=arr(valid, np.bool_, B, G),
        format_ok=arr(fmt, np.bool_, B, G),
        pred_type=arr(ptype, np.int32, B, G),
        pred_point=arr(ppt, np.float32, B, G, 2),
        pred_end=arr(pend, np.float32, B, G, 2),
        pred_has_point=arr(php, np.bool_, B, G),
        pred_has_end=arr(phe, np.bool_, B, G),
        pred_direction=arr(pdir, np.int32, B, G),
        pred_text_match=arr(tmatch, np.bool_, B, G),
        pred_depth=arr(pdep, np.float32, B, G),
        pred_end_depth=arr(pedep, np.float32, B, G),
        prompt_valid=arr(pvalid, np.bool_, B),
        gt_type=arr(gtype, np.int32, B),
        gt_point=arr(gpt, np.float32, B, 2),
        gt_end=arr(gend, np.float32, B, 2),
        gt_has_point=arr(ghp, np.bool_, B),
        gt_has_end=arr(ghe, np.bool_, B),
        gt_direction=arr(gdir, np.int32, B),
        gt_depth=arr(gdep, np.float32, B),
        gt_end_depth=arr(gedep, np.float32, B),
        image_size=arr(isize, np.float32, B, 2),
        domain=arr(dom, np.int32, B),
    )


if array.array("i").itemsize != 4 or array.array("f").itemsize != 4:  # pragma: no cover
    raise ImportError("navimaster_jax.actions needs 4-byte C int and float for its int32/float32 buffers")


def encode_responses(
    texts: Sequence[Sequence[str]], targets: Sequence[RewardTarget], **kw: Any
) -> tuple[RewardInputs, list[list[ParsedResponse]]]:
    """Parses every rollout text, then `encode_batch`.

    Args:
      texts: per prompt, its rollouts' decoded texts.
      targets: per prompt, its RewardTarget.
      **kw: `batch_size`, `group_size` for encode_batch.

    Returns:
      (RewardInputs, the ParsedResponse lists, for logging and metrics).
    """
    parsed = [[parse_response(s) for s in group] for group in texts]
    return encode_batch(parsed, targets, **kw), parsed


_DOMAINS = (Domain.GUI, Domain.EMBODIED)


def _check_target(tgt: Any, b: int) -> tuple[Action, int, int, Domain, np.ndarray | None]:
    """Validates targets[b] once per prompt; returns (action, W, H, domain, depth or None)."""
    if not isinstance(tgt, RewardTarget):
        raise ValueError(f"encode_batch: targets[{b}] must be a RewardTarget, got {type(tgt).__name__}")
    action, size, domain, depth = tgt
    if type(action) is not Action:
        raise ValueError(f"encode_batch: targets[{b}].action must be an Action, got {type(action).__name__}")
    try:
        W, H = size
        W, H = int(W), int(H)
    except (TypeError, ValueError):
        raise ValueError(
            f"encode_batch: targets[{b}].image_size must be (W, H), got {_short(size)}"
        ) from None
    if W <= 0 or H <= 0:
        raise ValueError(f"encode_batch: targets[{b}].image_size must be positive, got {(W, H)}")
    if domain not in _DOMAINS:
        raise ValueError(f"encode_batch: targets[{b}].domain must be a Domain, got {_short(domain)}")
    if depth is not None and (not isinstance(depth, np.ndarray) or depth.shape != (H, W)):
        shape = getattr(depth, "shape", type(depth).__name__)
        raise ValueError(f"encode_batch: targets[{b}].depth must be an (H, W)=({H}, {W}) array, got {shape}")
    return action, W, H, domain, depth


def _depth_at(depth: np.ndarray, p: tuple[float, float], W: int, H: int) -> float:
    x, y = p
    if 0.0 <= x < W and 0.0 <= y < H:
        return depth.item(int(y), int(x))  # x, y ≥ 0, so int() is floor()
    return 0.0
