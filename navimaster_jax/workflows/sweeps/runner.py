"""The resumable sweep runner: one GRPO run per variant × seed, then the evaluator on its export.

Layout under ROOT::

    ROOT/<sweep>/sweep.json                     the expansion (config, variants and overrides, seeds)
    ROOT/<sweep>/<variant>/seed_<k>/            the trainer's workdir (config.json, metrics.jsonl,
                                                tensorboard/, checkpoints/, export/)
    ROOT/<sweep>/<variant>/seed_<k>/eval/       the evaluator's results.json, results.md, predictions/
    ROOT/<sweep>/<variant>/seed_<k>/results.json  written LAST: the run is finished (the DONE marker)
    ROOT/_prep/<fingerprint>/                   the workflow's shared preparation (stand-in: model, data,
                                                SFT warm start), one per data setting

A run whose results.json exists is skipped; an interrupted one is simply run again, and the trainer
resumes from its checkpoints in the workdir. Seed k sets `config.seed = base seed + k`.
Every variant's config is built and validated by its workflow (workflows/kinds.py: plain GRPO or the
stand-in pipeline, chosen once per config) before the first run starts, so an unknown field or a bad value
fails at once, naming the sweep and the variant. With `jobs > 1` runs go to that many subprocesses
(sweeps/parallel.py), each logging to its workdir's sweep.log; with `jobs = 1` they run in this process.
"""

from __future__ import annotations

import dataclasses
import os
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import ml_collections

from navimaster_jax.runtime import enable_compile_cache
from navimaster_jax.workflows.kinds import prep_dir_for, workflow_for
from navimaster_jax.workflows.sweeps import spec as spec_mod
from navimaster_jax.workflows.sweeps.building import (
    base_config,
    build_config,
    build_eval_config,
    prep_fingerprint,
    run_fingerprint,
)
from navimaster_jax.workflows.sweeps.parallel import run_parallel
from navimaster_jax.workflows.sweeps.runs import RESULTS, RunSpec, label, read_json, read_results, write_json
from navimaster_jax.workflows.sweeps.spec import SweepError

__all__ = [
    "HELDOUT_PROTOCOL",
    "RESULTS",
    "RunSpec",
    "SweepRunError",
    "build_config",
    "build_eval_config",
    "label",
    "plan",
    "read_results",
    "refresh_heldout",
    "run_one",
    "run_sweep",
    "write_json",
]

# Last-row training metrics copied into results.json["train"].
TRAIN_KEYS = (
    "step",
    "reward/total",
    "reward/total/gui",
    "reward/total/embodied",
    "reward/format",
    "reward/type",
    "reward/grounding",
    "parse/ok",
    "kl/ref",
    "loss/loss",
)


# How the stand-in held-out evaluation scores every run: with the BASE config's reward (θd, θh, λ, variant of
# the sweep's starting point), not the variant's own, so a θd = 35 px run and a θd = 140 px run are judged
# by the same grounding threshold. Finished runs evaluated under another protocol are re-evaluated.
HELDOUT_PROTOCOL = "base-reward-v1"


class SweepRunError(RuntimeError):
    """One or more runs of a sweep failed (each is named with its log)."""


def plan(
    config: str,
    sweep: str,
    root: str,
    *,
    seeds: int = 1,
    set_overrides: Mapping[str, Any] | None = None,
    eval_config: str = "",
    eval_set: Mapping[str, Any] | None = None,
    variants: Sequence[str] | None = None,
) -> list[RunSpec]:
    """Expands a sweep into run specs and validates every config (and the eval config) before any run.

    Args:
      config: "configs/x.py[:arg]".
      sweep: the sweep name (`sweep_<name>` in the config file).
      root: the sweep root directory.
      seeds: seeds per variant (seed_0 .. seed_{seeds-1}).
      set_overrides: dotted-field overrides for every variant.
      eval_config: see RunSpec.eval_config.
      eval_set: dotted-field overrides of the eval config.
      variants: only these of the family's variants (None: all), in the family's order.

    Returns:
      The runs, variant-major.

    Raises:
      SweepError: naming the sweep / variant / field at fault.
    """
    if seeds < 1:
        raise SweepError(f"--seeds must be ≥ 1, got {seeds}")
    path, arg = spec_mod.split_config_arg(config)
    family = spec_mod.expand(spec_mod.load_module(path), sweep, arg)
    if variants is not None:
        names, wanted = [v.name for v in family], set(variants)
        unknown = [n for n in variants if n not in names]
        if unknown or not variants:
            raise SweepError(f"--variants: {unknown or 'none given'} not in sweep {sweep!r}; it has {names}")
        family = [v for v in family if v.name in wanted]
    variants = family
    # Absolute paths: subprocess runs and later resumes need not start in the same directory.
    config = _absolute(config)
    if eval_config and eval_config != "none":
        eval_config = _absolute(eval_config)
    runs = [
        RunSpec(
            config=config,
            sweep=sweep,
            variant=v.name,
            seed=k,
            overrides=dict(v.overrides),
            set_overrides=dict(set_overrides or {}),
            eval_config=eval_config,
            eval_set=dict(eval_set or {}),
            workdir=os.path.join(os.path.abspath(root), sweep, v.name, f"seed_{k}"),
        )
        for v in variants
        for k in range(seeds)
    ]
    for run in runs:
        build_config(run)
    if runs:
        build_eval_config(runs[0])
    for run in runs:  # a finished run of a changed definition must not pass for the new one
        done = read_results(run.workdir)
        if done is not None and spec_mod.jsonable(done.get("overrides")) != spec_mod.jsonable(
            dict(run.overrides)
        ):
            raise SweepError(
                f"{run.where}: {run.workdir} holds a finished run with overrides "
                f"{done.get('overrides')}, not {dict(run.overrides)}; remove it or rename the variant"
            )
    return runs


