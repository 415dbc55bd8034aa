"""NaviMaster / GUI-R1 parquet rows → one-step unified Trajectories (official_code.md §1, eval_protocols.md
§2.3, §8).

One row is one step: the current image, the ground-truth action and the task text, with earlier steps only
as the text of the `history` column. Each row becomes a Trajectory with one Step, so training
(`data/pools.py`) and the GUI step suites (`eval/runner.py`) consume it like any loader's output; the
history text travels in `step.meta["history_text"]` and the prompt shows it verbatim (`Sample.history_text`).

Columns read (every coordinate leaves here in pixels of the decoded stored image, x right, y down):
  instruction    task text. `high`: the goal; `low`: the step instruction (GUI-R1's low file has no goal);
                 `mygui`: task and history together; `aguvis` / `robopoint`: the whole stored question.
                 Literal "<image>" markers are removed (our template places the one image).
  history        earlier steps as one string, shown verbatim for high / low / navigation (the public code's
                 prompts); null or absent → "None" (the NaviMaster evaluator's default).
  task_type      high | low | mygui | aguvis | navigation | robopoint | affordance (TASK_TYPES); anything
                 else is a LoaderError naming the row.
  image          PNG/JPEG bytes, an HF Image struct {'bytes': …, 'path': …}, or a path string (relative to
                 the parquet file's folder).
  gt_action      GUI: the action name (GUI-R1 and unified names, _GUI_NAMES); navigation: an embodied action
                 name (turn_back → turn_around) or a point string of the exact form "(x, y)" → moveto.
  gt_bbox        absolute pixels of the stored image (§8); [-100, -100] means none. 2 entries: the point;
                 4 entries: a scroll's finger start and end, else (as the public reward) the first two are
                 the point; affordance rows: the box [x0, y0, x1, y1]. For input_text / open_app and
                 point-less actions [0, 0] is none too (the NaviMaster evaluator's rule). When `orig_w` and
                 `orig_h` are present (GUI-R1's AndroidControl test parquet, §2.3: pixels of the ORIGINAL
                 screenshot), every coordinate column is in that frame and is rescaled to the stored image.
                 Values all in [0, 1] with a fraction are refused as normalised, not pixels.
  gt_input_text  typed text, app name or scroll direction; "no input text" or "" means none. Scroll direction
                 convention (§2.4): AndroidControl / AndroidWorld rows name the CONTENT direction (our
                 convention, kept); GUI-Odyssey names the FINGER direction (§1.3), flipped with
                 `scroll_convention="finger"`. A direction that contradicts a 4-entry gt_bbox is refused.
  gt             robopoint rows: the target point, [x, y] or "(x, y)", in absolute pixels of the stored
                 image (the robopoint prompt asks for absolute pixels).
  orig_w, orig_h, group, ui_type, depth_path   frame (above) / copied into traj.meta (depth is not loaded:
                 the public reward never reads it, so navigation steps carry depth None = zeros).

Task types (TASK_TYPES): high / low / mygui / aguvis → a GUI step ("gui" prompt); navigation → an embodied
"navigation" step; robopoint / affordance → an embodied "affordance" (spatial referring) step whose action
is moveto at `gt` / at the gt_bbox point or box centre (box kept as target_box; gt_action is not read, as
the public code sets "moveto"). GUI `complete` / `incomplete` / `press_recent` rows have no unified action:
they are left out and counted in `LoadStats.dropped_steps` (as the GUI-Odyssey loader does).

Paths (`parquet_paths.parquet_files`): a .parquet file, a directory (its *.parquet, sorted), or PATH@SPLIT
with `load_dataset("parquet", data_dir=PATH, split=SPLIT)`'s file choice (that module says how).

Errors: a row that cannot be mapped raises LoaderError naming file, row index and column; with
`on_error="skip"` it is left out and listed in `LoadStats.skipped_episodes` as ("file:row", message). An
unreadable file or a missing path always raises.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import re
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image

from navimaster_jax.actions import Action, ActionType, Direction, Domain
from navimaster_jax.data.loaders.common import (
    LoaderError,
    LoadStats,
    content_direction_from_finger,
    decode_rgb,
    load_rgb,
)
from navimaster_jax.data.loaders.parquet_paths import is_parquet_source, parquet_files, split_spec
from navimaster_jax.data.trajectory import EncodedImage, Step, Trajectory

__all__ = [
    "GUI_TASK_TYPES",
    "TASK_TYPES",
    "convert_action",
    "is_parquet_source",
    "load_parquet",
    "parquet_files",
    "split_spec",
]


@dataclasses.dataclass(frozen=True)
class TaskKind:
    """What a `task_type` becomes.

    Attributes:
      domain: the trajectory's domain.
      task: traj.meta["task"] of embodied kinds (picks the prompt: data/samples.task_kind); None for GUI.
      source: the default Trajectory.source (gui_r1 and aguvis prompts list open_app / wait / direction
        scrolls: data/prompts.EXTRA_GUI_ACTION_SOURCES).
      history: the prompt shows the `history` column.
    """

    domain: Domain
    task: str | None
    source: str
    history: bool


TASK_TYPES: dict[str, TaskKind] = {
    "high": TaskKind(Domain.GUI, None, "gui_r1", True),
    "low": TaskKind(Domain.GUI, None, "gui_r1", True),
    "mygui": TaskKind(Domain.GUI, None, "navimaster_gui", False),
    "aguvis": TaskKind(Domain.GUI, None, "aguvis", False),
    "navigation": TaskKind(Domain.EMBODIED, "navigation", "navimaster_nav", True),
    "robopoint": TaskKind(Domain.EMBODIED, "affordance", "robopoint", False),
    "affordance": TaskKind(Domain.EMBODIED, "affordance", "navimaster_affordance", False),
}
GUI_TASK_TYPES = tuple(t for t, k in TASK_TYPES.items() if k.domain is Domain.GUI)
_COLUMNS = ("instruction", "history", "task_type", "image", "gt_action", "gt_bbox", "gt_input_text", "gt",
            "orig_w", "orig_h", "group", "ui_type", "depth_path")  # fmt: skip
_META_COLUMNS = ("group", "ui_type", "depth_path")
_GUI_NAMES = {
    "click": ActionType.CLICK,
    "long_press": ActionType.LONG_PRESS,
    "type": ActionType.INPUT_TEXT,
    "input_text": ActionType.INPUT_TEXT,
    "scroll": ActionType.SCROLL,
    "swipe": ActionType.SCROLL,
    "open_app": ActionType.OPEN_APP,
    "wait": ActionType.WAIT,
    "press_back": ActionType.NAVIGATE_BACK,
    "navigate_back": ActionType.NAVIGATE_BACK,
    "press_home": ActionType.NAVIGATE_HOME,
    "navigate_home": ActionType.NAVIGATE_HOME,
}
# Terminal / recents rows have no unified action (as in the GUI-Odyssey loader): dropped and counted.
_GUI_DROPPED = {"complete": "complete", "incomplete": "incomplete", "impossible": "incomplete",
                "press_recent": "key_appselect", "press_appselect": "key_appselect"}  # fmt: skip
_NAV_NAMES = {
    "turn_left": ActionType.TURN_LEFT,
    "turn_right": ActionType.TURN_RIGHT,
    "turn_back": ActionType.TURN_AROUND,  # the public code renames it
    "turn_around": ActionType.TURN_AROUND,
    "look_down": ActionType.LOOK_DOWN,
    "stop": ActionType.STOP,
}
_NAV_POINT = re.compile(r"^\((\d+), *(\d+)\)$")  # the public code's anchored pattern, exactly
_GT_POINT = re.compile(r"^[(\[]\s*(\d+(?:\.\d+)?)\s*,\s*(\d+(?:\.\d+)?)\s*[)\]]$")
_NO_TEXT = "no input text"
_FLIP = {"UP": "DOWN", "DOWN": "UP", "LEFT": "RIGHT", "RIGHT": "LEFT"}


class _DropRow(Exception):
    """Internal: the row has no unified action (the dropped_steps reason in args[0])."""


# ---- one row ------------------------------------------------------------------------------------------


def _col(row: dict[str, Any], name: str, where: str) -> Any:
    if name not in row:
        raise LoaderError(f"{where}: column {name!r} missing from the file")
    return row[name]


def _text(row: dict[str, Any], name: str, where: str) -> str:
    v = _col(row, name, where)
    if not isinstance(v, str):
        raise LoaderError(f"{where}: column {name!r} must be a string, got {type(v).__name__}")
    return v


def _bad(where: str, col: str, msg: str) -> LoaderError:
    return LoaderError(f"{where}: column {col!r}: {msg}")


def _new_action(where: str, col: str, t: ActionType, **kw: Any) -> Action:
    try:
        return Action(t, **kw)
    except ValueError as e:
        raise _bad(where, col, str(e)) from None


class RowFrame:
    """The frame the coordinate columns use (the stored image, or orig_w × orig_h) and its map to the
    stored image."""

    def __init__(self, row: dict[str, Any], w: int, h: int, where: str):
        self.where, self.size, self.scale = where, (w, h), (1.0, 1.0)
        ow, oh = row.get("orig_w"), row.get("orig_h")
        if ow is not None or oh is not None:
            if not all(isinstance(v, int | float) and not isinstance(v, bool) and v > 0 for v in (ow, oh)):
                raise LoaderError(
                    f"{where}: columns 'orig_w'/'orig_h' must be positive numbers, got {ow}, {oh}"
                )
            self.size, self.scale = (float(ow), float(oh)), (w / float(ow), h / float(oh))

    def point(self, x: float, y: float, col: str) -> tuple[float, float]:
        """(x, y) of the column's frame → pixels of the stored image (refused off the frame)."""
        fw, fh = self.size
        if not (0 <= x <= fw and 0 <= y <= fh):
            raise _bad(self.where, col, f"point ({x:g}, {y:g}) lies off the {fw:g}x{fh:g} image")
        return x * self.scale[0], y * self.scale[1]


