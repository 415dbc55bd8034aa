r"""One GRPO step, our JAX trainer vs the same step written with transformers + PyTorch, on the stand-in.

  python experiments/bench_grpo_step.py --json=runs/bench/bench_grpo_step.json
  python experiments/bench_grpo_step.py --setting=science --json=runs/bench/bench_grpo_step_science.json

``--setting=science`` runs issue #14's science baseline setting instead (experiments/bench_common.py): the
GRPO regime of ``configs/standin.py:base`` on assets/base_standin, 4 prompts (2 GUI 216×480 + 2 embodied
448×252, compact prompts) × G = 5, 32 new tokens forced on every side (ours: the loop's sampler with
``force_length``), β = 0 (no π_ref: the log-prob phase is empty on every side), lr 1e-4, weight decay 0;
ours is the loop built from that preset's own trainer config, torch a left-padded batch of the 4 prompts
(``num_return_sequences`` = G; it also passes ``mm_token_type_ids``, so transformers builds the 3-D
M-RoPE positions the bench setting's torch side never had), TRL 20 completions per step. The output
carries ``setting`` and the step's hyper-parameters as ``hp_*``.

Bench setting (the default): the ``standin`` preset (written to a temp dir), ONE prompt (the affordance
template, ≈250 text tokens) with a 224×224 image (64 image tokens), G = 5 rollouts of 64 new tokens at
temperature 1, the paper's objective (clip ε = 0.2, k3 KL to the frozen reference with β = 0.01, token
mean), AdamW, grad clip 1.0, float32. A step is: rollout → reward → log-probs (π_ref by teacher forcing;
π_old is the sampler's own) → update (forward + backward + AdamW).

* ours: the GRPO loop's own step (``train.loop``'s run object: RolloutEngine + Updater, the phase
  timers it logs as time/rollout_s, time/reward_s, time/logprobs_s, time/update_s), one-sample dataset.
* torch: written here: ``generate(do_sample=True, top_k=0, num_return_sequences=5, min_new_tokens=64,
  max_new_tokens=64, output_logits=True)`` (π_old from its logits), the reward in Python over
  ``parse_response`` (the paper's dense formula), a no-grad reference forward, then the loss, backward,
  ``clip_grad_norm_`` and ``torch.optim.AdamW``; ``torch.set_num_threads(2)``.

Each side runs in its OWN subprocess (``--side=ours|torch``) so ``ru_maxrss`` is its own peak RSS; each side
runs ``--runs`` times (default 3, alternating) and every figure is the median over its processes (peak RSS
moves by a few per cent between identical processes).
Seconds per step = median over ``--reps`` steps after ``--warmup`` steps (ours: compilation happens in
the warm-up steps; its extra time is reported as ours_compile_s). The main invocation writes one flat JSON
object: ours_s_per_step, torch_s_per_step, speedup, ours_peak_rss_mb, torch_peak_rss_mb, and the phase
split ``{ours,torch}_{rollout,reward,logprobs,update}_s``.

FLOPs (models/flops.py, matmuls at the shapes each side ran; update = 3 × forward): ours counts the
shared-prefix rollout and the packed scorer, torch ``generate`` over a growing cache and G unpacked
[prompt ; response] forwards. Keys ``{side}_{phase}_gflop`` and ``{side}_{phase}_gflops`` (achieved GFLOP/s,
median over the steps); bench_peak.py, in its own process at ours' update shapes, gives
``matmul_peak_gflops`` (2048³ fp32 XLA), ``matmul_gflops_<shape>``, ``update_gflops`` (ours) and
``update_peak_fraction``.

TRL (optional, ``pip install -e '.[bench]'``; ``--side=trl``, experiments/bench_trl.py): ``GRPOTrainer`` on
the same weights, prompts, images, G, token budget (min = max), β, ε, learning rate, weight decay and clip,
fp32, ``--threads``, no vLLM, no gradient checkpointing, the step's prompts × G per optimizer step; adds
``trl_s_per_step``, ``speedup_vs_trl``, ``trl_peak_rss_mb``. Without TRL the bench says so and reports the
rest.
"""

from __future__ import annotations

import importlib.util
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

