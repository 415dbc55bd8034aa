"""`reward.variant = "release"`: the reward the public NaviMaster code trains with, bit for bit.

The public repository (Iron-Boyy/NaviMaster, `verl/utils/reward_score/agent.py`, selected by `train.sh`'s
`worker.reward.compute_score=agent`; shared/reference/official_code.md §2.2) scores the decoded response
TEXT, not a parsed action, so this variant does too (`release_rewards`), beside the kernel's variants:

* the answer: `re.search` of <think>…</think> <answer>…</answer> (text around it allowed), the answer
  stripped and `json.loads(...)[0]`: strict JSON, a list, only its first element; anything else scores 0;
* format R_F: 1 for a first element whose fields the public checks accept (a point of length 2, any
  content; input_text with `text`; open_app with `app_name`; scroll by an up/down/left/right direction or
  two points of length 2; the eight argument-free actions, look_down included), else 0;
* type R_T: 0 unless the action string equals the ground truth's; input_text then 1 when the text equals
  it or their set-of-lowercased-words F1 exceeds 0.5, else 0.5; every other type 1;
* grounding R_G: 0 unless the action matches; click, long_press, moveto and input_text (text gate first,
  not for aguvis rows) get the staircase on the pixel distance d, 1.0 for d ≤ 20, 0.9 for d ≤ 40, …, 0.1 for
  d ≤ 200, 0 beyond; a start/end scroll the staircase on max(d_start, d_end); navigate_home/back, the turns,
  stop and wait 1; an aguvis scroll 1 when its direction equals the GT text, open_app when its app name does;
  everything else 0, look_down included (missing from the public list);
* total = R_G + 0.1·R_F + R_T, summed in that order in float64, then stored in float32 as verl's reward
  tensor is.

No depth gate, no in-image rule, θ = 20 px and λ = (0.1, 1, 1) hard-coded: `RewardConfig` refuses
variant=release with θh set, with θd ≠ 200 or with other λ (the `stepped` variant is the same staircase on
the kernel, where θd, θh and λ are free). Any Python exception the public code would raise and swallow is
a 0 here too; the code checks each case explicitly rather than catching everything (tests/test_release_reward.py
compares it with a transcription that does catch, on generated JSON).

Decisions where the public code has no counterpart: a predicted point is divided by the answer frame's
scale (x_original = x / sx) before the distance, as every variant's is (DESIGN.md "one coordinate frame");
with scale (1, 1), i.e. images within the pixel limits, the numbers are the public code's exactly. The
ground truth the public dataset builds from a row is built from a `RewardTarget` (`release_target`): task
type "navigation" for embodied steps and "mygui" for GUI steps unless given; gt_bbox the point, or
(sx, sy, ex, ey) for a start/end scroll, else none (then a located action grounds to 0, as an
unindexable gt_bbox does there); text the typed text, the app name, or a scroll's direction name.
"""

from __future__ import annotations

import bisect
import json
import math
import re
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.actions.space import ACTION_NAMES, ActionType, Direction, Domain
from navimaster_jax.rewards.inputs import RewardTarget
from navimaster_jax.rewards.kernel import TEXT_VARIANTS, RewardConfig, RewardInputs, compute_rewards

#: The public code's answer pattern (searched, DOTALL).
ANSWER_PATTERN = re.compile(r"<think>(.*?)</think>\s*<answer>(.*?)</answer>", re.DOTALL)
#: θ of the staircase in pixels; level k (d ≤ k·θ) pays LEVELS[k − 1], written as the public literals.
THETA = 20
LEVELS = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)
_BOUNDS = tuple(k * THETA for k in range(1, len(LEVELS) + 1))
FORMAT_WEIGHT = 0.1
TASK_TYPES = ("mygui", "aguvis", "navigation")

_POINT_ACTIONS = ("click", "long_press", "moveto")
_FREE_FORMAT = (
    "navigate_home", "navigate_back", "turn_left", "turn_right", "turn_around", "look_down", "stop", "wait"
)  # fmt: skip
_FREE_GROUNDING = ("navigate_home", "navigate_back", "turn_around", "turn_left", "turn_right", "stop", "wait")
_DIRECTIONS = ("up", "down", "left", "right")
_NOTHING = object()  # the answer did not yield a first element