def _bbox(row: dict[str, Any], where: str) -> list[float] | None:
    """gt_bbox as 2 or 4 floats, or None for [-100, -100] / null / [] / no column."""
    v = row.get("gt_bbox")
    if v is None or (isinstance(v, list | tuple) and len(v) == 0):
        return None
    ok = isinstance(v, list | tuple) and len(v) in (2, 4)
    if not ok or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
    ):
        raise _bad(where, "gt_bbox", f"must be 2 or 4 finite numbers, got {v!r}")
    if all(x == -100 for x in v):
        return None
    if all(0 <= x <= 1 for x in v) and any(x != int(x) for x in v):
        raise _bad(where, "gt_bbox", f"{v!r} looks normalised to [0, 1]; expected pixels")
    return [float(x) for x in v]


def _input_text(row: dict[str, Any], where: str) -> str | None:
    v = row.get("gt_input_text")
    if v is None or (isinstance(v, str) and v.strip().lower() in ("", _NO_TEXT)):
        return None
    if not isinstance(v, str):
        raise _bad(where, "gt_input_text", f"must be a string, got {type(v).__name__}")
    return v


def _direction(text: str | None, convention: str, where: str) -> Direction | None:
    if text is None:
        return None
    word = text.strip().upper()
    if word not in _FLIP:
        raise _bad(where, "gt_input_text", f"scroll direction must be up/down/left/right, got {text!r}")
    return Direction[_FLIP[word] if convention == "finger" else word]


