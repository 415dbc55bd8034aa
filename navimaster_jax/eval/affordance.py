"""Spatial-affordance pointing: Where2Place, RoboSpatial (context), RefSpatial, RoboRefIt (testA) and the
simulator's own affordance samples, scored by the mask value at the predicted point.

Score of one record (NaviMaster's summarize_vqa_*.py, eval_protocols.md §5): the mean, over the predicted
points, of the mask value at the point, 0 for a point off the image; no point → 0. The benchmark score
SR is the mean over records, in percent. Points arrive in original-image pixels (predictions.parse_prediction → actions.in_original_frame)
and are rescaled to the mask's resolution when the mask is stored at another size.

Mask handling per dataset (`mask_mode`):
  * "soft": channel 0 (or the grey level) / 255, no threshold — Where2Place (JPEG masks, ≈0.98–1 inside),
    RoboSpatial and RefSpatial, as NaviMaster's summarizers do;
  * "binary": grey level > 0 — RoboRefIt (NaviMaster converts to L and thresholds) and the simulator's
    boolean masks.

Points: the answer is parsed with `actions.parse_response` (any action with a point). When that fails,
NaviMaster's `text2pts` regex `\\{.*\\[(\\d+),\\s*(\\d+)]\\s*.*\\}` over the whole response is the fallback
(one point per line; counted as `regex_fallback`). Every prediction is keyed by record id — NaviMaster's
line-order alignment (and its RoboSpatial null-mask shift) is not reproduced: a null-mask RoboSpatial
record is skipped at load time and counted, never shifts another.

Prompts: the question followed by our spatial-referring suffix (prompts.SPATIAL_REFERRING_SUFFIX); the
datasets' own output-format sentences ("Your answer should be formatted as …", RefSpatial's `suffix`)
are dropped, as NaviMaster replaces them with its own.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data.samples import Sample
from navimaster_jax.eval.agents import Query, Response
from navimaster_jax.eval.predictions import align, parse_prediction

__all__ = [
    "BENCHMARKS",
    "AffordanceRecord",
    "affordance_metrics",
    "load_refspatial",
    "load_roborefit",
    "load_robospatial",
    "load_where2place",
    "mask_score",
    "oracle_point",
    "predicted_points",
    "queries",
    "read_mask",
    "sim_records",
]

BENCHMARKS = ("roborefit", "where2place", "robospatial", "refspatial", "affordance_sim")
_TEXT2PTS = re.compile(r"\{.*\[(\d+),\s*(\d+)]\s*.*\}")
_FORMAT_SENTENCE = re.compile(r"\s*Your answer should be formatted.*$", re.DOTALL)


@dataclasses.dataclass
class AffordanceRecord:
    """One pointing question.

    Attributes:
      record_id: unique id within the benchmark.
      benchmark: one of BENCHMARKS.
      question: the question text (format sentences removed).
      image: uint8 (H, W, 3), or the path of the image file (loaded per batch).
      mask: float32 (Hm, Wm) in [0, 1] (already thresholded or soft), or the mask file path.
      mask_mode: "soft" or "binary" (how a mask file is read).
    """

    record_id: str
    benchmark: str
    question: str
    image: np.ndarray | Path
    mask: np.ndarray | Path
    mask_mode: str = "soft"

    def load_image(self) -> np.ndarray:
        if isinstance(self.image, np.ndarray):
            return self.image
        if not self.image.is_file():
            raise FileNotFoundError(f"{self.benchmark} record {self.record_id}: missing image {self.image}")
        with Image.open(self.image) as im:
            return np.asarray(im.convert("RGB"))

    def load_mask(self) -> np.ndarray:
        if isinstance(self.mask, np.ndarray):
            return self.mask.astype(np.float32)
        return read_mask(self.mask, self.mask_mode, where=f"{self.benchmark} record {self.record_id}")


def read_mask(path: Path, mode: str, where: str = "") -> np.ndarray:
    """Reads a mask file as float32 (H, W) in [0, 1] with the dataset's handling (module docstring)."""
    if mode not in ("soft", "binary"):
        raise ValueError(f"mask_mode must be 'soft' or 'binary', got {mode!r}")
    if not Path(path).is_file():
        raise FileNotFoundError(f"{where}: missing mask {path}")
    with Image.open(path) as im:
        if mode == "binary":
            return (np.asarray(im.convert("L")) > 0).astype(np.float32)
        arr = np.asarray(im.convert("RGB") if im.mode not in ("L", "I", "I;16") else im)
    arr = arr[..., 0] if arr.ndim == 3 else arr
    return (arr.astype(np.float32) / 255.0).clip(0.0, 1.0)