from absl import app, flags
from bench_common import (  # experiments/bench_common.py and bench_peak.py, beside this file
    BENCH_REWARD,
    BENCH_SIZE,
    BENCH_STEP,
    SETTINGS,
    bench_trajectory,
    median_of,
    prompts_of,
    py_reward,
    read_science,
    science_model_dir,
    science_samples,
    science_train_config,
    write_science_data,
)
from bench_peak import hf_generate_flops, measure, phase_rates, subprocess_env

_JSON = flags.DEFINE_string("json", None, "Write the flat result object here.")
_SETTING = flags.DEFINE_enum("setting", "bench", list(SETTINGS), "bench | science (module docstring).")
_DATA = flags.DEFINE_string("data_dir", None, "Science: write_science_data's directory (default: new).")
_SIDE = flags.DEFINE_enum(
    "side", "both", ["both", "ours", "torch", "trl"], "Which side to run (subprocess use)."
)
_TRL = flags.DEFINE_bool("trl", True, "Also run the TRL GRPOTrainer side when trl is importable.")
_PEAK = flags.DEFINE_bool("peak", True, "Measure matmul_peak_gflops (experiments/bench_peak.py).")
_MODEL = flags.DEFINE_string("model_dir", None, "Model (default: bench a new standin, science the base).")
_RESULT = flags.DEFINE_string("result", None, "Subprocess: write this side's JSON result here.")
_REPS = flags.DEFINE_integer("reps", 3, "Timed steps per side.")
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed steps first (ours compiles here).")
_NEW = flags.DEFINE_integer("new_tokens", 64, "New tokens per rollout (bench setting only).")
_GROUP = flags.DEFINE_integer("group", 5, "Rollouts per prompt, G (bench setting only).")
_THREADS = flags.DEFINE_integer("threads", 2, "torch threads (the spec: 2).")
_RUNS = flags.DEFINE_integer(
    "runs", 3, "Subprocesses per side, alternating; each figure is the median over them."
)

PHASES = ("rollout", "logprobs", "update")
PEAK_KEYS = ("matmul_peak_gflops", "update_gflops", "update_peak_fraction")
# Passed on to each side's subprocess.
SIDE_FLAGS = ("setting", "data_dir", "reps", "warmup", "new_tokens", "group", "threads")


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _hparams() -> dict:
    """The step's hyper-parameters: the bench constants, or the science config's (its setting.json)."""
    if _SETTING.value == "science":
        return read_science(_DATA.value)[1]
    return {"prompts": 1, "group": _GROUP.value, "new_tokens": _NEW.value, **BENCH_STEP, **BENCH_REWARD}


def _samples(model_dir: str) -> list:
    """The step's prompts: the bench's one affordance sample, or the science setting's four."""
    if _SETTING.value == "science":
        return science_samples(model_dir, _DATA.value)
    from navimaster_jax.data.samples import samples_from_trajectory

    return samples_from_trajectory(bench_trajectory())


def _ours_config(model_dir: str, work: str, hp: dict):
    """The trainer config of ours: the bench's one-sample run, or configs/standin.py:base's own."""
    if _SETTING.value == "science":
        c = science_train_config(model_dir, read_science(_DATA.value)[0])
    else:
        from navimaster_jax.data.dataset import DatasetWriter
        from navimaster_jax.train.config import default_config

        with DatasetWriter(os.path.join(work, "data")) as w:
            w.append(bench_trajectory())
        c = default_config()
        c.model_path, c.data.dataset_dirs, c.data.mix_ratio = model_dir, os.path.join(work, "data"), "0:1"
        c.dtype = c.param_dtype = "float32"
        c.rollout.group_size, c.rollout.prompts_per_rollout = hp["group"], 1
        c.rollout.max_new_tokens = hp["new_tokens"]
        c.train.prompts_per_update, c.train.micro_batch_size, c.train.remat = 1, hp["group"], False
        c.reward.theta_d, c.objective.beta = hp["theta_d"], hp["beta"]
        c.optim.learning_rate, c.optim.schedule = hp["lr"], "constant"
    c.total_steps, c.checkpoint.every_steps = 1000, None
    c.log.progress_bar, c.log.text_every_steps = False, None
    return c


