"""Decoding JSON answer elements into Actions: trusted records (`action_from_dict`, `action_from_json`,
errors raise naming the field) and model output (the parser's lenient mode, a failure kind per element).

Both go through one element decoder, so a stored record and a model answer are read by the same rules.
The lenient mode is on the reward's hot path: it builds Actions without re-running `Action.__post_init__`
(every field is checked here first) and builds no error message.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Mapping
from typing import Any

from navimaster_jax.actions.space import (
    _DIRECTION_NAMES,
    ACTION_NAMES,
    Action,
    ActionType,
    Direction,
    _coerce_point,
    _short,
    direction_from_swipe,
)

__all__ = ["action_from_dict", "action_from_json"]


class DecodeFailure(enum.IntEnum):
    """Why an answer element is not an Action; the parser reports the ParseStatus of the same name."""

    UNKNOWN_ACTION = 0
    MISSING_FIELD = 1
    BAD_COORDINATE = 2


def action_from_dict(d: Mapping[str, Any]) -> Action:
    """Builds an Action from an answer element / stored record (trusted data: errors raise).

    Accepts exactly the keys `Action.to_dict` writes (and `direction` alongside a scroll's start/end, and the
    `turn_back` alias of turn_around); an unknown or unused key is an error.

    Args:
      d: the dict, e.g. `{"action": "input_text", "text": "hi", "point": [10, 20]}`.

    Returns:
      The Action.

    Raises:
      ValueError: naming the bad field.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"action_from_dict: expected a dict, got {type(d).__name__}")
    out = _decode_element(d, True)
    if isinstance(out, Action):
        return out
    raise ValueError(f"action_from_dict: {out[1]}")


def action_from_json(s: str) -> Action:
    """Inverse of `Action.to_json`.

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
        raise ValueError(f"action_from_json: not valid JSON ({e})") from None
    return action_from_dict(d)


# ---------------------------------------------------------------------------------------------------------
# The element decoder (action_from_dict: messages; parser: failure kinds) and its fast-path helpers.

#: Lower-case JSON names → type; `turn_back` is the public navigation data's label for turn_around.
_NAME_TO_TYPE: dict[str, ActionType] = {n: t for t, n in ACTION_NAMES.items()} | {
    "turn_back": ActionType.TURN_AROUND
}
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
_UNKNOWN, _MISSING, _BADC = (
    DecodeFailure.UNKNOWN_ACTION,
    DecodeFailure.MISSING_FIELD,
    DecodeFailure.BAD_COORDINATE,
)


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

    `strict` (action_from_dict: trusted Python data) also accepts tuples and numpy scalars, as Action() does.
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


def _decode_element(d: Mapping[str, Any], strict: bool) -> Action | tuple[DecodeFailure, str]:
    """One answer element → Action, or (failure kind, message).

    `strict` (action_from_dict) also rejects unknown/unused keys; only then are messages quoting the bad
    value built (a repr per failure would cost the parser ~1 µs, and it only needs the failure kind).
    """
    name = d.get("action")
    if name is None:
        return _MISSING, "field 'action' is missing"
    t = _NAME_TO_TYPE.get(name) if type(name) is str else None
    if t is None:
        return _UNKNOWN, (f"field 'action': unknown action {_short(name)}" if strict else "")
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
        return _fast_action(t, p, None, _NONE, None) if p is not None else _bad_point(v, strict)
    if t is _INPUT_TEXT:
        text = d.get("text")
        if type(text) is not str:
            return _MISSING, (
                f"field 'text' of input_text must be a string, got {_short(text)}" if strict else ""
            )
        v = d.get("point")  # optional; null counts as absent
        p = None if v is None else _pair(v, strict)
        if v is not None and p is None:
            return _bad_point(v, strict)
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


def _bad_point(v: Any, strict: bool) -> tuple[DecodeFailure, str]:
    """The failure of a 'point' that is not two finite numbers (the message only in strict mode)."""
    return _BADC, (f"field 'point' must be [x, y] with finite numbers, got {_short(v)}" if strict else "")


def _decode_scroll(d: Mapping[str, Any], strict: bool) -> Action | tuple[DecodeFailure, str]:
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