class ReleaseTarget(NamedTuple):
    """The ground-truth record the public dataset builds for one row (`row["ground_truth"]`).

    Attributes:
      action: the action string.
      bbox: gt_bbox: (x, y), (sx, sy, ex, ey) for a start/end scroll, or None.
      text: the typed text, app name or scroll direction, or None.
      task_type: mygui | aguvis | navigation.
    """

    action: str
    bbox: tuple[float, ...] | None
    text: str | None
    task_type: str


class ReleaseScore(NamedTuple):
    """One response's release reward: total and its three parts, and the distance the staircase read."""

    total: float
    format: float
    type: float
    grounding: float
    distance: float | None


def _check_config(config: RewardConfig) -> None:
    if config.theta_h is not None:
        raise ValueError(
            "RewardConfig.theta_h must be None for variant='release': the public code has no depth gate "
            "(use variant='stepped' for the same staircase with θh)"
        )
    if config.theta_d != 200.0:
        raise ValueError(
            f"RewardConfig.theta_d must be 200 for variant='release' (the public 20 px × 10 levels), got "
            f"{config.theta_d!r}; variant='stepped' scales the staircase with θd"
        )
    if config.lambdas != (0.1, 1.0, 1.0):
        raise ValueError(
            f"RewardConfig.lambdas must be (0.1, 1, 1) for variant='release' (hard-coded there), got "
            f"{config.lambdas!r}"
        )


TEXT_VARIANTS["release"] = _check_config


def release_target(target: RewardTarget, task_type: str | None = None) -> ReleaseTarget:
    """The public ground-truth record of a target (module docstring: decisions).

    Args:
      target: the step's RewardTarget (original-frame pixels).
      task_type: the row's task type; default "navigation" for embodied steps, "mygui" for GUI ones.

    Raises:
      ValueError: an unknown task type.
    """
    if task_type is None:
        task_type = "navigation" if Domain(target.domain) == Domain.EMBODIED else "mygui"
    if task_type not in TASK_TYPES:
        raise ValueError(f"release_target: task_type must be one of {TASK_TYPES}, got {task_type!r}")
    a = target.action
    bbox: tuple[float, ...] | None = None
    if a.type is ActionType.SCROLL:
        bbox = (*a.point, *a.end_point) if a.point is not None and a.end_point is not None else None
    elif a.point is not None:
        bbox = tuple(a.point)
    text = a.text
    if a.type is ActionType.SCROLL and a.direction is not Direction.NONE:
        text = a.direction.name.lower()
    return ReleaseTarget(ACTION_NAMES[a.type], bbox, text, task_type)


def first_action(text: str) -> Any:
    """`json.loads(answer)[0]` of the public code, or a sentinel where that raises."""
    match = ANSWER_PATTERN.search(text)
    if match is None:
        return _NOTHING
    try:
        value = json.loads(match.group(2).strip())
    except (ValueError, RecursionError):  # JSONDecodeError; absurdly deep nesting
        return _NOTHING
    if isinstance(value, list):
        return value[0] if value else _NOTHING
    if isinstance(value, str) and value:
        return value[0]  # a one-letter string: every later lookup on it fails
    return _NOTHING  # dict[0], number[0], None[0] raise


def _action_of(elem: Any) -> Any:
    return elem["action"] if isinstance(elem, dict) and "action" in elem else _NOTHING


def _is_one_of(value: Any, names: tuple[str, ...]) -> bool:
    return isinstance(value, str) and value in names


def _len2(value: Any) -> bool:
    return isinstance(value, (str, list, dict)) and len(value) == 2