def convert_action(
    row: dict[str, Any], frame: RowFrame, *, navigation: bool, scroll_convention: str, where: str
) -> Action:
    """The unified Action of a GUI or navigation row (gt_action, gt_bbox, gt_input_text), in pixels of the
    stored image, scroll direction as the content direction.

    Raises:
      _DropRow: a GUI row without a unified action (complete, incomplete, press_recent).
      LoaderError: an unknown action, a malformed point string, a missing / malformed argument (named).
    """
    raw = _text(row, "gt_action", where).strip()
    name = raw.lower()
    if navigation:  # the public code builds navigation GT from gt_action alone; gt_bbox is not read
        m = _NAV_POINT.match(raw)
        if m:
            pt = frame.point(float(m[1]), float(m[2]), "gt_action")
            return _new_action(where, "gt_action", ActionType.MOVETO, point=pt)
        if raw.startswith("("):
            raise _bad(where, "gt_action", f"malformed point string {raw!r}, expected '(x, y)'")
        if name not in _NAV_NAMES:
            raise _bad(where, "gt_action", f"unknown navigation action {raw!r}")
        return _new_action(where, "gt_action", _NAV_NAMES[name])
    if name in _GUI_DROPPED:
        raise _DropRow(_GUI_DROPPED[name])
    if name not in _GUI_NAMES:
        raise _bad(where, "gt_action", f"unknown GUI action {raw!r} (known: {sorted(_GUI_NAMES)})")
    t, box, text = _GUI_NAMES[name], _bbox(row, where), _input_text(row, where)
    if t is ActionType.SCROLL:
        said = _direction(text, scroll_convention, where)
        if box is None:
            if said is None:
                raise _bad(where, "gt_input_text", "a scroll needs a direction or 4 gt_bbox entries")
            return _new_action(where, "gt_input_text", t, direction=said)
        if len(box) != 4:
            raise _bad(where, "gt_bbox", f"a scroll needs 4 entries (start, end), got {box}")
        start, end = frame.point(*box[:2], "gt_bbox"), frame.point(*box[2:], "gt_bbox")
        try:
            d = content_direction_from_finger(start, end)
        except ValueError as e:
            raise _bad(where, "gt_bbox", str(e)) from None
        if said is not None and said is not d:
            msg = f"{text!r} read as {scroll_convention} direction is {said.name.lower()}, the swipe's is "
            msg += d.name.lower()
            raise _bad(where, "gt_input_text", msg)
        return _new_action(where, "gt_bbox", t, point=start, end_point=end, direction=d)
    if box is not None and box[:2] == [0.0, 0.0] and t not in (ActionType.CLICK, ActionType.LONG_PRESS):
        box = None  # the NaviMaster evaluator's "no point" for text actions
    point = None if box is None else frame.point(*box[:2], "gt_bbox")
    if t in (ActionType.CLICK, ActionType.LONG_PRESS):
        if point is None:
            raise _bad(where, "gt_bbox", f"{name} needs a point, got none")
        return _new_action(where, "gt_bbox", t, point=point)
    if t in (ActionType.INPUT_TEXT, ActionType.OPEN_APP):
        if text is None:
            raise _bad(where, "gt_input_text", f"{name} needs the text, got none")
        if t is ActionType.OPEN_APP and point is not None:
            raise _bad(where, "gt_bbox", f"open_app takes no point, got {box}")
        return _new_action(where, "gt_bbox", t, point=point, text=text)
    if point is not None:
        raise _bad(where, "gt_bbox", f"{name} takes no point, got {box}")
    return _new_action(where, "gt_action", t)


