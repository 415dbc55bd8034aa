"""Sweep archives: a family's finished runs as one small, deterministic .tar.gz that can be committed, and
restored under any root so that the report rebuilds and the sweep resumes where it stopped.

A sweep root holds checkpoints and exports (tens of MB per run) that a report never reads. An archive keeps
only what the report and the runner's resume read (ARCHIVED_RUN_FILES per finished run, the family's
sweep.json, and each preparation's held-out evaluation of the start model, PREP_FILES), so a family of
two dozen runs is a few MB. The members are sorted and carry no timestamps or owners, and the gzip header
no mtime: archiving the same runs twice gives the same bytes, which keeps a committed archive's history
small.

`restore` writes an archive's runs under a root: a run that is already finished there with the same
results.json is left alone, one finished with a different results.json is a conflict (an error naming
it, nothing written), and an unfinished one (an interrupted run's checkpoints) gets the archived files, so
the runner then skips it as done. A twin reuse (results.json "reused_from", an absolute workdir) is
stored relative to the archived root and rewritten to the new root on restore.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import tarfile
from collections.abc import Callable, Sequence
from typing import Any

from navimaster_jax.workflows.sweeps.runs import RESULTS

MANIFEST = "ARCHIVE.json"
ARCHIVED_RUN_FILES = (
    RESULTS,
    "config.json",
    "metrics.jsonl",
    os.path.join("eval", "heldout.json"),
    os.path.join("eval", "results.json"),
    os.path.join("eval", "results.md"),
)
PREP_FILES = (os.path.join("eval", "heldout_before.json"),)
_REL_PREFIX = "<root>/"  # how a stored "reused_from" names the archived root


class ArchiveError(ValueError):
    """A corrupt archive, a conflict with a finished run, or a sweep root without finished runs."""


def _finished_runs(root: str, sweep: str) -> list[str]:
    """The family's finished run directories, relative to root ("<sweep>/<variant>/seed_<k>"), sorted."""
    sdir = os.path.join(root, sweep)
    out = []
    for variant in sorted(os.listdir(sdir)):
        vdir = os.path.join(sdir, variant)
        if variant.startswith(("_", ".")) or not os.path.isdir(vdir):
            continue
        for sd in sorted(os.listdir(vdir)):
            if sd.startswith("seed_") and os.path.isfile(os.path.join(vdir, sd, RESULTS)):
                out.append(os.path.join(sweep, variant, sd))
    return out


def _read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def _relative_results(results: dict[str, Any], root: str) -> dict[str, Any]:
    twin = results.get("reused_from")
    if isinstance(twin, str) and os.path.isabs(twin):
        rel = os.path.relpath(twin, root)
        if not rel.startswith(".."):
            results = dict(results, reused_from=_REL_PREFIX + rel)
    return results


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))  # mtime 0, uid/gid 0, no owner names: reproducible bytes


def archive(root: str, sweep: str, out: str) -> dict[str, Any]:
    """Writes the family `sweep`'s finished runs under `root` to the archive `out` (.tar.gz).

    Returns:
      The manifest: {"sweep", "runs": ["<variant>/seed_<k>", ...], "files": n}.
    Raises:
      ArchiveError: the root holds no family `sweep`, or it has no finished run.
    """
    sdir = os.path.join(root, sweep)
    if not os.path.isdir(sdir):
        raise ArchiveError(f"--sweeps: no family {sweep!r} under {root}")
    runs = _finished_runs(root, sweep)
    if not runs:
        raise ArchiveError(f"{sdir}: no finished run (no */seed_*/{RESULTS}) to archive")
    files: dict[str, bytes] = {}
    if os.path.isfile(os.path.join(sdir, "sweep.json")):
        with open(os.path.join(sdir, "sweep.json"), "rb") as f:
            files[os.path.join(sweep, "sweep.json")] = f.read()
    for run in runs:
        for name in ARCHIVED_RUN_FILES:
            path = os.path.join(root, run, name)
            if not os.path.isfile(path):
                continue
            if name == RESULTS:
                data = _relative_results(_read_json(path), os.path.abspath(root))
                files[os.path.join(run, name)] = json.dumps(data, indent=2, sort_keys=True).encode()
            else:
                with open(path, "rb") as f:
                    files[os.path.join(run, name)] = f.read()
    prep_root = os.path.join(root, "_prep")
    for fp in sorted(os.listdir(prep_root)) if os.path.isdir(prep_root) else []:
        for name in PREP_FILES:
            path = os.path.join(prep_root, fp, name)
            if os.path.isfile(path):
                with open(path, "rb") as f:
                    files[os.path.join("_prep", fp, name)] = f.read()
    manifest = {"sweep": sweep, "runs": [os.path.relpath(r, sweep) for r in runs], "files": len(files)}
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        _add(tar, MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())
        for name in sorted(files):
            _add(tar, name, files[name])
    with open(out + ".tmp", "wb") as f, gzip.GzipFile(fileobj=f, mode="wb", mtime=0, filename="") as gz:
        gz.write(buf.getvalue())
    os.replace(out + ".tmp", out)
    return manifest