def run_ours(model_dir: str, reps: int, warmup: int, hp: dict) -> dict:
    """Steps of the GRPO loop on the setting's data; phase times from the loop's own timers."""
    import functools

    from navimaster_jax.train import loop
    from navimaster_jax.train.config import validate

    work = tempfile.mkdtemp(prefix="bench_grpo_ours_")
    run = loop._Run(validate(_ours_config(model_dir, work, hp)), os.path.join(work, "run"))
    group = hp["group"]
    if _SETTING.value == "science":  # the trained base stops at EOS (≈26 tokens): force the budget
        policy = run.engine.policy
        policy.generate = functools.partial(policy.generate, force_length=True)
    kept = []  # the last RolloutBatch, for the FLOP count at the shapes the step ran
    engine_run = run.engine.run

    def keep_rollout(*args, **kwargs):
        kept.append(engine_run(*args, **kwargs))
        return kept[-1]

    run.engine.run = keep_rollout
    rows = []
    for _ in range(warmup + reps):
        t0 = time.perf_counter()
        m = run.rollout_step()
        rows.append(
            {
                "total": time.perf_counter() - t0,
                "rollout": m["time/rollout_s"],
                "reward": m["time/reward_s"],
                "logprobs": m["time/logprobs_s"],
                "update": m["time/update_s"],
                "tokens": m["response/length_mean"] * group,
                **_ours_flops(run, kept.pop()),
            }
        )
    timed = rows[warmup:]
    out = {
        f"{k}_s": statistics.median(r[k] for r in timed) for k in ("rollout", "reward", "logprobs", "update")
    }
    out["s_per_step"] = statistics.median(r["total"] for r in timed)
    out["compile_s"] = max(0.0, rows[0]["total"] - out["s_per_step"])
    out["new_tokens_mean"] = statistics.mean(r["tokens"] for r in timed) / group
    out |= phase_rates(timed, PHASES)
    # P·(L + G·T) rows of one packed update: the shape bench_peak measures.
    out |= {k: timed[-1][k] for k in ("update_rows", "prompt_len", "vision_rows")}
    return out


def _ours_flops(run, ro) -> dict:
    """Matmul FLOPs of one loop step's rollout, log-prob and update phases at the shapes they ran."""
    import numpy as np

    from navimaster_jax.models import flops

    cfg, mc, gen = run.cfg, run.model_config, ro.generations
    b, g, t = gen.tokens.shape
    length, grid = gen.inputs.input_ids.shape[1], gen.inputs.grid_thw
    fused = run.engine.policy.sampler.fuse_weights
    rollout = flops.rollout_flops(mc, length, g, t, prompts=b, steps=gen.steps, grid_thw=grid, fused=fused)
    chunk = run.updater.chunk
    score = flops.packed_score_flops(mc, length, g, t, prompts=b, grid_thw=grid, chunk=chunk)
    n_scores = int(run.ref_params is not None) + int(cfg.recompute_old_logprobs)  # π_ref, π_old
    bounds, per = np.cumsum([0, *gen.inputs.images_per_prompt]), cfg.train.prompts_per_update
    update = sum(  # one packed forward + backward per optimizer step, over its prompts' images
        flops.forward_backward_flops(
            flops.packed_score_flops(mc, length, g, t, prompts=per, grid_thw=grid[i:j], chunk=chunk)
        )
        for i, j in zip(bounds[:-per:per], bounds[per::per])
    )
    return {
        "flops_rollout": rollout,
        "flops_logprobs": n_scores * score,
        "flops_update": update,
        "update_rows": per * (length + g * t),
        "prompt_len": length,
        "vision_rows": int(np.prod(grid, axis=1).sum()) // max(b, 1),  # patches per prompt
    }


def _resp_logp(model, batch, n_prompt: int):
    """(N, T) teacher-forced log-probs of the responses: one forward over [prompt ; response]."""
    seq, mask, pv, grid, resp, mm = batch
    kw = {} if mm is None else {"mm_token_type_ids": mm}
    logits = model(input_ids=seq, attention_mask=mask, pixel_values=pv, image_grid_thw=grid, **kw).logits
    return logits[:, n_prompt - 1 : -1].float().log_softmax(-1).gather(-1, resp[..., None])[..., 0]