def format_score(elem: Any) -> float:
    """R_F of the public `format_reward` for a first element."""
    name = _action_of(elem)
    if _is_one_of(name, _POINT_ACTIONS):
        return float(_len2(elem.get("point")))
    if name == "input_text":
        return float("text" in elem)
    if name == "open_app":
        return float("app_name" in elem)
    if name == "scroll":
        if "direction" in elem:
            return float(_is_one_of(elem["direction"], _DIRECTIONS))
        return float(_len2(elem.get("start_point")) and _len2(elem.get("end_point")))
    return float(_is_one_of(name, _FREE_FORMAT))


def word_f1(a: str, b: str) -> float:
    """The public `calculate_f1_score`: F1 of the sets of lowercased whitespace-separated words."""
    ta, tb = set(a.lower().split()), set(b.lower().split())
    common = len(ta & tb)
    precision = common / len(ta) if ta else 0
    recall = common / len(tb) if tb else 0
    return 0 if precision + recall == 0 else 2 * (precision * recall) / (precision + recall)


def _text_ok(gt_text: Any, text: Any) -> bool | None:
    """gt == text or F1 > 0.5; None where the public code raises (a non-string text)."""
    if gt_text == text:
        return True
    if not (isinstance(gt_text, str) and isinstance(text, str)):
        return None
    return word_f1(gt_text, text) > 0.5


def type_score(elem: Any, gt: ReleaseTarget) -> float:
    """R_T of the public `type_reward`."""
    name = _action_of(elem)
    if name is _NOTHING or name != gt.action:
        return 0.0
    if name != "input_text":
        return 1.0
    if "text" not in elem:
        return 0.0
    ok = _text_ok(gt.text, elem["text"])
    return 0.0 if ok is None else (1.0 if ok else 0.5)


def _pair(value: Any) -> tuple[Any, Any] | None:
    # value[0] and value[1] succeed only on a list of 2+ (a string's characters fail the subtraction later).
    return (value[0], value[1]) if isinstance(value, list) and len(value) >= 2 else None


def _distance(p: tuple[Any, Any], g: Sequence[float], scale: tuple[float, float]) -> float | None:
    """math.sqrt((x − gx)**2 + (y − gy)**2) with x, y divided by the frame scale; None where Python raises."""
    if not all(isinstance(v, (int, float)) for v in p):  # bool is an int there too
        return None
    try:
        x, y = float(p[0]), float(p[1])  # an int too large for a float raises OverflowError, as x − gx would
        if scale != (1.0, 1.0):
            x, y = x / scale[0], y / scale[1]
        return math.sqrt((x - g[0]) ** 2 + (y - g[1]) ** 2)
    except OverflowError:  # float ** 2 beyond the float range raises in Python
        return None


def staircase(d: float | None) -> float:
    """LEVELS[k − 1] for the smallest k with d ≤ k·θ, 0 beyond 10θ, for NaN and where no distance exists."""
    if d is None or math.isnan(d):
        return 0.0
    k = bisect.bisect_left(_BOUNDS, d)  # first bound ≥ d
    return LEVELS[k] if k < len(LEVELS) else 0.0


def grounding_score(
    elem: Any, gt: ReleaseTarget, scale: tuple[float, float] = (1.0, 1.0)
) -> tuple[float, float | None]:
    """(R_G of the public `grounding_reward`, the distance its staircase read or None)."""
    name = _action_of(elem)
    if name is _NOTHING or name != gt.action:
        return 0.0, None
    bbox = gt.bbox
    if name in _POINT_ACTIONS or (name == "input_text" and gt.task_type != "aguvis"):
        p = _pair(elem.get("point"))
        if p is None or bbox is None:
            return 0.0, None
        if name == "input_text" and ("text" not in elem or not _text_ok(gt.text, elem["text"])):
            return 0.0, None
        d = _distance(p, bbox[:2], scale)
        return staircase(d), d
    if name == "scroll" and gt.task_type != "aguvis":
        s, e = _pair(elem.get("start_point")), _pair(elem.get("end_point"))
        if s is None or e is None or bbox is None or len(bbox) < 4:
            return 0.0, None
        ds, de = _distance(s, bbox[:2], scale), _distance(e, bbox[2:4], scale)
        if ds is None or de is None or math.isnan(ds) or math.isnan(de):
            return 0.0, None
        d = max(ds, de)
        return staircase(d), d
    if name in _FREE_GROUNDING:
        return 1.0, None
    if name == "scroll":
        return float("direction" in elem and gt.text == elem["direction"]), None
    if name == "open_app":
        return float("app_name" in elem and gt.text == elem["app_name"]), None
    return 0.0, None