def _absolute(config: str) -> str:
    path, arg = spec_mod.split_config_arg(config)
    return os.path.abspath(path) + (f":{arg}" if arg else "")


def _root(run: RunSpec) -> str:
    return os.path.dirname(os.path.dirname(os.path.dirname(run.workdir)))


def prepare_shared(run: RunSpec, log: Callable[[str], None] = print) -> RunSpec:
    """The workflow's shared preparation in ROOT/_prep/<fingerprint> (resumable; the stand-in: model, data, SFT).

    Returns:
      The run with `prep` filled in (unchanged when the workflow prepares nothing).
    """
    config = build_config(run)
    fingerprint = prep_fingerprint(config)
    if fingerprint is None:
        return run
    wf = workflow_for(config)
    # ROOT/_prep/<fingerprint>: shared by every sweep under the root (the families share the base data).
    prep = wf.prepare(wf.validate(config), prep_dir_for(_root(run), fingerprint), log)
    return dataclasses.replace(run, prep=prep)


def find_twin(run: RunSpec, fingerprint: str) -> str | None:
    """A finished run elsewhere under the sweep root with the same fingerprint (its workdir), or None.

    The sweeps share a baseline: θd = 200 px, θh = 1 m, λ = (0.1, 1, 1), dense, 5:5, mixed is the same run in
    nine families; it trains once and the others reuse its results.
    """
    root = _root(run)
    if not os.path.isdir(root):
        return None
    for sweep in sorted(os.listdir(root)):
        sdir = os.path.join(root, sweep)
        if sweep.startswith(("_", ".")) or not os.path.isdir(sdir):
            continue
        for variant in sorted(os.listdir(sdir)):
            workdir = os.path.join(sdir, variant, f"seed_{run.seed}")
            if os.path.abspath(workdir) == os.path.abspath(run.workdir):
                continue
            done = read_results(workdir) if os.path.isdir(workdir) else None
            if done is not None and done.get("fingerprint") == fingerprint and not done.get("reused_from"):
                return workdir
    return None


def _reuse(run: RunSpec, twin: str, fingerprint: str, log: Callable[[str], None]) -> dict[str, Any]:
    """Copies the twin's metrics.jsonl and config.json and writes this run's results.json pointing at it."""
    import shutil

    os.makedirs(run.workdir, exist_ok=True)
    for name in ("metrics.jsonl", "config.json"):
        if os.path.isfile(os.path.join(twin, name)):
            shutil.copyfile(os.path.join(twin, name), os.path.join(run.workdir, name))
    results = dict(read_results(twin) or {})
    results.update(
        sweep=run.sweep,
        variant=run.variant,
        seed=run.seed,
        overrides=spec_mod.jsonable(dict(run.overrides)),
        fingerprint=fingerprint,
        reused_from=twin,
    )
    write_json(os.path.join(run.workdir, RESULTS), results)
    log(f"[sweep] {run.variant}/seed_{run.seed}: same config as {twin}: reused its results")
    return results


def _train_summary(workdir: str) -> dict[str, float]:
    from navimaster_jax.train.logger import read_metrics

    rows = read_metrics(workdir)
    if not rows:
        return {}
    last = rows[-1]
    out = {k: last[k] for k in TRAIN_KEYS if isinstance(last.get(k), int | float)}
    rewards = [r["reward/total"] for r in rows if isinstance(r.get("reward/total"), int | float)]
    if rewards:
        out["reward/total_mean"] = sum(rewards) / len(rewards)
    out["logged_steps"] = len(rows)
    return out


