"""Sweep archives: finished runs as small, deterministic files that can be committed, and restored under any
root so that the report rebuilds and the sweep resumes where it stopped.

A sweep root holds checkpoints and exports (tens of MB per run) that a report never reads. An archive keeps
only what the report and the runner's resume read, one file per finished run, so a run is written once and
a committed archive's history grows by the new runs only::

    DIR/<sweep>/sweep.json                   the family's expansion (variants, overrides, seeds)
    DIR/<sweep>/<variant>/seed_<k>.tar.gz    ARCHIVED_RUN_FILES of one finished run, relative to its workdir
    DIR/_prep/<fingerprint>.tar.gz           PREP_FILES of one preparation (the start model's held-out answers)

The members are sorted and carry no timestamps or owners, and the gzip header no mtime: archiving the same
run twice gives the same bytes, and an unchanged run's file is not rewritten.

`restore` writes an archive directory's runs under a root: a run already finished there with the same
results.json is left alone, one finished with a different results.json is a conflict (an error naming
it, nothing written), and an unfinished one (an interrupted run's checkpoints) gets the archived files with
its results.json last, so the runner then skips it as done. A twin reuse (results.json "reused_from", an
absolute workdir) is stored relative to the archived root and rewritten to the new root on restore.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import tarfile
from collections.abc import Callable, Sequence
from typing import Any

from navimaster_jax.workflows.sweeps.runs import RESULTS, family_dirs

ARCHIVED_RUN_FILES = (
    RESULTS,
    "config.json",
    "metrics.jsonl",
    os.path.join("eval", "heldout.json"),
    os.path.join("eval", "results.json"),
    os.path.join("eval", "results.md"),
)
PREP_FILES = (os.path.join("eval", "heldout_before.json"),)
SUFFIX = ".tar.gz"
_REL_PREFIX = "<root>/"  # how a stored "reused_from" names the archived root


class ArchiveError(ValueError):
    """A corrupt archive, a conflict with a finished run, or a sweep root without finished runs."""


def _finished_runs(root: str, sweep: str) -> list[str]:
    """The family's finished runs as "<variant>/seed_<k>", sorted."""
    sdir = os.path.join(root, sweep)
    out = []
    for variant in sorted(os.listdir(sdir)):
        vdir = os.path.join(sdir, variant)
        if variant.startswith(("_", ".")) or not os.path.isdir(vdir):
            continue
        for sd in sorted(os.listdir(vdir)):
            if sd.startswith("seed_") and os.path.isfile(os.path.join(vdir, sd, RESULTS)):
                out.append(f"{variant}/{sd}")
    return out


