"""Parallel sweep runs: N subprocesses at a time, each `python -m navimaster_jax.workflows.sweeps.worker SPEC.json`.

The parent writes each run's RunSpec to <workdir>/sweep_run.json and the child's stdout and stderr go to
<workdir>/sweep.log. A run counts as done only when its process exits 0 AND its results.json exists.
Subprocesses share the parent's persistent XLA compilation cache (environment variables), so runs with
the same shapes compile once.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import IO

from navimaster_jax.workflows.sweeps.runs import RunSpec, label, read_results, write_json


def spawn(run: RunSpec, env: Mapping[str, str]) -> tuple[subprocess.Popen, IO[str]]:
    """Starts one run in a subprocess; returns the process and its open log file."""
    os.makedirs(run.workdir, exist_ok=True)
    spec_path = os.path.join(run.workdir, "sweep_run.json")
    write_json(spec_path, dataclasses.asdict(run))
    logf = open(os.path.join(run.workdir, "sweep.log"), "a")
    proc = subprocess.Popen(
        [sys.executable, "-m", "navimaster_jax.workflows.sweeps.worker", spec_path],
        stdout=logf,
        stderr=subprocess.STDOUT,
        env=dict(env),
    )
    return proc, logf


def run_parallel(
    runs: Sequence[RunSpec],
    jobs: int,
    *,
    compile_cache: str | None = None,
    log: Callable[[str], None] = print,
    poll_s: float = 0.5,
    on_done: Callable[[RunSpec], None] | None = None,
) -> list[str]:
    """Runs every run, at most `jobs` at once; returns the failed ones as "variant/seed_k (exit, log)".

    Args:
      runs: prepared runs (runner.prepare_shared already done: subprocesses never write shared dirs).
      jobs: parallel processes.
      compile_cache: persistent XLA compilation cache directory passed to the children (None = off).
      log: progress lines.
      poll_s: seconds between process polls.
      on_done: called with each run that finished (exit 0 and its results.json written).
    """
    env = dict(os.environ)
    if compile_cache:
        env.update(
            JAX_COMPILATION_CACHE_DIR=compile_cache,
            JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
            JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        )
    queue, active, failed = list(runs), [], []
    while queue or active:
        while queue and len(active) < jobs:
            r = queue.pop(0)
            log(f"[sweep] {label(r)}: started (log {os.path.join(r.workdir, 'sweep.log')})")
            active.append((r, *spawn(r, env)))
        time.sleep(poll_s)
        for item in list(active):
            r, proc, logf = item
            if proc.poll() is None:
                continue
            logf.close()
            active.remove(item)
            if proc.returncode != 0 or read_results(r.workdir) is None:
                failed.append(
                    f"{label(r)} (exit {proc.returncode}, log {os.path.join(r.workdir, 'sweep.log')})"
                )
                log(f"[sweep] {label(r)}: FAILED (exit {proc.returncode})")
            else:
                log(f"[sweep] {label(r)}: done")
                if on_done is not None:
                    on_done(r)
    return failed
