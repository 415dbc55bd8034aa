r"""Archive a sweep root's finished runs as committed .tar.gz files, or restore them under a root.

  python experiments/sweep_archive.py --root=runs/sweeps_base --out=experiments/results/runs/sweeps_base \
      [--sweeps=reward_zoo,objective]      # OUT/<sweep>/<variant>/seed_<k>.tar.gz per finished run
  python experiments/sweep_archive.py --root=runs/sweeps_base --restore=experiments/results/runs/sweeps_base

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
_OUT = flags.DEFINE_string("out", None, "Archive directory to write (archive mode).")
_SWEEPS = flags.DEFINE_list(
    "sweeps", None, "Families to archive (default: every family with a finished run)."
)
_RESTORE = flags.DEFINE_string("restore", None, "Archive directory to restore under --root.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if bool(_RESTORE.value) == bool(_OUT.value):
        raise app.UsageError("give either --out (archive) or --restore (restore)")
    try:
        if _RESTORE.value:
            r = restore(_RESTORE.value, _ROOT.value)
            print(f"{_RESTORE.value}: restored {len(r['restored'])} runs, {len(r['kept'])} already there")
        else:
            for m in archive_all(_ROOT.value, _OUT.value, _SWEEPS.value):
                print(
                    f"{m['sweep']}: {len(m['runs'])} runs, {len(m['written'])} files written -> {_OUT.value}"
                )
    except ArchiveError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    app.run(main)
