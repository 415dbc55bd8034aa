"""AndroidControl episodes (google-research android_control TFRecords, exported to JSON) → Trajectories.

Accepted input (`path`): a `.json` file holding one episode object or a list of them, a `.jsonl` file with
one episode per line, or a directory of such files (sorted by name). Each episode carries the TFRecord
fields (eval_protocols.md §2.1):

    episode_id        int or str
    goal              the high-level instruction (AC-High)
    screenshots       N images: base64 PNG/JPEG strings, or file paths relative to the JSON file (a string
                      ending in .png/.jpg/.jpeg/.webp is a path); `screenshot_paths` is accepted instead
    screenshot_widths, screenshot_heights   N ints (optional; checked against the decoded images)
    actions           N−1 JSON strings (or already-decoded objects); action i happens on screenshot i
    step_instructions N−1 low-level instructions (AC-Low)
    accessibility_trees  ignored

Actions are already in pixels and scroll `direction` is already the CONTENT direction (§2.4), so both are
kept as they are: click / long_press (x, y) → point; scroll(direction); open_app(app_name) → text;
input_text(text); navigate_home, navigate_back, wait. The legacy `type` action (click at x, y, type, press
enter) becomes input_text with point (x, y). The last screenshot has no action and yields no step.

Instruction modes: `mode="high"` (AC-High) and `mode="low"` (AC-Low) yield the same steps; the
trajectory instruction is always the goal, every step carries `meta["step_instruction"]`, and
`traj.meta["instruction_mode"]` tells `samples_from_trajectory` whether to show the step instruction.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np

from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data.loaders.common import LoaderError, LoadStats, decode_rgb, load_rgb
from navimaster_jax.data.trajectory import Step, Trajectory

SOURCE = "android_control"
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")
_SIMPLE = {
    "navigate_home": ActionType.NAVIGATE_HOME,
    "navigate_back": ActionType.NAVIGATE_BACK,
    "wait": ActionType.WAIT,
}


def _xy(a: dict[str, Any], where: str) -> tuple[float, float]:
    x, y = a.get("x"), a.get("y")
    if not isinstance(x, int | float) or not isinstance(y, int | float):
        raise LoaderError(f"{where}: needs numeric 'x' and 'y', got {a!r}")
    return float(x), float(y)


def convert_action(a: Any, where: str) -> Action:
    """Converts one AndroidControl action (a JSON string or object) to a unified Action.

    Raises:
      LoaderError: malformed JSON, unknown action_type or a missing field (named with `where`).
    """
    if isinstance(a, str):
        try:
            a = json.loads(a)
        except json.JSONDecodeError as e:
            raise LoaderError(f"{where}: action is not valid JSON: {e}") from None
    if not isinstance(a, dict) or not isinstance(a.get("action_type"), str):
        raise LoaderError(f"{where}: action needs a string 'action_type', got {a!r}")
    kind = a["action_type"]
    if kind in ("click", "long_press"):
        t = ActionType.CLICK if kind == "click" else ActionType.LONG_PRESS
        return Action(t, point=_xy(a, where))
    if kind == "scroll":
        d = str(a.get("direction", "")).upper()
        if d not in ("UP", "DOWN", "LEFT", "RIGHT"):
            raise LoaderError(
                f"{where}: scroll 'direction' must be up/down/left/right, got {a.get('direction')!r}"
            )
        return Action(ActionType.SCROLL, direction=Direction[d])
    if kind == "open_app":
        if not isinstance(a.get("app_name"), str):
            raise LoaderError(f"{where}: open_app needs a string 'app_name'")
        return Action(ActionType.OPEN_APP, text=a["app_name"])
    if kind in ("input_text", "type"):
        if not isinstance(a.get("text"), str):
            raise LoaderError(f"{where}: {kind} needs a string 'text'")
        point = _xy(a, where) if kind == "type" else None
        return Action(ActionType.INPUT_TEXT, point=point, text=a["text"])
    if kind in _SIMPLE:
        return Action(_SIMPLE[kind])
    raise LoaderError(f"{where}: unknown action_type {kind!r}")


def _screenshot(entry: Any, base: Path, where: str) -> np.ndarray:
    if not isinstance(entry, str):
        raise LoaderError(
            f"{where}: screenshot must be a base64 string or a file path, got {type(entry).__name__}"
        )
    if entry.lower().endswith(_IMAGE_SUFFIXES):
        return load_rgb(base / entry)
    try:
        data = base64.b64decode(entry, validate=True)
    except (binascii.Error, ValueError) as e:
        raise LoaderError(f"{where}: screenshot is neither an image path nor base64: {e}") from None
    return decode_rgb(data, where)


def _episodes_in(path: Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """Yields (location for messages, episode dict) from one .json / .jsonl file."""
    if path.suffix == ".jsonl":
        with open(path) as f:
            for n, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    yield f"{path}:{n}", json.loads(line)
                except json.JSONDecodeError as e:
                    raise LoaderError(f"{path}:{n}: corrupt JSON: {e}") from None
        return
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise LoaderError(f"{path}: corrupt JSON: {e}") from None
    for i, ep in enumerate(data if isinstance(data, list) else [data]):
        yield (f"{path}[{i}]" if isinstance(data, list) else str(path)), ep


def _episode(ep: Any, where: str, base: Path, mode: str) -> Trajectory:
    if not isinstance(ep, dict):
        raise LoaderError(f"{where}: episode is not an object")
    for field in ("episode_id", "goal", "actions", "step_instructions"):
        if field not in ep:
            raise LoaderError(f"{where}: field {field!r} missing")
    eid = str(ep["episode_id"])
    where = f"{where} (episode {eid})"
    shots = ep.get("screenshots", ep.get("screenshot_paths"))
    acts, instrs = ep["actions"], ep["step_instructions"]
    if not isinstance(shots, list) or not isinstance(acts, list) or not isinstance(instrs, list):
        raise LoaderError(f"{where}: 'screenshots', 'actions', 'step_instructions' must be lists")
    if len(instrs) != len(acts) or len(shots) < len(acts):
        raise LoaderError(
            f"{where}: expected len(screenshots) = len(actions) + 1 = len(step_instructions) + 1, got "
            f"{len(shots)}, {len(acts)}, {len(instrs)}"
        )
    widths, heights = ep.get("screenshot_widths"), ep.get("screenshot_heights")
    steps = []
    for i, (a, instr) in enumerate(zip(acts, instrs)):
        image = _screenshot(shots[i], base, f"{where}: screenshots[{i}]")
        if widths is not None and heights is not None and i < len(widths) and i < len(heights):
            if (widths[i], heights[i]) != (image.shape[1], image.shape[0]):
                raise LoaderError(
                    f"{where}: screenshots[{i}] is {image.shape[1]}x{image.shape[0]} but "
                    f"screenshot_widths/heights say {widths[i]}x{heights[i]}"
                )
        action = convert_action(a, f"{where}: actions[{i}]")
        steps.append(
            Step(image=image, action=action, meta={"source_step": i, "step_instruction": str(instr)})
        )
    if not steps:
        raise LoaderError(f"{where}: episode has no actions")
    return Trajectory(
        instruction=str(ep["goal"]),
        domain=Domain.GUI,
        steps=steps,
        source=SOURCE,
        episode_id=eid,
        meta={"instruction_mode": mode},
    )


def load_android_control(
    path: str | Path,
    mode: Literal["high", "low"] = "high",
    *,
    episode_ids: set[str] | None = None,
    on_missing: Literal["raise", "skip"] = "raise",
    stats: LoadStats | None = None,
    limit: int | None = None,
) -> Iterator[Trajectory]:
    """Streams AndroidControl episodes as Trajectories.

    Args:
      path: a .json / .jsonl file or a directory of them (see module docstring).
      mode: "high" (goal only, AC-High) or "low" (goal + step instruction, AC-Low).
      episode_ids: keep only these ids (e.g. from `split_episode_ids`).
      on_missing: "raise" on a missing screenshot file, or "skip" the episode (counted in `stats`).
      stats: optional LoadStats filled in while iterating.
      limit: stop after this many yielded episodes.
    Returns:
      An iterator of Trajectory(source="android_control").
    """
    if mode not in ("high", "low"):
        raise ValueError(f"mode must be 'high' or 'low', got {mode!r}")
    if on_missing not in ("raise", "skip"):
        raise ValueError(f"on_missing must be 'raise' or 'skip', got {on_missing!r}")
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".json", ".jsonl"))
    elif path.is_file():
        files = [path]
    else:
        raise FileNotFoundError(f"AndroidControl export not found: {path}")
    stats = stats if stats is not None else LoadStats()
    for file in files:
        for where, ep in _episodes_in(file):
            if limit is not None and stats.episodes >= limit:
                return
            eid = str(ep.get("episode_id")) if isinstance(ep, dict) else None
            if episode_ids is not None and eid not in episode_ids:
                continue
            try:
                traj = _episode(ep, where, file.parent, mode)
            except FileNotFoundError as e:
                if on_missing == "raise":
                    raise FileNotFoundError(f"{where}: {e}") from None
                stats.skipped_episodes.append((str(eid), str(e)))
                continue
            stats.episodes += 1
            stats.steps += len(traj)
            yield traj


def split_episode_ids(splits_file: str | Path, split: str) -> set[str]:
    """Episode ids of one split of AndroidControl's splits.json (train / validation / test) or of
    test_subsplits.json (IDD, app_unseen, task_unseen, category_unseen)."""
    path = Path(splits_file)
    if not path.is_file():
        raise FileNotFoundError(f"AndroidControl splits file not found: {path}")
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, dict) or split not in data:
        keys = list(data) if isinstance(data, dict) else type(data).__name__
        raise LoaderError(f"{path}: no split {split!r} (has {keys})")
    return {str(e) for e in data[split]}
