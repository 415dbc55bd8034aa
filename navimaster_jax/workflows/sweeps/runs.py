"""One sweep run's record: its spec (JSON-serialisable, so a subprocess can rebuild it) and its results file."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from typing import Any

RESULTS = "results.json"


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything one run needs; JSON-serialisable so a subprocess can rebuild it."""

    config: str  # "configs/x.py[:arg]"
    sweep: str
    variant: str
    seed: int  # k of seed_<k>
    overrides: Mapping[str, Any]
    set_overrides: Mapping[str, Any]  # --set, applied to every variant before its own overrides
    workdir: str
    eval_config: str = ""  # "" = the config module's get_eval_config(arg); "none" = no evaluation
    eval_set: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    prep: Mapping[str, str] | None = (
        None  # the workflow's shared preparation (stand-in: standin, warm, train, heldout)
    )

    @property
    def where(self) -> str:
        return f"sweep {self.sweep!r}, variant {self.variant!r}"


def label(run: RunSpec) -> str:
    """The run's name in logs and summaries: "variant/seed_k"."""
    return f"{run.variant}/seed_{run.seed}"


def family_dirs(root: str) -> list[str]:
    """The sweep families under a root (sorted): its directories but `_*` / `.*` (the shared preparation,
    the compile cache) and `report`."""
    return [
        s
        for s in sorted(os.listdir(root))
        if not s.startswith(("_", ".")) and s != "report" and os.path.isdir(os.path.join(root, s))
    ]


def read_json(path: str) -> Any:
    """The JSON file's content, or None when there is no such file."""
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def read_results(workdir: str) -> dict[str, Any] | None:
    """The run's results.json, or None when the run has not finished."""
    return read_json(os.path.join(workdir, RESULTS))


def write_json(path: str, obj: Any) -> None:
    """Writes JSON atomically (temp file + rename)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
    os.replace(path + ".tmp", path)