def _clean(question: str) -> str:
    return _FORMAT_SENTENCE.sub("", question).strip()


def _read_json(path: Path, what: str):
    if not path.is_file():
        raise FileNotFoundError(f"{what} question file not found: {path}")
    with open(path, encoding="utf-8") as f:
        if path.suffix == ".jsonl":
            return [json.loads(line) for line in f if line.strip()]
        return json.load(f)


def _field(rec, key: str, where: str):
    if not isinstance(rec, Mapping) or key not in rec:
        raise ValueError(f"{where}: missing field {key!r}")
    return rec[key]


def load_where2place(
    root: str | Path, questions: str = "point_questions.jsonl", limit: int | None = None
) -> list[AffordanceRecord]:
    """Where2Place: ROOT/point_questions.jsonl (question_id, image, text), ROOT/images/<image>, and
    ROOT/masks/{line index:02d}.jpg (the dataset indexes masks by the question file's line order)."""
    root = Path(root)
    out = []
    for idx, rec in enumerate(_read_json(root / questions, "Where2Place")):
        where = f"{root / questions} line {idx + 1}"
        rid = str(rec.get("question_id", idx)) if isinstance(rec, Mapping) else str(idx)
        out.append(
            AffordanceRecord(
                rid,
                "where2place",
                _clean(str(_field(rec, "text", where))),
                root / "images" / str(_field(rec, "image", where)),
                root / "masks" / f"{idx:02d}.jpg",
                "soft",
            )
        )
    return out[:limit]


def load_robospatial(
    root: str | Path,
    annotations: str = "annotations.json",
    category: str = "context",
    limit: int | None = None,
    skipped: list[str] | None = None,
) -> list[AffordanceRecord]:
    """RoboSpatial-Home (NaviMaster's layout): ROOT/annotations.json, a list of {img, question, mask,
    category?}; only `category` rows when the field is present. Rows with a null mask cannot be scored:
    they are left out and their ids appended to `skipped`."""
    root = Path(root)
    out = []
    for idx, rec in enumerate(_read_json(root / annotations, "RoboSpatial")):
        where = f"{root / annotations} item {idx}"
        if isinstance(rec, Mapping) and rec.get("category", category) != category:
            continue
        rid = str(rec.get("id", idx)) if isinstance(rec, Mapping) else str(idx)
        mask = _field(rec, "mask", where)
        if mask is None:
            if skipped is not None:
                skipped.append(rid)
            continue
        out.append(
            AffordanceRecord(
                rid,
                "robospatial",
                _clean(str(_field(rec, "question", where))),
                root / str(_field(rec, "img", where)),
                root / str(mask),
                "soft",
            )
        )
    return out[:limit]


def load_refspatial(
    root: str | Path, split: str = "Unseen", limit: int | None = None
) -> list[AffordanceRecord]:
    """RefSpatial-Bench: ROOT/<split>/question.json, a list of {id, prompt, suffix, rgb_path, mask_path}
    (paths relative to the split folder); NaviMaster evaluates Unseen only."""
    base = Path(root) / split
    out = []
    for idx, rec in enumerate(_read_json(base / "question.json", "RefSpatial")):
        where = f"{base / 'question.json'} item {idx}"
        rid = f"{split}/{_field(rec, 'id', where)}"
        out.append(
            AffordanceRecord(
                rid,
                "refspatial",
                _clean(str(_field(rec, "prompt", where))),
                base / str(_field(rec, "rgb_path", where)),
                base / str(_field(rec, "mask_path", where)),
                "soft",
            )
        )
    return out[:limit]


def load_roborefit(
    root: str | Path, split: str = "testA", limit: int | None = None
) -> list[AffordanceRecord]:
    """RoboRefIt: ROOT/final_dataset/<split>/roborefit_<split>.json, a list of {text, rgb_path, mask_path,
    num?} with paths relative to ROOT; masks binarised (> 0)."""
    root = Path(root)
    qfile = root / "final_dataset" / split / f"roborefit_{split}.json"
    out = []
    for idx, rec in enumerate(_read_json(qfile, "RoboRefIt")):
        where = f"{qfile} item {idx}"
        rid = str(rec.get("num", idx)) if isinstance(rec, Mapping) else str(idx)
        out.append(
            AffordanceRecord(
                rid,
                "roborefit",
                str(_field(rec, "text", where)).strip(),
                root / str(_field(rec, "rgb_path", where)),
                root / str(_field(rec, "mask_path", where)),
                "binary",
            )
        )
    ids = [r.record_id for r in out]
    if len(set(ids)) != len(ids):  # `num` is optional and may repeat: fall back to positions in the file
        out = [dataclasses.replace(r, record_id=str(i)) for i, r in enumerate(out)]
    return out[:limit]