def heldout_eval(
    run: RunSpec, config: ml_collections.ConfigDict, export: str, log: Callable[[str], None]
) -> dict[str, Any]:
    """The workflow's held-out evaluation of a run's export under the base config's reward (HELDOUT_PROTOCOL).

    Returns:
      {"heldout": metrics, "heldout_protocol": ..., "heldout_reward": the reward block used}.
    """
    wf, base = workflow_for(config), base_config(run)
    base_cfg = wf.validate(base)
    metrics = wf.heldout(
        wf.validate(config),
        base_cfg,
        run.prep,
        export,
        os.path.join(run.workdir, "eval", "heldout.json"),
        log,
    )
    return {
        "heldout": metrics,
        "heldout_before": heldout_start(run, log),
        "heldout_protocol": HELDOUT_PROTOCOL,
        "heldout_reward": spec_mod.jsonable(base.reward.to_dict()),
    }


def heldout_start(run: RunSpec, log: Callable[[str], None] = print) -> dict[str, Any] | None:
    """The held-out metrics of the model GRPO starts from (the shared preparation's warm start: the base or
    the SFT model), under the base config's reward and the run's held-out protocol; evaluated once per
    preparation (cached in ROOT/_prep/<fp>/eval/, keyed by what it depends on) and shared by every variant
    and seed, so each run's after − before is paired sample by sample. None without a preparation."""
    config = build_config(run)
    wf = workflow_for(config)
    if not wf.has_heldout:
        return None
    if run.prep is None:
        run = prepare_shared(run, log)
    if not run.prep:
        return None
    cfg, base_cfg = wf.validate(config), wf.validate(base_config(run))
    cache = os.path.join(run.prep["dir"], "eval", "heldout_before.json")
    return wf.heldout(cfg, base_cfg, run.prep, run.prep["warm"], cache, log)


def refresh_heldout(run: RunSpec, log: Callable[[str], None] = print) -> bool:
    """Re-evaluates a finished stand-in run whose held-out numbers predate HELDOUT_PROTOCOL; True if it did.

    A run that reused a twin's results takes the twin's refreshed numbers (the twin is refreshed first).
    """
    done = read_results(run.workdir)
    if done is None or done.get("heldout_protocol") == HELDOUT_PROTOCOL or "heldout" not in done:
        return False
    config = build_config(run)
    if not workflow_for(config).has_heldout:
        return False
    twin = done.get("reused_from")
    twin_done = read_results(twin) if twin else None
    if twin_done is not None and twin_done.get("heldout_protocol") == HELDOUT_PROTOCOL:
        update = {k: twin_done[k] for k in ("heldout", "heldout_protocol", "heldout_reward")}
    else:
        run = prepare_shared(run, log) if not run.prep else run
        log(
            f"[sweep] {label(run)}: re-evaluating held-out samples under the base reward ({HELDOUT_PROTOCOL})"
        )
        update = heldout_eval(run, config, done.get("export") or os.path.join(run.workdir, "export"), log)
    done.update(update)
    write_json(os.path.join(run.workdir, RESULTS), done)
    return True


