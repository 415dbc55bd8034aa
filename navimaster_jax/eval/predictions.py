"""Predictions keyed by record id: collection from an agent, JSONL storage, alignment, parsing.

Every evaluator works on `{record_id: Prediction}`; nothing is aligned by position. (NaviMaster's embodied
scripts pair answers with questions by line order, so one skipped or empty answer shifts every later
one — official_code.md §5.3.) `align` reports the ids a prediction set lacks (scored as unparsable: 0)
and the ids it has beyond the records (ignored), so a partial or foreign file is visible in the report.

File format (one line per prediction):
    {"id": "<record id>", "text": "<raw response>", "scale": [sx, sy]}
`scale` is the frame the answer's pixels live in (x_answer = sx · x_original); it defaults to [1, 1].
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
from collections.abc import Iterable, Mapping, Sequence

from tqdm import tqdm

from navimaster_jax.actions import Action, ParseStatus, in_original_frame, parse_response
from navimaster_jax.eval.agents import Agent, Query, Response

__all__ = [
    "Alignment",
    "align",
    "collect_responses",
    "load_predictions",
    "parse_prediction",
    "save_predictions",
]


def collect_responses(
    queries: Iterable[Query],
    agent: Agent,
    batch_size: int = 8,
    *,
    progress: bool = False,
    desc: str = "",
    total: int | None = None,
) -> dict[str, Response]:
    """Asks `agent` for every query, `batch_size` at a time (a lazy iterable is consumed chunk by chunk, so
    images can be loaded per batch).

    Args:
      queries: the queries (unique record ids).
      agent: the agent.
      batch_size: queries per `agent.act` call.
      progress: show a progress bar.
      desc: the bar's label.
      total: the bar's length when `queries` has no len().

    Returns:
      record id → Response.

    Raises:
      ValueError: on duplicate record ids or when the agent returns the wrong number of responses.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if total is None and isinstance(queries, Sequence):
        total = len(queries)
    out: dict[str, Response] = {}
    bar = tqdm(total=total, desc=desc, disable=not progress, leave=False)
    it, seen = iter(queries), set()
    while part := list(itertools.islice(it, batch_size)):
        for q in part:
            if q.record_id in seen:
                raise ValueError(f"duplicate record id {q.record_id!r}")
            seen.add(q.record_id)
        got = agent.act(part)
        if len(got) != len(part):
            raise ValueError(f"agent {agent.name!r} returned {len(got)} responses for {len(part)} queries")
        for q, r in zip(part, got):
            out[q.record_id] = r
        bar.update(len(part))
    bar.close()
    return out


def save_predictions(path: str | os.PathLike, preds: Mapping[str, Response]) -> None:
    """Writes predictions as JSONL (sorted by id)."""
    with open(path, "w", encoding="utf-8") as f:
        for rid in sorted(preds):
            r = preds[rid]
            f.write(
                json.dumps({"id": rid, "text": r.text, "scale": list(r.scale_xy)}, ensure_ascii=False) + "\n"
            )


def load_predictions(path: str | os.PathLike) -> dict[str, Response]:
    """Reads a predictions JSONL file.

    Raises:
      FileNotFoundError: naming the file.
      ValueError: naming the file and line of a malformed or duplicated entry.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"predictions file not found: {path}")
    out: dict[str, Response] = {}
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{n}"
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{where}: not JSON ({e})") from None
            if (
                not isinstance(d, dict)
                or not isinstance(d.get("id"), str | int)
                or not isinstance(d.get("text"), str)
            ):
                raise ValueError(f"{where}: needs 'id' (str) and 'text' (str)")
            scale = d.get("scale", [1.0, 1.0])
            if (
                not isinstance(scale, list)
                or len(scale) != 2
                or not all(isinstance(v, int | float) and v > 0 for v in scale)
            ):
                raise ValueError(f"{where}: 'scale' must be [sx, sy] of positive numbers, got {scale!r}")
            rid = str(d["id"])
            if rid in out:
                raise ValueError(f"{where}: duplicate id {rid!r}")
            out[rid] = Response(d["text"], (float(scale[0]), float(scale[1])))
    return out


@dataclasses.dataclass
class Alignment:
    """Predictions matched to records by id.

    Attributes:
      by_id: record id → Response for the records that have one.
      missing: record ids without a prediction (scored as unparsable).
      extra: prediction ids that name no record (ignored).
    """

    by_id: dict[str, Response]
    missing: list[str]
    extra: list[str]

    def report(self, limit: int = 10) -> dict[str, object]:
        """Counts and the first `limit` ids of each kind, for results.json."""
        return {
            "missing": len(self.missing),
            "extra": len(self.extra),
            "missing_ids": self.missing[:limit],
            "extra_ids": self.extra[:limit],
        }


def align(record_ids: Iterable[str], preds: Mapping[str, Response]) -> Alignment:
    """Matches predictions to records by id (see the module docstring)."""
    ids = list(record_ids)
    known = set(ids)
    return Alignment(
        {i: preds[i] for i in ids if i in preds},
        [i for i in ids if i not in preds],
        sorted(i for i in preds if i not in known),
    )


def parse_prediction(resp: Response | None) -> tuple[ParseStatus | None, Action | None]:
    """Parses a response and maps it to the original frame (`actions.in_original_frame`: an answer whose points
    overflow there is BAD_COORDINATE); (None, None) for a missing prediction."""
    if resp is None:
        return None, None
    p = in_original_frame(parse_response(resp.text), resp.scale_xy)
    return p.status, p.action