def score_response(text: str, gt: ReleaseTarget, scale: tuple[float, float] = (1.0, 1.0)) -> ReleaseScore:
    """The public `agent_compute_score` of one decoded response (float64)."""
    elem = first_action(text)  # each score is 0 for the sentinel (no action in it)
    f, t = format_score(elem), type_score(elem, gt)
    g, d = grounding_score(elem, gt, scale)
    return ReleaseScore(g + FORMAT_WEIGHT * f + t, f, t, g, d)


def release_rewards(
    texts: Sequence[Sequence[str]],
    targets: Sequence[RewardTarget],
    scales: Sequence[tuple[float, float]],
    inputs: RewardInputs,
    task_types: Sequence[str | None] | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The release reward of a batch, shaped like `compute_rewards`' output.

    Args:
      texts: per prompt, its rollouts' decoded texts (skip_special_tokens, as verl decodes).
      targets: per prompt, its RewardTarget.
      scales: per prompt, the answer frame's (sx, sy) (x_answer = sx · x_original).
      inputs: the batch's RewardInputs (encode_batch of the same rollouts): its valid / prompt_valid masks
        give the (B, G) shape and which slots are real; every other slot scores 0.
      task_types: per prompt, a release task type or None (release_target's default).

    Returns:
      (total (B, G) float32, components): format, type, grounding, distance and distance_ok (where
      measured: the action matched and the staircase read a distance), measured, and depth_gate_blocked
      (all 0: there is no gate), each (B, G) float32.
    """
    live = np.asarray(inputs.valid, bool) & np.asarray(inputs.prompt_valid, bool)[:, None]
    if not (len(texts) == len(targets) == len(scales)) or len(targets) > live.shape[0]:
        raise ValueError(
            f"release_rewards: {len(texts)} text groups, {len(targets)} targets and {len(scales)} scales for "
            f"RewardInputs of {live.shape[0]} prompts; they must agree"
        )
    names = ("total", "format", "type", "grounding", "distance", "distance_ok", "measured")
    out = {k: np.zeros(live.shape, np.float32) for k in names}
    for b, (group, target, scale) in enumerate(zip(texts, targets, scales)):
        gt = release_target(target, None if task_types is None else task_types[b])
        scale = (float(scale[0]), float(scale[1]))
        for g, text in enumerate(group[: live.shape[1]]):
            if not live[b, g]:
                continue
            s = score_response(text, gt, scale)
            out["total"][b, g], out["format"][b, g] = s.total, s.format
            out["type"][b, g], out["grounding"][b, g] = s.type, s.grounding
            if s.distance is not None:
                out["measured"][b, g], out["distance"][b, g] = 1.0, s.distance
                out["distance_ok"][b, g] = float(s.grounding > 0)
    total = out.pop("total")
    out["depth_gate_blocked"] = np.zeros(live.shape, np.float32)
    return total, out


def score_rollouts(
    inputs: RewardInputs,
    config: RewardConfig,
    *,
    texts: Sequence[Sequence[str]],
    targets: Sequence[RewardTarget],
    scales: Sequence[tuple[float, float]],
) -> tuple[Any, dict[str, Any]]:
    """The configured reward of a batch: the kernel (`compute_rewards`) for its variants, `release_rewards`
    on the texts for variant=release; every caller that has the texts goes through here.

    Args:
      inputs: encode_batch of the parsed rollouts (original frame).
      config: the reward config.
      texts, targets, scales: as `release_rewards` (read only by a text variant).

    Returns:
      (total (B, G), components), as compute_rewards.
    """
    if config.variant in TEXT_VARIANTS:
        return release_rewards(texts, targets, scales, inputs)
    return compute_rewards(inputs, config)