def _read(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def _tar_bytes(files: dict[str, bytes]) -> bytes:
    """A gzipped tar of `files` (name → bytes) with sorted members, no timestamps and no owners."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name in sorted(files):
            info = tarfile.TarInfo(name)
            info.size = len(files[name])
            info.mode = 0o644
            tar.addfile(info, io.BytesIO(files[name]))
    out = io.BytesIO()
    with gzip.GzipFile(fileobj=out, mode="wb", mtime=0, filename="") as gz:
        gz.write(buf.getvalue())
    return out.getvalue()


def _write_if_changed(path: str, data: bytes) -> bool:
    """Writes `data` atomically unless the file already holds it; True if written."""
    if os.path.isfile(path) and _read(path) == data:
        return False
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "wb") as f:
        f.write(data)
    os.replace(path + ".tmp", path)
    return True


def _untar(path: str) -> dict[str, bytes]:
    try:
        with tarfile.open(path, mode="r:gz") as tar:
            members = {}
            for m in tar.getmembers():
                if not m.isfile() or os.path.isabs(m.name) or ".." in m.name.split("/"):
                    raise ArchiveError(f"{path}: member {m.name!r} is not a plain relative file")
                members[m.name] = tar.extractfile(m).read()
    except (tarfile.TarError, OSError, EOFError) as e:
        raise ArchiveError(f"{path}: not a readable sweep archive ({e})") from e
    return members


def _run_files(root: str, sweep: str, run: str) -> dict[str, bytes]:
    workdir = os.path.join(root, sweep, run)
    files = {}
    for name in ARCHIVED_RUN_FILES:
        path = os.path.join(workdir, name)
        if not os.path.isfile(path):
            continue
        if name == RESULTS:
            with open(path) as f:
                results = json.load(f)
            twin = results.get("reused_from")
            if isinstance(twin, str) and os.path.isabs(twin):
                rel = os.path.relpath(twin, os.path.abspath(root))
                if not rel.startswith(".."):
                    results["reused_from"] = _REL_PREFIX + rel
            files[name] = json.dumps(results, indent=2, sort_keys=True).encode()
        else:
            files[name] = _read(path)
    return files


def archive(root: str, sweep: str, out_dir: str) -> dict[str, Any]:
    """Archives the family `sweep`'s finished runs under `root` into `out_dir` (module docstring layout),
    with every preparation's PREP_FILES.

    Returns:
      {"sweep", "runs": ["<variant>/seed_<k>", ...], "written": [files rewritten, relative to out_dir]}.
    Raises:
      ArchiveError: the root holds no family `sweep`, or it has no finished run.
    """
    sdir = os.path.join(root, sweep)
    if not os.path.isdir(sdir):
        raise ArchiveError(f"--sweeps: no family {sweep!r} under {root}")
    runs = _finished_runs(root, sweep)
    if not runs:
        raise ArchiveError(f"{sdir}: no finished run (no */seed_*/{RESULTS}) to archive")
    outputs = {}
    if os.path.isfile(os.path.join(sdir, "sweep.json")):
        outputs[os.path.join(sweep, "sweep.json")] = _read(os.path.join(sdir, "sweep.json"))
    for run in runs:
        outputs[os.path.join(sweep, run + SUFFIX)] = _tar_bytes(_run_files(root, sweep, run))
    prep_root = os.path.join(root, "_prep")
    for fp in sorted(os.listdir(prep_root)) if os.path.isdir(prep_root) else []:
        paths = [os.path.join(prep_root, fp, n) for n in PREP_FILES]
        if all(os.path.isfile(p) for p in paths):
            outputs[os.path.join("_prep", fp + SUFFIX)] = _tar_bytes(
                {n: _read(p) for n, p in zip(PREP_FILES, paths)}
            )
    written = [
        name for name in sorted(outputs) if _write_if_changed(os.path.join(out_dir, name), outputs[name])
    ]
    return {"sweep": sweep, "runs": runs, "written": written}


def archive_all(root: str, out_dir: str, sweeps: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """archive() for each named family (default: every family under root with a finished run)."""
    if not os.path.isdir(root):
        raise ArchiveError(f"--root: sweep root not found: {root}")
    if sweeps is None:
        sweeps = [s for s in family_dirs(root) if _finished_runs(root, s)]
    return [archive(root, s, out_dir) for s in sweeps]


def archive_after(
    root: str, sweep: str, out_dir: str, log: Callable[[str], None] = print
) -> Callable[[Any], None]:
    """The runner's on_done callback of `experiments/sweep.py --archive=DIR`: archives the family's finished
    runs (only new or changed files are written) after each run that finishes."""

    def on_done(run: Any) -> None:
        m = archive(root, sweep, out_dir)
        log(
            f"[sweep] {run.variant}/seed_{run.seed}: archived in {out_dir} ({len(m['runs'])} runs of {sweep})"
        )

    return on_done


def _archived_runs(archive_dir: str) -> list[tuple[str, str, str]]:
    """(sweep, "<variant>/seed_<k>", path) of every run file under archive_dir, sorted."""
    out = []
    for sweep in family_dirs(archive_dir):
        sdir = os.path.join(archive_dir, sweep)
        for variant in sorted(os.listdir(sdir)):
            vdir = os.path.join(sdir, variant)
            if not os.path.isdir(vdir):
                continue
            for name in sorted(os.listdir(vdir)):
                if name.startswith("seed_") and name.endswith(SUFFIX):
                    out.append((sweep, f"{variant}/{name[: -len(SUFFIX)]}", os.path.join(vdir, name)))
    return out


def restore(archive_dir: str, root: str) -> dict[str, Any]:
    """Writes the archive directory's runs under `root` (module docstring: finished runs kept, conflicts
    refused before anything is written).

    Returns:
      {"restored": ["<sweep>/<variant>/seed_<k>", ...], "kept": [...]} (runs written / already there).
    Raises:
      ArchiveError: no archive there, a corrupt run file, or a finished run under root that differs.
    """
    if not os.path.isdir(archive_dir):
        raise ArchiveError(f"--restore: archive directory not found: {archive_dir}")
    runs = _archived_runs(archive_dir)
    if not runs:
        raise ArchiveError(f"{archive_dir}: no archived run (<sweep>/<variant>/seed_<k>{SUFFIX})")
    root_abs = os.path.abspath(root)
    plan, kept, conflicts = [], [], []
    for sweep, run, path in runs:
        files = _untar(path)
        if RESULTS not in files:
            raise ArchiveError(f"{path}: no {RESULTS} (not a finished run's archive)")
        try:
            results = json.loads(files[RESULTS])
        except ValueError as e:
            raise ArchiveError(f"{path}: {RESULTS} is corrupt ({e})") from e
        twin = results.get("reused_from")
        if isinstance(twin, str) and twin.startswith(_REL_PREFIX):
            results["reused_from"] = os.path.join(root_abs, twin[len(_REL_PREFIX) :])
        files[RESULTS] = json.dumps(results, indent=2, sort_keys=True).encode()
        dest = os.path.join(root, sweep, run)
        label = f"{sweep}/{run}"
        if os.path.isfile(os.path.join(dest, RESULTS)):
            with open(os.path.join(dest, RESULTS)) as f:
                (kept if json.load(f) == results else conflicts).append(label)
        else:
            plan.append((label, dest, files))
    if conflicts:
        raise ArchiveError(
            f"{archive_dir}: finished runs under {root} differ from the archive's: {', '.join(conflicts)} "
            "(remove them or restore into another root)"
        )
    for sweep in family_dirs(archive_dir):
        meta = os.path.join(archive_dir, sweep, "sweep.json")
        dest = os.path.join(root, sweep, "sweep.json")
        if os.path.isfile(meta) and not os.path.isfile(dest):
            _write_if_changed(dest, _read(meta))
    prep_dir = os.path.join(archive_dir, "_prep")
    for name in sorted(os.listdir(prep_dir)) if os.path.isdir(prep_dir) else []:
        if name.endswith(SUFFIX):
            for member, data in _untar(os.path.join(prep_dir, name)).items():
                dest = os.path.join(root, "_prep", name[: -len(SUFFIX)], member)
                if not os.path.isfile(dest):  # the preparation's own evaluation stays (same held-out set)
                    _write_if_changed(dest, data)
    for _, dest, files in plan:
        for member in sorted(files):
            if member != RESULTS:
                _write_if_changed(os.path.join(dest, member), files[member])
        _write_if_changed(os.path.join(dest, RESULTS), files[RESULTS])  # last: the DONE marker
    return {"restored": [label for label, _, _ in plan], "kept": kept}