def run_one(run: RunSpec, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Trains (or resumes) one variant × seed, evaluates its export, writes results.json last.

    Args:
      run: the run (with `prep` for the stand-in pipeline: see prepare_shared).
      log: progress lines.

    Returns:
      The results.json content (read back when the run had already finished).
    """
    done = read_results(run.workdir)
    if done is not None:
        log(f"[sweep] {run.variant}/seed_{run.seed}: finished earlier, skipped")
        return done
    from navimaster_jax.train.loop import train_and_evaluate

    config = build_config(run)
    fingerprint = run_fingerprint(run, config)
    twin = find_twin(run, fingerprint)
    if twin is not None:
        return _reuse(run, twin, fingerprint, log)
    t0 = time.time()
    wf = workflow_for(config)
    if run.prep is None and prep_fingerprint(config) is not None:
        run = prepare_shared(run, log)
    train_config = wf.train_config(wf.validate(config), run.prep)
    log(f"[sweep] {run.variant}/seed_{run.seed}: training in {run.workdir}")
    last = train_and_evaluate(train_config, run.workdir)
    t_train = time.time() - t0
    export = last.get("export_dir") or os.path.join(run.workdir, "export")
    results: dict[str, Any] = {
        "sweep": run.sweep,
        "variant": run.variant,
        "seed": run.seed,
        "config_seed": int(config.seed),
        "config": run.config,
        "overrides": spec_mod.jsonable(dict(run.overrides)),
        "train": _train_summary(run.workdir),
        "export": export,
        "fingerprint": fingerprint,
    }
    t1 = time.time()
    eval_config = build_eval_config(run)
    if eval_config is not None:
        results["eval"] = _evaluate(eval_config, export, os.path.join(run.workdir, "eval"), log)
    if wf.has_heldout:
        results.update(heldout_eval(run, config, export, log))
    results["seconds"] = {"train": round(t_train, 2), "eval": round(time.time() - t1, 2)}
    write_json(os.path.join(run.workdir, RESULTS), results)
    log(f"[sweep] {run.variant}/seed_{run.seed}: done ({t_train:.0f}s train, {time.time() - t1:.0f}s eval)")
    return results


def _evaluate(
    eval_config: ml_collections.ConfigDict, export: str, out_dir: str, log: Callable[[str], None]
) -> dict[str, Any]:
    from navimaster_jax.eval.agents import make_agent
    from navimaster_jax.eval.runner import evaluate

    p = eval_config.policy
    agent = make_agent(
        export,
        seed=int(eval_config.seed),
        dtype=str(p.dtype),
        policy_kwargs={
            "batch_size": int(p.batch_size),
            "max_new_tokens": int(p.max_new_tokens),
            "greedy": bool(p.greedy),
            "temperature": float(p.temperature),
            "top_p": float(p.top_p),
        },
    )
    return evaluate(eval_config, agent, out_dir, progress=False, log=log)


def run_sweep(
    runs: Sequence[RunSpec],
    *,
    jobs: int = 1,
    compile_cache: str | None = None,
    log: Callable[[str], None] = print,
    on_done: Callable[[RunSpec], None] | None = None,
) -> dict[str, list[str]]:
    """Runs the planned runs, skipping finished ones; N at a time in subprocesses when jobs > 1.

    Args:
      runs: from `plan`.
      jobs: parallel runs (1 = in this process).
      compile_cache: persistent XLA compilation cache directory (None = off).
      log: progress lines.
      on_done: called with each run that finished here (e.g. experiments/sweep.py --archive).

    Returns:
      {"skipped": [...], "ran": [...]} as "variant/seed_k".

    Raises:
      SweepRunError: after every run was tried, naming the runs that failed and their logs.
    """
    if jobs < 1:
        raise SweepError(f"--jobs must be ≥ 1, got {jobs}")
    if runs:
        os.makedirs(os.path.dirname(os.path.dirname(runs[0].workdir)), exist_ok=True)
        sweep_dir = os.path.dirname(os.path.dirname(runs[0].workdir))
        # A run of some variants (--variants) or seeds keeps the ones an earlier run listed.
        earlier = read_json(os.path.join(sweep_dir, "sweep.json")) or {}
        variants = {v["name"]: v["overrides"] for v in earlier.get("variants", []) if "name" in v}
        variants.update({r.variant: spec_mod.jsonable(dict(r.overrides)) for r in runs})
        write_json(
            os.path.join(sweep_dir, "sweep.json"),
            {
                "sweep": runs[0].sweep,
                "config": runs[0].config,
                "seeds": sorted({r.seed for r in runs} | set(earlier.get("seeds", []))),
                "set": spec_mod.jsonable(dict(runs[0].set_overrides)),
                "variants": [{"name": n, "overrides": o} for n, o in variants.items()],
            },
        )
    skipped = [label(r) for r in runs if read_results(r.workdir) is not None]
    pending = [r for r in runs if read_results(r.workdir) is None]
    for name in skipped:
        log(f"[sweep] {name}: finished earlier, skipped")
    for r in runs:
        if read_results(r.workdir) is not None:
            refresh_heldout(r, log)
    if compile_cache:
        enable_compile_cache(compile_cache)
    # Shared preparation first and serially: parallel runs must not write the same directories.
    prepared: list[RunSpec] = []
    done: dict[str, Any] = {}  # prep fingerprint → prep: each preparation checked (and its data loaded) once
    for r in pending:
        fp = prep_fingerprint(build_config(r))
        if fp is not None and fp in done:
            prepared.append(dataclasses.replace(r, prep=done[fp]))
            continue
        r = prepare_shared(r, log)
        done[fp] = r.prep
        prepared.append(r)
    # The starting model's held-out answers too (one evaluation per preparation), before parallel runs would
    # each compute them.
    if jobs > 1:
        for r in {(r.prep or {}).get("dir"): r for r in prepared}.values():
            heldout_start(r, log)
    failed: list[str] = []
    if jobs == 1:
        for r in prepared:
            try:
                run_one(r, log)
            except Exception:  # one broken variant must not cost the others: report at the end
                log(f"[sweep] {label(r)}: FAILED\n{traceback.format_exc()}")
                failed.append(f"{label(r)} (see the traceback above)")
                continue
            if on_done is not None:
                on_done(r)
    else:
        failed = run_parallel(prepared, jobs, compile_cache=compile_cache, log=log, on_done=on_done)
    if failed:
        raise SweepRunError("runs failed: " + "; ".join(failed))
    return {"skipped": skipped, "ran": [label(r) for r in prepared]}