def _target(row: dict[str, Any], frame: RowFrame, task_type: str, where: str):
    """(moveto Action, target box or None) of a robopoint (`gt`) or affordance (gt_bbox) row."""
    if task_type == "robopoint":
        v = _col(row, "gt", where)
        m = _GT_POINT.match(v.strip()) if isinstance(v, str) else None
        if m:
            v = [float(m[1]), float(m[2])]
        if not (isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int | float) for x in v)):
            raise _bad(where, "gt", f"expected the target point [x, y] or '(x, y)', got {v!r}")
        return _new_action(where, "gt", ActionType.MOVETO, point=frame.point(*v, "gt")), None
    box = _bbox(row, where)
    if box is None:
        raise _bad(where, "gt_bbox", "an affordance row needs a point or a box, got none")
    if len(box) == 2:
        return _new_action(where, "gt_bbox", ActionType.MOVETO, point=frame.point(*box, "gt_bbox")), None
    (x0, y0), (x1, y1) = frame.point(*box[:2], "gt_bbox"), frame.point(*box[2:], "gt_bbox")
    if x0 > x1 or y0 > y1:
        raise _bad(where, "gt_bbox", f"box {box} is not [x0, y0, x1, y1] with x0 <= x1, y0 <= y1")
    centre = ((x0 + x1) / 2, (y0 + y1) / 2)
    return _new_action(where, "gt_bbox", ActionType.MOVETO, point=centre), (x0, y0, x1, y1)


