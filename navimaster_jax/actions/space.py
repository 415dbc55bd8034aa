"""The unified action space of GUI and embodied navigation (paper appendix D, plus AndroidControl's
open_app and wait): the vocabulary, the validated `Action` value and its canonical text form, and the
mapping of an action between the model's frame and the original frame.

Conventions every loader and simulator converts to:
  * Coordinates are pixels of the image the action refers to, x to the right, y down.
  * Scroll `direction` is the CONTENT direction (AndroidControl / AndroidWorld / the NaviMaster evaluator):
    `down` reveals content further down, i.e. the finger moves UP (start_y > end_y). GUI-Odyssey names the
    finger direction and is flipped in its loader.

Decoding JSON back into Actions lives in `codec.py`; parsing model responses in `parser.py`.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "ACTION_NAMES",
    "EMBODIED_ACTIONS",
    "GUI_ACTIONS",
    "NUM_ACTION_TYPES",
    "POINT_ACTIONS",
    "Action",
    "ActionType",
    "Direction",
    "Domain",
    "direction_from_swipe",
    "to_model_frame",
    "to_original_frame",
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


#: JSON names of the scroll directions (the codec reads them back).
_DIRECTION_NAMES: dict[Direction, str] = {d: d.name.lower() for d in Direction if d is not Direction.NONE}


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
        it differs from the one the points imply, so `action_from_dict(to_dict())` is lossless.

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

    def to_json(self) -> str:
        """Storage form: `json.dumps(to_dict())`, ASCII-escaped (safe for any file encoding), lossless.

        Returns:
          The JSON object string (read back with `action_from_json`).
        """
        return json.dumps(self.to_dict(), allow_nan=False)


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
# Model frame ↔ original frame. The model answers in pixels of the image it was shown (resized), with
# x_model = sx · x_original and y_model = sy · y_original.


def to_original_frame(action: Action, scale_xy: tuple[float, float]) -> Action:
    """A predicted action with its points divided by (sx, sy): model frame → original frame.

    A scroll keeps the direction the model gave or implied: scaling x and y separately cannot flip a swipe's
    sign but can change which axis dominates, so the direction is carried over explicitly.

    Args:
      action: the action in model-frame pixels.
      scale_xy: (sx, sy), each finite and > 0.

    Returns:
      The action in original-frame pixels; `action` itself when it has no points or the scale is (1, 1).

    Raises:
      ValueError: `action` is not an Action, a bad scale, or a point that does not map to finite pixels.
    """
    sx, sy = _check_frame_args(action, scale_xy, "to_original_frame")
    if action.point is None or (sx, sy) == (1.0, 1.0):  # end_point is only ever set with point
        return action
    return _remap(action, lambda p: (p[0] / sx, p[1] / sy), "to_original_frame")


def to_model_frame(action: Action, scale_xy: tuple[float, float]) -> Action:
    """An action with its points multiplied by (sx, sy) and rounded to integer pixels: original → model frame.

    Integer pixels are the prompts' answer format. Rounding is Python's `round` (halves to even). A scroll
    keeps its direction explicitly, as in `to_original_frame`, so `to_dict` writes it when the mapped points
    imply another one.

    Args:
      action: the action in original-frame pixels.
      scale_xy: (sx, sy), each finite and > 0.

    Returns:
      The action in model-frame pixels; `action` itself when it has no points.

    Raises:
      ValueError: `action` is not an Action, a bad scale, or a point that does not map to finite pixels.
    """
    sx, sy = _check_frame_args(action, scale_xy, "to_model_frame")
    if action.point is None:
        return action

    def conv(p: tuple[float, float]) -> tuple[float, float]:
        x, y = p[0] * sx, p[1] * sy
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"to_model_frame: point {p} × scale {(sx, sy)} is not finite")
        return (float(round(x)), float(round(y)))

    return _remap(action, conv, "to_model_frame")


def _check_frame_args(action: Any, scale_xy: Any, fn: str) -> tuple[float, float]:
    if not isinstance(action, Action):
        raise ValueError(f"{fn}: action must be an Action, got {type(action).__name__}")
    sx, sy = _number_pair(scale_xy, f"{fn}: scale_xy")
    if not (sx > 0 and sy > 0):
        raise ValueError(f"{fn}: scale_xy must hold numbers > 0, got {_short(scale_xy)}")
    return sx, sy


def _remap(action: Action, conv: Any, fn: str) -> Action:
    # Through the constructor, so the mapped action is validated like any other; `direction` is passed
    # explicitly (NONE for every type but scroll), `text` as is.
    point = conv(action.point)
    end = None if action.end_point is None else conv(action.end_point)
    try:
        return Action(action.type, point, end, action.direction, action.text)
    except ValueError as e:
        raise ValueError(f"{fn}: {e}") from None


# ---------------------------------------------------------------------------------------------------------
# Validation and JSON helpers (shared with codec.py).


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
    return None if v is None else _number_pair(v, f"Action.{field}")


def _number_pair(v: Any, what: str) -> tuple[float, float]:
    """Two finite real numbers (not bools) as floats; ValueError naming `what` otherwise."""
    try:
        x, y = v
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be an (x, y) pair, got {_short(v)}") from None
    out = []
    for c in (x, y):
        if isinstance(c, (bool, np.bool_)) or not isinstance(c, numbers.Real):
            raise ValueError(f"{what} must hold numbers, got {_short(v)}")
        try:
            f = float(c)
        except OverflowError:
            f = math.inf
        if not math.isfinite(f):
            raise ValueError(f"{what} must be finite, got {_short(v)}")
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