def oracle_point(mask: np.ndarray, image_size: tuple[int, int]) -> tuple[float, float]:
    """A best-scoring point: among the pixels of maximal mask value, the one nearest their centroid, as the
    centre of that mask pixel mapped to image pixels. An all-zero mask gives the image centre."""
    hm, wm = mask.shape
    w, h = image_size
    top = mask >= mask.max()
    if mask.max() <= 0:
        return float(w // 2), float(h // 2)
    rows, cols = np.nonzero(top)
    k = int(np.argmin((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2))
    return (cols[k] + 0.5) * w / wm, (rows[k] + 0.5) * h / hm


def queries(records: Sequence[AffordanceRecord]) -> Iterator[Query]:
    """Queries of the records, images loaded lazily; `sample.action` is moveto(oracle point)."""
    for r in records:
        img = r.load_image()
        h, w = img.shape[:2]
        action = Action(ActionType.MOVETO, point=oracle_point(r.load_mask(), (w, h)))
        s = Sample(r.question, [], img, action, Domain.EMBODIED, "affordance", r.benchmark, r.record_id, 0)
        yield Query(r.record_id, s)


def predicted_points(resp: Response | None) -> tuple[list[tuple[float, float]], str]:
    """Points of a response in original pixels and how they were found ("parsed", "regex", "none")."""
    if resp is None:
        return [], "none"
    _, act = parse_prediction(resp)
    if act is not None and act.point is not None:
        return [act.point], "parsed"
    sx, sy = resp.scale_xy
    pts = [(int(x) / sx, int(y) / sy) for x, y in _TEXT2PTS.findall(resp.text)]
    return pts, ("regex" if pts else "none")


def mask_score(points: Sequence[tuple[float, float]], mask: np.ndarray, image_size: tuple[int, int]) -> float:
    """Mean mask value at the points (original-image pixels, rescaled to the mask); 0 off-image / no point."""
    if not points:
        return 0.0
    hm, wm = mask.shape
    w, h = image_size
    vals = []
    for x, y in points:
        xm, ym = x * wm / w, y * hm / h
        inside = 0 <= xm < wm and 0 <= ym < hm
        vals.append(float(mask[int(ym), int(xm)]) if inside else 0.0)
    return float(np.mean(vals))


def affordance_metrics(
    records: Sequence[AffordanceRecord], preds: Mapping[str, Response]
) -> tuple[dict, dict]:
    """SR (%) of a benchmark and per-record scores.

    Returns:
      ({"SR", "n", "unparsed", "regex_fallback", "off_image", "alignment"}, {record id: score}).
    """
    al = align([r.record_id for r in records], preds)
    scores: dict[str, float] = {}
    counts = {"none": 0, "regex": 0, "off_image": 0}
    for r in records:
        pts, how = predicted_points(al.by_id.get(r.record_id))
        mask = r.load_mask()
        if isinstance(r.image, np.ndarray):
            h, w = r.image.shape[:2]
        else:
            with Image.open(r.image) as im:
                w, h = im.size
        counts[how] = counts.get(how, 0) + 1
        counts["off_image"] += sum(not (0 <= x < w and 0 <= y < h) for x, y in pts)
        scores[r.record_id] = mask_score(pts, mask, (w, h))
    n = len(records)
    metrics = {
        "SR": 100.0 * float(np.mean(list(scores.values()))) if n else None,
        "n": n,
        "unparsed": counts["none"],
        "regex_fallback": counts["regex"],
        "off_image": counts["off_image"],
        "alignment": al.report(),
    }
    return metrics, scores


def sim_records(trajectories: Sequence[Any]) -> list[AffordanceRecord]:
    """Records of the simulator's one-step affordance trajectories (eval/heldout.py): binary target masks."""
    return [
        AffordanceRecord(t.episode_id, "affordance_sim", t.instruction, t.steps[0].image,
                         t.steps[0].target_mask.astype(np.float32), "binary")
        for t in trajectories
    ]  # fmt: skip