def _image(
    row: dict[str, Any], base: Path, where: str, lazy: bool
) -> tuple[np.ndarray, str | EncodedImage | None]:
    """The row's observation and, lazy, where its pixels stay (`Step.image_file`): the image is then a
    zero-stride placeholder of the size in its header (the bytes kept encoded, or the file on disk)."""
    v = _col(row, "image", where)
    where_col = f"{where}: column 'image'"
    path = data = None
    if isinstance(v, dict):  # the HF Image feature: {'bytes': …, 'path': …}
        if v.get("bytes"):
            data = bytes(v["bytes"])
        path = v.get("path")
    elif isinstance(v, bytes | bytearray):
        data = bytes(v)
    elif isinstance(v, str):
        path = v
    if data is None and (not isinstance(path, str) or not path):
        raise LoaderError(
            f"{where_col}: expected image bytes, {{'bytes': ...}} or a path, got {type(v).__name__}"
        )
    if not lazy:
        if data is not None:
            return decode_rgb(data, where_col), None
        try:
            return load_rgb(base / path), None  # an absolute path stays absolute
        except FileNotFoundError as e:
            raise LoaderError(f"{where_col}: {e}") from None
    source = EncodedImage(data, where_col) if data is not None else str(base / path)
    try:
        with Image.open(io.BytesIO(data) if data is not None else source) as im:
            w, h = im.size  # the header only: the pixels are decoded where a prompt is built
    except FileNotFoundError:
        raise LoaderError(f"{where_col}: missing screenshot {source}") from None
    except Exception as e:  # PIL raises several unrelated types for bad bytes
        raise LoaderError(f"{where_col}: cannot decode image: {e}") from None
    return np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (h, w, 3)), source


def _row(
    row: dict[str, Any],
    task_type: str,
    file: Path,
    i: int,
    source: str | None,
    convention: str,
    lazy: bool = False,
) -> Trajectory:
    where = f"{file} row {i}"
    kind = TASK_TYPES[task_type]
    instruction = _text(row, "instruction", where).replace("<image>", "").strip()
    if not instruction:
        raise _bad(where, "instruction", "is empty")
    image, image_file = _image(row, file.parent, where, lazy)
    frame = RowFrame(row, image.shape[1], image.shape[0], where)
    box = None
    if kind.task == "affordance":
        action, box = _target(row, frame, task_type, where)
    else:
        action = convert_action(
            row, frame, navigation=kind.task == "navigation", scroll_convention=convention, where=where
        )
    step_meta: dict[str, Any] = {"source_step": 0}
    history = row.get("history") if kind.history else None
    if history is not None:
        if not isinstance(history, str):
            raise _bad(where, "history", f"must be a string, got {type(history).__name__}")
        if history.strip():  # an empty history renders "None", as no history does
            step_meta["history_text"] = history
    meta: dict[str, Any] = {"task_type": task_type, "file": file.name, "row": i, "instruction_mode": "high"}
    if kind.task is not None:
        meta["task"] = kind.task
    meta.update({c: row[c] for c in _META_COLUMNS if isinstance(row.get(c), str)})
    step = Step(image=image, action=action, target_box=box, meta=step_meta, image_file=image_file)
    return Trajectory(instruction, kind.domain, [step], source or kind.source, f"{file.stem}-{i}", meta)


# ---- the loader ---------------------------------------------------------------------------------------