def _read_archive(path: str) -> tuple[dict[str, Any], dict[str, bytes]]:
    try:
        with tarfile.open(path, mode="r:gz") as tar:
            members = {}
            for m in tar.getmembers():
                parts = m.name.split("/")
                if not m.isfile() or os.path.isabs(m.name) or ".." in parts:
                    raise ArchiveError(f"{path}: member {m.name!r} is not a plain relative file")
                members[m.name] = tar.extractfile(m).read()
    except (tarfile.TarError, OSError, EOFError) as e:
        raise ArchiveError(f"{path}: not a readable sweep archive ({e})") from e
    if MANIFEST not in members:
        raise ArchiveError(f"{path}: no {MANIFEST} (not written by sweep_archive.py)")
    try:
        manifest = json.loads(members.pop(MANIFEST))
        sweep, runs = manifest["sweep"], manifest["runs"]
    except (ValueError, KeyError, TypeError) as e:
        raise ArchiveError(f"{path}: {MANIFEST} is corrupt ({e})") from e
    for run in runs:
        if os.path.join(sweep, run, RESULTS) not in members:
            raise ArchiveError(f"{path}: run {run!r} is listed in {MANIFEST} but its {RESULTS} is missing")
    return manifest, members


def restore(path: str, root: str) -> dict[str, Any]:
    """Writes the archive's runs under `root` (module docstring: finished runs kept, conflicts refused).

    Returns:
      {"sweep", "restored": [runs written], "kept": [runs already finished there, identical]}.
    Raises:
      ArchiveError: a corrupt archive, or a finished run under root whose results.json differs.
    """
    manifest, members = _read_archive(path)
    sweep = manifest["sweep"]
    root_abs = os.path.abspath(root)
    for name, data in list(members.items()):
        if name.endswith("/" + RESULTS) and name.startswith(sweep + "/"):
            res = json.loads(data)
            twin = res.get("reused_from")
            if isinstance(twin, str) and twin.startswith(_REL_PREFIX):
                res["reused_from"] = os.path.join(root_abs, twin[len(_REL_PREFIX) :])
            members[name] = json.dumps(res, indent=2, sort_keys=True).encode()
    kept, restored, conflicts = [], [], []
    for run in manifest["runs"]:
        dest = os.path.join(root, sweep, run, RESULTS)
        if os.path.isfile(dest):
            same = _read_json(dest) == json.loads(members[os.path.join(sweep, run, RESULTS)])
            (kept if same else conflicts).append(run)
        else:
            restored.append(run)
    if conflicts:
        raise ArchiveError(
            f"{path}: finished runs under {root} differ from the archive's: {', '.join(conflicts)} "
            "(remove them or restore into another root)"
        )
    skip = {os.path.join(sweep, run) for run in kept}
    for name in sorted(members):
        if any(name.startswith(s + "/") for s in skip):
            continue
        dest = os.path.join(root, name)
        if name.startswith("_prep/") and os.path.isfile(dest):
            continue  # the preparation's own evaluation stays (the same held-out set by its fingerprint)
        if name == os.path.join(sweep, "sweep.json") and os.path.isfile(dest):
            continue
        if name.endswith("/" + RESULTS):
            continue  # written last, per run, below: the DONE marker
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        with open(dest, "wb") as f:
            f.write(members[name])
    for run in restored:
        dest = os.path.join(root, sweep, run, RESULTS)
        with open(dest + ".tmp", "wb") as f:
            f.write(members[os.path.join(sweep, run, RESULTS)])
        os.replace(dest + ".tmp", dest)
    return {"sweep": sweep, "restored": restored, "kept": kept}


def archive_all(root: str, out_dir: str, sweeps: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """archive() for each named family (default: every family under root with a finished run) into
    out_dir/<sweep>.tar.gz."""
    if not os.path.isdir(root):
        raise ArchiveError(f"--root: sweep root not found: {root}")
    if sweeps is None:
        sweeps = [
            s
            for s in sorted(os.listdir(root))
            if not s.startswith(("_", "."))
            and s != "report"
            and os.path.isdir(os.path.join(root, s))
            and _finished_runs(root, s)
        ]
    return [archive(root, s, os.path.join(out_dir, f"{s}.tar.gz")) for s in sweeps]


def archive_after(
    root: str, sweep: str, out_dir: str, log: Callable[[str], None] = print
) -> Callable[[Any], None]:
    """The runner's on_done callback of `experiments/sweep.py --archive=DIR`: rewrites DIR/<sweep>.tar.gz
    with every finished run of the family after each run that finishes."""
    target = os.path.join(out_dir, f"{sweep}.tar.gz")

    def on_done(run: Any) -> None:
        m = archive(root, sweep, target)
        log(f"[sweep] {run.variant}/seed_{run.seed}: archived ({len(m['runs'])} runs in {target})")

    return on_done