def _padded(enc, built: list):
    """The prompts left-padded to the longest: ids and mask (P, L), pixel rows, grids, each prompt's rows."""
    import numpy as np
    import torch

    encoded = [enc.encode(messages) for messages, _ in built]
    n = max(len(p.input_ids) for p in encoded)
    ids = torch.full((len(encoded), n), enc.pad_token_id, dtype=torch.long)
    mask = torch.zeros_like(ids)
    for row, p in enumerate(encoded):
        ids[row, n - len(p.input_ids) :] = torch.tensor(p.input_ids, dtype=torch.long)
        mask[row, n - len(p.input_ids) :] = 1
    pv = [torch.tensor(p.pixel_values) for p in encoded]
    grid = torch.tensor(np.concatenate([np.reshape(p.grid_thw, (-1, 3)) for p in encoded]))
    return ids, mask, pv, grid


def run_torch(model_dir: str, reps: int, warmup: int, hp: dict, threads: int) -> dict:
    """The same step with transformers + torch (module docstring)."""
    import copy

    import numpy as np
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    from navimaster_jax.models import flops
    from navimaster_jax.models.loading import read_config
    from navimaster_jax.models.tokenizer import PromptEncoder

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    group, new, beta, clip = hp["group"], hp["new_tokens"], hp["beta"], hp["clip"]
    policy = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, dtype=torch.float32)
    ref = None
    if beta > 0:  # β = 0 (science): no reference model, as ours and TRL
        ref = copy.deepcopy(policy).eval()
        for p in ref.parameters():
            p.requires_grad_(False)
    opt = torch.optim.AdamW(policy.parameters(), lr=hp["lr"], weight_decay=hp["weight_decay"])
    enc = PromptEncoder.from_pretrained(model_dir)
    samples = _samples(model_dir)
    built = prompts_of(samples, enc.image_processor, enc.prompt_style)  # the prompts our trainer builds
    ids, pmask, pv_rows, grid = _padded(enc, built)
    pv, n_prompt, rows_n = torch.cat(pv_rows), ids.shape[1], len(samples) * group
    # Science: the 3-D (M-RoPE) positions need the image-token map; the bench setting runs as it always has.
    science = _SETTING.value == "science"
    mm = ((ids == enc.image_token_id) & (pmask == 1)).long() if science else None
    eos = list(enc.eos_token_ids)
    mc, grid_thw = read_config(model_dir), grid.numpy()
    # Every row of the G-expanded batch, prompt-major (generate's num_return_sequences order).
    pv_g = torch.cat([r for r in pv_rows for _ in range(group)])
    grid_g, mask_g = grid.repeat_interleave(group, 0), pmask.repeat_interleave(group, 0)
    # generate, then G unpacked [prompt ; response] forwards per prompt with logits at every position (π_ref),
    # the update = 3 × one.
    fwd = flops.forward_flops(mc, n_prompt + new, batch=rows_n, grid_thw=grid_g.numpy())
    fl = {"flops_rollout": hf_generate_flops(mc, n_prompt, new, rows_n, grid_thw)}
    fl |= {"flops_logprobs": fwd if ref is not None else 0, "flops_update": flops.forward_backward_flops(fwd)}
    rows = []
    for _ in range(warmup + reps):
        t0 = time.perf_counter()
        policy.eval()
        with torch.no_grad():
            out = policy.generate(
                input_ids=ids,
                attention_mask=pmask,
                pixel_values=pv,
                image_grid_thw=grid,
                **({} if mm is None else {"mm_token_type_ids": mm}),
                do_sample=True,
                temperature=1.0,
                top_k=0,
                top_p=1.0,
                num_return_sequences=group,
                min_new_tokens=new,
                max_new_tokens=new,
                output_logits=True,
                return_dict_in_generate=True,
                eos_token_id=eos,
                pad_token_id=enc.pad_token_id,
            )
        seq = out.sequences  # (P·G, L + T)
        resp = seq[:, n_prompt:]
        old = torch.stack(out.logits, 1).float().log_softmax(-1).gather(-1, resp[..., None])[..., 0]
        t1 = time.perf_counter()
        texts = [enc.decode(r.tolist()) for r in resp]
        rewards = torch.tensor(
            [
                py_reward(t, samples[k // group], built[k // group][1].scale_xy, hp["theta_d"], hp["lambdas"])
                for k, t in enumerate(texts)
            ]
        ).view(-1, group)
        adv = ((rewards - rewards.mean(1, keepdim=True)) / (rewards.std(1, keepdim=True) + 1e-6)).view(-1)
        t2 = time.perf_counter()
        mask = torch.cat([mask_g, torch.ones_like(resp)], 1)
        seq_mm = None if mm is None else ((seq == enc.image_token_id) & (mask == 1)).long()
        batch = (seq, mask, pv_g, grid_g, resp, seq_mm)
        with torch.no_grad():
            ref_lp = _resp_logp(ref, batch, n_prompt) if ref is not None else None
        t3 = time.perf_counter()
        policy.train()
        logp = _resp_logp(policy, batch, n_prompt)
        ratio = torch.exp(logp - old)
        pg = -torch.minimum(ratio * adv[:, None], ratio.clamp(1 - clip, 1 + clip) * adv[:, None])
        if ref_lp is not None:
            diff = torch.clamp(ref_lp - logp, -10, 10)
            pg = pg + beta * (torch.exp(diff) - diff - 1)  # k3
        loss = pg.mean()  # token mean: every response token is valid (forced length)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), hp["max_grad_norm"])
        opt.step()
        t4 = time.perf_counter()
        rows.append(
            {"total": t4 - t0, "rollout": t1 - t0, "reward": t2 - t1, "logprobs": t3 - t2, "update": t4 - t3}
            | fl
        )
    timed = rows[warmup:]
    res = {
        f"{k}_s": statistics.median(r[k] for r in timed) for k in ("rollout", "reward", "logprobs", "update")
    }
    res["s_per_step"] = statistics.median(r["total"] for r in timed)
    res |= phase_rates(timed, PHASES)
    res["prompt_tokens"] = int(pmask.sum(1).float().mean())
    res["finite_loss"] = bool(np.isfinite(float(loss.detach())))
    return res


def _side(side: str, model_dir: str) -> dict:
    """Runs one side in a subprocess and returns its JSON (with its peak RSS)."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    cmd = [sys.executable, os.path.abspath(__file__), f"--side={side}", f"--model_dir={model_dir}"]
    cmd += [f"--result={path}"]
    cmd += [f"--{n}={flags.FLAGS[n].value}" for n in SIDE_FLAGS if flags.FLAGS[n].value is not None]
    subprocess.run(cmd, check=True, env=subprocess_env())
    with open(path) as f:
        return json.load(f)


def _model_and_data() -> str:
    """The model directory (written or the science base) and, for the science setting, its prompts."""
    science = _SETTING.value == "science"
    if science and _DATA.value is None:
        flags.FLAGS.data_dir = write_science_data(tempfile.mkdtemp(prefix="bench_grpo_science_"))
    if _MODEL.value is not None:
        return _MODEL.value
    if science:
        return science_model_dir()
    from navimaster_jax.models.standin import write_standin

    return write_standin(tempfile.mkdtemp(prefix="bench_grpo_standin_"), "standin")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if _SIDE.value != "both":
        model_dir, hp = _MODEL.value, _hparams()
        if _SIDE.value == "ours":
            from navimaster_jax.runtime import setup_jax_process

            setup_jax_process()  # what experiments/grpo.py does (no PyTorch import, compiler heap trimmed)
            res = run_ours(model_dir, _REPS.value, _WARMUP.value, hp)
        elif _SIDE.value == "torch":
            res = run_torch(model_dir, _REPS.value, _WARMUP.value, hp, _THREADS.value)
        else:
            from bench_trl import run_trl

            samples = _samples(model_dir)
            res = run_trl(model_dir, samples, hp, _REPS.value, _WARMUP.value, _THREADS.value)
        res["peak_rss_mb"] = _peak_rss_mb()
        with open(_RESULT.value, "w") as f:
            json.dump(res, f)
        return
    model_dir = _model_and_data()
    hp = _hparams()
    # Peak RSS varies by a few % from process to process (allocator arenas): each side runs in `--runs`
    # fresh subprocesses, alternating, and every figure is the median over them.
    sides = ["ours", "torch"]
    trl_missing = importlib.util.find_spec("trl") is None
    if _TRL.value and trl_missing:
        print("TRL side skipped: trl is not importable (pip install -e '.[bench]'); plain-torch side only")
    elif _TRL.value:
        sides.append("trl")
    runs = {side: [] for side in sides}
    for _ in range(max(1, _RUNS.value)):
        for side in list(sides):
            try:
                runs[side].append(_side(side, model_dir))
            except subprocess.CalledProcessError as e:
                if side != "trl":
                    raise
                print(f"TRL side failed (exit {e.returncode}; its traceback is above); reporting the others")
                sides.remove("trl")
                del runs["trl"]
    ours, torch_ = median_of(runs["ours"]), median_of(runs["torch"])
    out = {f"ours_{k}": v for k, v in ours.items()} | {f"torch_{k}": v for k, v in torch_.items()}
    out["speedup"] = torch_["s_per_step"] / ours["s_per_step"]
    out["rss_ratio"] = ours["peak_rss_mb"] / torch_["peak_rss_mb"]
    group, new, prompts = hp["group"], hp["new_tokens"], hp["prompts"]
    out.update(setting=_SETTING.value, prompts=prompts, group=group, new_tokens=new, model_dir=model_dir)
    out.update(reps=_REPS.value, runs=len(runs["ours"]))
    out |= {f"hp_{k}": v for k, v in hp.items()}  # the step's hyper-parameters, as every side ran them
    if _SETTING.value == "science":
        out["images"] = [f"{s.image.shape[1]}x{s.image.shape[0]}" for s in _samples(model_dir)]
    else:
        out["image"] = BENCH_SIZE
    out["trl_available"] = not trl_missing
    if "trl" in runs:
        trl = median_of(runs["trl"])
        out |= {f"trl_{k}": v for k, v in trl.items()}
        out["speedup_vs_trl"] = trl["s_per_step"] / ours["s_per_step"]
    if _PEAK.value:  # bench_peak.py in its own process, at ours' update shapes (vision: all P images)
        peak = measure(model_dir, ours["update_rows"], prompts * group * new, prompts * ours["vision_rows"])
        out |= {f"matmul_gflops_{k}": v for k, v in peak["gflops"].items()}
        out["matmul_peak_gflops"], out["update_gflops"] = peak["matmul_peak_gflops"], ours["update_gflops"]
        out["update_peak_fraction"] = ours["update_gflops"] / peak["matmul_peak_gflops"]
    print(f"setting {_SETTING.value}: {prompts} prompt(s) × G = {group}, {new} new tokens, {model_dir}")
    for k in ("rollout", "reward", "logprobs", "update"):
        rate = (
            f"  ({ours[f'{k}_gflops']:.1f} vs {torch_[f'{k}_gflops']:.1f} GFLOP/s)" if k != "reward" else ""
        )
        print(f"{k:<9} ours {ours[f'{k}_s']:.3f}s  torch {torch_[f'{k}_s']:.3f}s{rate}")
    print(
        f"step      ours {ours['s_per_step']:.3f}s  torch {torch_['s_per_step']:.3f}s  speedup {out['speedup']:.2f}x"
    )
    print(
        f"peak RSS  ours {ours['peak_rss_mb']:.0f} MB  torch {torch_['peak_rss_mb']:.0f} MB  (median of "
        f"{len(runs['ours'])} processes each: ours {ours['peak_rss_mb_runs']}, torch {torch_['peak_rss_mb_runs']})"
    )
    for keys in (("trl_s_per_step", "trl_peak_rss_mb", "speedup_vs_trl"), PEAK_KEYS):
        if keys[0] in out:
            print("  ".join(f"{k} {out[k]:.3f}" for k in keys))
    if _JSON.value:
        os.makedirs(os.path.dirname(os.path.abspath(_JSON.value)), exist_ok=True)
        with open(_JSON.value, "w") as f:
            json.dump(out, f, indent=2, sort_keys=True)


if __name__ == "__main__":
    app.run(main)