def _batches(file: Path, batch_size: int) -> Iterator[list[dict[str, Any]]]:
    import pyarrow as pa  # the only module that needs pyarrow
    import pyarrow.parquet as pq

    try:
        # Parquet decodes a whole row group at once (HF writes ~100 image rows per group); buffered, not
        # pre-buffered reads keep the raw column chunks from being held beside the decoded ones (measured:
        # a 200 MB row group peaks at ~480 MB instead of ~670 MB).
        pf = pq.ParquetFile(file, buffer_size=1 << 20, pre_buffer=False)
    except (pa.ArrowException, OSError) as e:
        raise LoaderError(f"{file}: not a readable parquet file: {e}") from None
    names = set(pf.schema_arrow.names)
    columns = [c for c in _COLUMNS if c in names]  # unread columns (verify_bbox, scale, …) stay on disk
    for batch in pf.iter_batches(batch_size=batch_size, columns=columns):
        yield batch.to_pylist()


def load_parquet(
    path: str | os.PathLike,
    *,
    source: str | None = None,
    scroll_convention: Literal["content", "finger"] = "content",
    task_types: Collection[str] | None = None,
    on_error: Literal["raise", "skip"] = "raise",
    stats: LoadStats | None = None,
    limit: int | None = None,
    batch_size: int = 64,
    lazy_images: bool = False,
) -> Iterator[Trajectory]:
    """Streams the rows of NaviMaster / GUI-R1 parquet files as one-step Trajectories (module docstring).

    Files are streamed: one row group is decoded at a time (only the known columns) and handed out in
    batches of `batch_size` rows, so a file of 20k screenshots is never held in memory at once; the peak is
    about one row group.

    Args:
      path: a .parquet file, a directory of them, or PATH@SPLIT (`parquet_files`).
      source: Trajectory.source of every row; None = the task type's (TASK_TYPES).
      scroll_convention: how gt_input_text names scroll directions: "content" (AndroidControl, §2.4) or
        "finger" (GUI-Odyssey, §1.3; flipped to the content direction).
      task_types: keep only rows of these task types (others are passed over, uncounted); None = all.
      on_error: "raise" a LoaderError on a row that cannot be mapped, or "skip" it (listed in
        `stats.skipped_episodes` as ("file:row", message)).
      stats: optional LoadStats filled in while iterating (episodes = steps = rows yielded).
      limit: stop after this many yielded rows.
      batch_size: rows decoded per batch.
      lazy_images: each observation a zero-stride placeholder of the size in its header, its encoded bytes
        (or its file) in `Step.image_file`; `samples.load_image` decodes it where a prompt is built (the
        trainer with several processes: each decodes only its own rows). A header that does not parse
        still fails here.
    Returns:
      An iterator of one-step Trajectories; episode_id = "<file stem>-<row index>".
    """
    if scroll_convention not in ("content", "finger"):
        raise ValueError(f"scroll_convention must be 'content' or 'finger', got {scroll_convention!r}")
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    unknown = set(task_types or ()) - set(TASK_TYPES)
    if unknown:
        raise ValueError(f"task_types: unknown {sorted(unknown)} (known: {list(TASK_TYPES)})")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    stats = stats if stats is not None else LoadStats()
    yielded = 0
    for file in parquet_files(path):
        i = -1
        for rows in _batches(file, batch_size):
            for row in rows:
                i += 1
                if limit is not None and yielded >= limit:
                    return
                try:
                    t = _text(row, "task_type", f"{file} row {i}").strip().lower()
                    if t not in TASK_TYPES:
                        raise LoaderError(
                            f"{file} row {i}: column 'task_type': unknown task type {row['task_type']!r} "
                            f"(known: {', '.join(TASK_TYPES)})"
                        )
                    if task_types is not None and t not in task_types:
                        continue
                    traj = _row(row, t, file, i, source, scroll_convention, lazy_images)
                except _DropRow as d:
                    stats.dropped_steps[d.args[0]] += 1
                    continue
                except LoaderError as e:
                    if on_error == "raise":
                        raise
                    stats.skipped_episodes.append((f"{file.name}:{i}", str(e)))
                    continue
                stats.episodes += 1
                stats.steps += 1
                yielded += 1
                yield traj
