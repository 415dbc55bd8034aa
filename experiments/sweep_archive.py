r"""Archive a sweep root's finished runs as committed .tar.gz files, or restore them under a root.

  python experiments/sweep_archive.py --root=runs/sweeps_base --out=experiments/results/runs \
      [--sweeps=reward_zoo,objective]              # OUT/<sweep>.tar.gz per family
  python experiments/sweep_archive.py --root=runs/sweeps_base --restore=experiments/results/runs/reward_zoo.tar.gz

An archive holds what the report and the runner's resume read (results.json, metrics.jsonl, config.json,
the held-out answers) and no checkpoints, so a sweep longer than one machine's lifetime can go on
elsewhere: restore, rerun experiments/sweep.py (finished runs are skipped), archive again
(navimaster_jax/workflows/sweeps/archive.py).
"""

import sys

from absl import app, flags

from navimaster_jax.workflows.sweeps.archive import ArchiveError, archive_all, restore

_ROOT = flags.DEFINE_string(
    "root", None, "Sweep root directory (as given to experiments/sweep.py).", required=True
)
_OUT = flags.DEFINE_string("out", None, "Directory for <sweep>.tar.gz (archive mode).")
_SWEEPS = flags.DEFINE_list(
    "sweeps", None, "Families to archive (default: every family with a finished run)."
)
_RESTORE = flags.DEFINE_multi_string("restore", [], "Archive(s) to restore under --root (repeatable).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if bool(_RESTORE.value) == bool(_OUT.value):
        raise app.UsageError("give either --out (archive) or --restore (restore)")
    try:
        if _RESTORE.value:
            for path in _RESTORE.value:
                r = restore(path, _ROOT.value)
                print(
                    f"{path}: {r['sweep']}: restored {len(r['restored'])} runs, {len(r['kept'])} already there"
                )
        else:
            for m in archive_all(_ROOT.value, _OUT.value, _SWEEPS.value):
                print(
                    f"{m['sweep']}: {len(m['runs'])} runs, {m['files']} files -> {_OUT.value}/{m['sweep']}.tar.gz"
                )
    except ArchiveError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    app.run(main)
