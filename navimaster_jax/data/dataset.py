"""On-disk trajectory dataset: an append-only JSONL index plus PNG / .npy files, and a streaming reader.

Layout of a dataset directory::

    DIR/
      trajectories.jsonl          one JSON record per trajectory, one line each
      images/<key>/<i>.png        observation o_i, 8-bit RGB PNG
      depth/<key>/<i>.png         depth h_i, 16-bit grayscale PNG in millimetres (default `depth_format="png16"`:
                                  1 mm steps, 0–65.535 m, read back as float32 metres; ~10× smaller)
      depth/<key>/<i>.npy         ... or float32 metres (H, W), numpy .npy (`depth_format="npy"`, bit-exact)
      masks/<key>/<i>.png         target mask, 8-bit grayscale PNG, 255 = inside (read back as bool)

`<key>` is the (source, episode_id) pair made filename-safe plus a short hash, so two ids that sanitise to
the same string never share files. A record (one line) looks like::

    {"format": 1, "source": "gui_odyssey", "episode_id": "123", "instruction": "...", "domain": "gui",
     "meta": {...},
     "steps": [{"image": "images/<key>/0.png", "image_size": [W, H], "depth": null | "depth/<key>/0.png",
                "mask": null | "masks/<key>/0.png", "action": {...}, "thought": "...",
                "target_box": null | [x0, y0, x1, y1], "meta": {...}}, ...]}

All paths are relative to DIR. `action` is `Action.to_dict()`, the same JSON the prompts use:
`{"action": "click", "point": [x, y]}`, `{"action": "scroll", "start_point": [x, y], "end_point": [x, y]}`
or `{"action": "scroll", "direction": "down"}`, `{"action": "input_text", "text": ...}`,
`{"action": "open_app", "app_name": ...}`; read back with `action_from_dict`.

Crash safety: a trajectory's files are written first, then its line is appended with ONE `os.write` on an
O_APPEND descriptor and flushed. A crash therefore leaves at worst orphan image files (overwritten when the
episode is collected again) or a torn last line without its newline. The reader reports a torn line as an
error naming the file and line; a writer reopening the directory moves a torn tail into
`trajectories.jsonl.torn` (with a logged warning) before appending, so the next record is not glued to it.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import logging
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image

from navimaster_jax.actions import ActionType, Domain, action_from_dict
from navimaster_jax.data.trajectory import Step, Trajectory

FORMAT_VERSION = 1
INDEX_NAME = "trajectories.jsonl"
TORN_NAME = "trajectories.jsonl.torn"
_log = logging.getLogger(__name__)


class DatasetError(ValueError):
    """A malformed dataset record or file; the message names the file and line."""


@dataclasses.dataclass(frozen=True)
class SkippedRecord:
    """One record the reader skipped in `on_error="skip"` mode."""

    line: int
    reason: str


def episode_key(source: str, episode_id: str) -> str:
    """Filename-safe, collision-free directory name for a (source, episode_id) pair."""
    raw = f"{source}\x00{episode_id}"
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{source}__{episode_id}")[:80]
    return f"{safe}-{hashlib.sha1(raw.encode()).hexdigest()[:8]}"


def _index_lines(path: Path) -> Iterator[tuple[int, bytes, bool]]:
    """Yields (1-based line number, raw bytes without newline, complete?) for each line of the index."""
    with open(path, "rb") as f:
        for n, raw in enumerate(f, start=1):
            complete = raw.endswith(b"\n")
            yield n, raw.rstrip(b"\n"), complete


def _check_json(value: Any, where: str) -> None:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where} is not JSON-serialisable: {e}") from None


class DatasetWriter:
    """Appends trajectories to a dataset directory (created if missing); resumable.

    Usage::

        with DatasetWriter("data/emb") as w:
            for ep in episodes:
                if (ep.source, ep.episode_id) in w:   # already collected by an earlier run
                    continue
                w.append(ep)

    Args:
      root: dataset directory.
      overwrite_duplicates: if False (default) appending a key that is already present raises.
      png_compress_level: zlib level of the PNG files (0–9). 1 (default) encodes rendered 640×480 frames
        ~1.3× and noisy screenshots ~3.5× faster than PIL's 6 for files ~5–15 % larger; lossless either way.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        overwrite_duplicates: bool = False,
        png_compress_level: int = 1,
        depth_format: Literal["png16", "npy"] = "png16",
    ):
        if not 0 <= png_compress_level <= 9:
            raise ValueError(f"png_compress_level must be in 0..9, got {png_compress_level}")
        if depth_format not in ("png16", "npy"):
            raise ValueError(f"depth_format must be 'png16' or 'npy', got {depth_format!r}")
        self._depth_format = depth_format
        self._png = {"format": "PNG", "compress_level": png_compress_level}
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.index_path = self.root / INDEX_NAME
        self._overwrite = overwrite_duplicates
        self._keys: set[tuple[str, str]] = set()
        self._repair_torn_tail()
        if self.index_path.exists():
            # Keys of records already on disk; corrupt lines are the reader's business, but we refuse to
            # append to a directory whose index we cannot parse (it would hide the damage).
            for _traj_line, rec in _iter_raw_records(self.index_path, on_error="raise", skipped=[]):
                self._keys.add((rec["source"], rec["episode_id"]))
        self._fd = os.open(self.index_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def _repair_torn_tail(self) -> None:
        if not self.index_path.exists() or self.index_path.stat().st_size == 0:
            return
        with open(self.index_path, "rb+") as f:
            data = f.read()
            if data.endswith(b"\n"):
                return
            cut = data.rfind(b"\n") + 1  # 0 when the only line is torn
            with open(self.root / TORN_NAME, "ab") as torn:
                torn.write(data[cut:] + b"\n")
            f.truncate(cut)
        _log.warning(
            "%s: torn last record (%d bytes, a crashed writer) moved to %s",
            self.index_path,
            len(data) - cut,
            TORN_NAME,
        )

    def __contains__(self, key: tuple[str, str]) -> bool:
        return tuple(key) in self._keys

    def keys(self) -> set[tuple[str, str]]:
        """The (source, episode_id) pairs present (on disk before opening, plus those appended)."""
        return set(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def append(self, traj: Trajectory) -> None:
        """Writes one trajectory: its files first, then its index line in one write.

        Raises:
          DatasetError: duplicate key, bad image/depth/mask array, or non-JSON metadata (field named).
        """
        if self._fd < 0:
            raise DatasetError(f"{self.index_path}: writer is closed")
        key = (traj.source, traj.episode_id)
        if not isinstance(traj.source, str) or not isinstance(traj.episode_id, str):
            raise DatasetError(f"trajectory source/episode_id must be str, got {key!r}")
        if key in self._keys and not self._overwrite:
            raise DatasetError(f"{self.index_path}: duplicate trajectory key {key!r}")
        where = f"trajectory {key!r}"
        _check_json(traj.meta, f"{where}.meta")
        if not traj.steps:
            raise DatasetError(f"{where} has no steps")
        ek = episode_key(*key)
        steps = [self._write_step(ek, i, s, f"{where}.steps[{i}]") for i, s in enumerate(traj.steps)]
        record = {
            "format": FORMAT_VERSION,
            "source": traj.source,
            "episode_id": traj.episode_id,
            "instruction": traj.instruction,
            "domain": Domain(traj.domain).name.lower(),
            "meta": traj.meta,
            "steps": steps,
        }
        line = (json.dumps(record, ensure_ascii=False, allow_nan=False) + "\n").encode()
        view = memoryview(line)
        while view:  # os.write on a regular file writes everything in practice; loop to be sure
            view = view[os.write(self._fd, view) :]
        self._keys.add(key)

    def _write_step(self, ek: str, i: int, s: Step, where: str) -> dict[str, Any]:
        img = np.asarray(s.image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise DatasetError(f"{where}.image must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        rel_img = f"images/{ek}/{i}.png"
        (self.root / rel_img).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(self.root / rel_img, **self._png)
        rel_depth = rel_mask = None
        if s.depth is not None:
            depth = np.asarray(s.depth)
            if depth.shape != (h, w) or not np.issubdtype(depth.dtype, np.floating):
                raise DatasetError(
                    f"{where}.depth must be float (H, W)=({h}, {w}), got {depth.dtype} {depth.shape}"
                )
            if not np.all(np.isfinite(depth)) or depth.min(initial=0.0) < 0:
                raise DatasetError(f"{where}.depth must be finite and >= 0 metres")
            rel_depth = f"depth/{ek}/{i}.{'png' if self._depth_format == 'png16' else 'npy'}"
            (self.root / rel_depth).parent.mkdir(parents=True, exist_ok=True)
            if self._depth_format == "png16":
                mm = np.clip(np.rint(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
                Image.fromarray(mm).save(self.root / rel_depth, **self._png)
            else:
                np.save(self.root / rel_depth, depth.astype(np.float32), allow_pickle=False)
        if s.target_mask is not None:
            mask = np.asarray(s.target_mask)
            if mask.shape != (h, w):
                raise DatasetError(f"{where}.target_mask must be (H, W)=({h}, {w}), got {mask.shape}")
            rel_mask = f"masks/{ek}/{i}.png"
            (self.root / rel_mask).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.where(mask.astype(bool), 255, 0).astype(np.uint8)).save(
                self.root / rel_mask, **self._png
            )
        _check_json(s.meta, f"{where}.meta")
        box = None if s.target_box is None else [float(v) for v in s.target_box]
        if box is not None and len(box) != 4:
            raise DatasetError(f"{where}.target_box must have 4 values, got {s.target_box!r}")
        return {
            "image": rel_img,
            "image_size": [w, h],
            "depth": rel_depth,
            "mask": rel_mask,
            "action": s.action.to_dict(),
            "thought": s.thought,
            "target_box": box,
            "meta": s.meta,
        }

    def close(self) -> None:
        """Flushes and closes the index (idempotent)."""
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_REQUIRED = {"source": str, "episode_id": str, "instruction": str, "domain": str, "steps": list}
_STEP_REQUIRED = {"image": str, "action": dict}


def _validate(rec: Any) -> None:
    """Raises ValueError naming the first bad field of a parsed record."""
    if not isinstance(rec, dict):
        raise ValueError(f"record is {type(rec).__name__}, not an object")
    for k, t in _REQUIRED.items():
        if not isinstance(rec.get(k), t):
            raise ValueError(f"field {k!r} missing or not {t.__name__}")
    if rec["domain"] not in ("gui", "embodied"):
        raise ValueError(f"field 'domain' must be 'gui' or 'embodied', got {rec['domain']!r}")
    if not rec["steps"]:
        raise ValueError("field 'steps' is empty")
    for i, s in enumerate(rec["steps"]):
        if not isinstance(s, dict):
            raise ValueError(f"steps[{i}] is not an object")
        for k, t in _STEP_REQUIRED.items():
            if not isinstance(s.get(k), t):
                raise ValueError(f"steps[{i}].{k} missing or not {t.__name__}")
        try:
            action_from_dict(s["action"])
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"steps[{i}].action: {e}") from None


def _iter_raw_records(
    path: Path, *, on_error: str, skipped: list[SkippedRecord]
) -> Iterator[tuple[int, dict[str, Any]]]:
    """Parses and validates index lines; raises DatasetError or appends to `skipped`."""
    for n, raw, complete in _index_lines(path):
        reason = None
        if not complete:
            reason = "truncated record (no trailing newline: a writer crashed mid-line?)"
        elif not raw.strip():
            reason = "empty line"
        else:
            try:
                rec = json.loads(raw)
                _validate(rec)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                reason = f"corrupt JSON: {e}"
            except ValueError as e:
                reason = f"invalid record: {e}"
        if reason is not None:
            if on_error == "raise":
                raise DatasetError(f"{path}:{n}: {reason}")
            skipped.append(SkippedRecord(n, reason))
            continue
        yield n, rec


class DatasetReader:
    """Streams `Trajectory` objects from a dataset directory, one record at a time.

    Args:
      root: dataset directory (must contain trajectories.jsonl).
      on_error: "raise" (default): a corrupt/truncated record or a missing file raises DatasetError /
        FileNotFoundError naming the file and line. "skip": such records are skipped and listed in
        `.skipped` (line number and reason); nothing is dropped without a trace.
      load_images: if False, steps carry a (H, W, 3) zero-stride placeholder instead of the pixels (fast
        scans, e.g. for statistics; the placeholder has the right shape).
      lazy_images: placeholders of the shape read from the PNG header, with the file in `Step.image_file`, to
        be decoded when needed (`samples.load_image`: the trainer decodes only the prompts it builds).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        on_error: Literal["raise", "skip"] = "raise",
        load_images: bool = True,
        lazy_images: bool = False,
    ):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        self.root = Path(root)
        self.index_path = self.root / INDEX_NAME
        if not self.index_path.is_file():
            raise FileNotFoundError(f"dataset index not found: {self.index_path}")
        self.on_error = on_error
        self.load_images, self.lazy_images = load_images, lazy_images
        self.skipped: list[SkippedRecord] = []

    def records(self) -> Iterator[tuple[int, dict[str, Any]]]:
        """Yields (line number, validated raw record dict) without touching image files."""
        self.skipped = []
        seen: dict[tuple[str, str], int] = {}
        for n, rec in _iter_raw_records(self.index_path, on_error=self.on_error, skipped=self.skipped):
            key = (rec["source"], rec["episode_id"])
            if key in seen:
                reason = f"duplicate trajectory key {key!r} (first on line {seen[key]})"
                if self.on_error == "raise":
                    raise DatasetError(f"{self.index_path}:{n}: {reason}")
                self.skipped.append(SkippedRecord(n, reason))
                continue
            seen[key] = n
            yield n, rec

    def __iter__(self) -> Iterator[Trajectory]:
        for n, rec in self.records():
            try:
                yield self._decode(rec)
            except (FileNotFoundError, DatasetError) as e:
                if self.on_error == "raise":
                    raise type(e)(f"{self.index_path}:{n}: {e}") from None
                self.skipped.append(SkippedRecord(n, str(e)))

    def _file(self, rel: str) -> Path:
        path = self.root / rel
        if not path.is_file():
            raise FileNotFoundError(f"missing file {path}")
        return path

    def _decode(self, rec: dict[str, Any]) -> Trajectory:
        steps = []
        for i, s in enumerate(rec["steps"]):
            size, image_file = s.get("image_size"), None
            if self.lazy_images:  # the size from the PNG header; the pixels stay on disk
                image_file = str(self._file(s["image"]))
                with Image.open(image_file) as im:
                    hw = im.size[::-1]
            elif self.load_images:
                with Image.open(self._file(s["image"])) as im:
                    image = np.asarray(im.convert("RGB"))
                hw = image.shape[:2]
            else:
                hw = (size[1], size[0]) if size is not None else (0, 0)
            if size is not None and list(size) != [hw[1], hw[0]]:
                raise DatasetError(f"steps[{i}]: {s['image']} is {hw[1]}x{hw[0]}, record says {size}")
            if image_file is not None or not self.load_images:
                image = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (*hw, 3))
            depth = _read_depth(self._file(s["depth"])) if s.get("depth") else None
            mask = None
            if s.get("mask"):
                with Image.open(self._file(s["mask"])) as im:
                    mask = np.asarray(im.convert("L")) > 127
            box = s.get("target_box")
            steps.append(
                Step(
                    image=image,
                    action=action_from_dict(s["action"]),
                    thought=s.get("thought", ""),
                    depth=depth,
                    target_box=None if box is None else tuple(float(v) for v in box),
                    target_mask=mask,
                    meta=s.get("meta") or {},
                    image_file=image_file,
                )
            )
        return Trajectory(
            instruction=rec["instruction"],
            domain=Domain.GUI if rec["domain"] == "gui" else Domain.EMBODIED,
            steps=steps,
            source=rec["source"],
            episode_id=rec["episode_id"],
            meta=rec.get("meta") or {},
        )


def read_dataset(
    root: str | os.PathLike,
    *,
    on_error: Literal["raise", "skip"] = "raise",
    load_images: bool = True,
    lazy_images: bool = False,
) -> Iterator[Trajectory]:
    """Streams the trajectories of a dataset directory (see `DatasetReader`)."""
    return iter(DatasetReader(root, on_error=on_error, load_images=load_images, lazy_images=lazy_images))


def dataset_keys(root: str | os.PathLike) -> set[tuple[str, str]]:
    """The (source, episode_id) pairs stored in a dataset directory (empty if it has no index yet)."""
    if not (Path(root) / INDEX_NAME).is_file():
        return set()
    return {(r["source"], r["episode_id"]) for _, r in DatasetReader(root, on_error="skip").records()}


@dataclasses.dataclass
class DatasetSummary:
    """Counts of a dataset directory (no images are loaded)."""

    trajectories: int
    steps: int
    by_domain: dict[str, int]  # steps per domain
    by_source: dict[str, int]  # steps per source
    by_action: dict[str, dict[str, int]]  # domain -> action name -> steps
    skipped: list[SkippedRecord]


def summary(root: str | os.PathLike, *, on_error: Literal["raise", "skip"] = "raise") -> DatasetSummary:
    """Counts steps per domain, source and action type.

    Args:
      root: dataset directory.
      on_error: as in `DatasetReader`.
    Returns:
      A `DatasetSummary` (its `skipped` lists the records left out in skip mode).
    """
    reader = DatasetReader(root, on_error=on_error, load_images=False)
    n_traj = n_steps = 0
    by_domain: collections.Counter[str] = collections.Counter()
    by_source: collections.Counter[str] = collections.Counter()
    by_action: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    for _, rec in reader.records():
        n_traj += 1
        for s in rec["steps"]:
            n_steps += 1
            by_domain[rec["domain"]] += 1
            by_source[rec["source"]] += 1
            by_action[rec["domain"]][ActionType(action_from_dict(s["action"]).type).name.lower()] += 1
    return DatasetSummary(
        trajectories=n_traj,
        steps=n_steps,
        by_domain=dict(by_domain),
        by_source=dict(by_source),
        by_action={d: dict(c) for d, c in by_action.items()},
        skipped=list(reader.skipped),
    )


def _read_depth(path: Path) -> np.ndarray:
    """Depth in float32 metres from a 16-bit millimetre PNG or a float32 .npy."""
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    with Image.open(path) as im:
        mm = np.asarray(im)
    if mm.dtype != np.uint16 or mm.ndim != 2:
        raise DatasetError(f"{path}: depth PNG must be 16-bit grayscale, got {mm.dtype} {mm.shape}")
    return (mm.astype(np.float32) / np.float32(1000.0)).astype(np.float32)
