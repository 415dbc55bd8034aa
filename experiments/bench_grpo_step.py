r"""One GRPO step, our JAX trainer vs the same step written with transformers + PyTorch, on the stand-in.

  python experiments/bench_grpo_step.py --json=runs/bench/bench_grpo_step.json

Setting: the ``standin`` preset (written to a temp dir), ONE prompt (the affordance template, ≈250 text
tokens) with a 224×224 image (64 image tokens), G = 5 rollouts of 64 new tokens at temperature 1, the
paper's objective (clip ε = 0.2, k3 KL to the frozen reference with β = 0.01, token mean), AdamW, grad
clip 1.0, float32. A step is: rollout → reward → log-probs (π_ref by teacher forcing; π_old is the
sampler's own) → update (forward + backward + AdamW).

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

TRL (optional, ``pip install -e '.[bench]'``; ``--side=trl``): ``GRPOTrainer`` on the same weights, prompt,
image, G, token budget (min = max), β, ε, learning rate, weight decay and clip, fp32, ``--threads``, no
vLLM, no gradient checkpointing, one prompt × G per step, timed per optimizer step by a TrainerCallback;
adds ``trl_s_per_step``, ``speedup_vs_trl``, ``trl_peak_rss_mb``. Without TRL the bench says so and reports
the rest. Its processor is ``Qwen2_5_VLProcessor`` with no video processor (``AutoProcessor`` needs
torchvision).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

from absl import app, flags
from bench_peak import (
    hf_generate_flops,
    measure,
    phase_rates,
    subprocess_env,
)  # experiments/bench_peak.py, beside this file

_JSON = flags.DEFINE_string("json", None, "Write the flat result object here.")
_SIDE = flags.DEFINE_enum(
    "side", "both", ["both", "ours", "torch", "trl"], "Which side to run (subprocess use)."
)
_TRL = flags.DEFINE_bool("trl", True, "Also run the TRL GRPOTrainer side when trl is importable.")
_PEAK = flags.DEFINE_bool("peak", True, "Measure matmul_peak_gflops (experiments/bench_peak.py).")
_MODEL = flags.DEFINE_string("model_dir", None, "Stand-in directory (default: write one to a temp dir).")
_RESULT = flags.DEFINE_string("result", None, "Subprocess: write this side's JSON result here.")
_REPS = flags.DEFINE_integer("reps", 3, "Timed steps per side.")
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed steps first (ours compiles here).")
_NEW = flags.DEFINE_integer("new_tokens", 64, "New tokens per rollout.")
_GROUP = flags.DEFINE_integer("group", 5, "Rollouts per prompt (G).")
_THREADS = flags.DEFINE_integer("threads", 2, "torch threads (the spec: 2).")
_RUNS = flags.DEFINE_integer(
    "runs", 3, "Subprocesses per side, alternating; each figure is the median over them."
)

SIZE = 224
PHASES = ("rollout", "logprobs", "update")
PEAK_KEYS = ("matmul_peak_gflops", "update_gflops", "update_peak_fraction")
SIDE_FLAGS = ("reps", "warmup", "new_tokens", "group", "threads")  # passed on to each side's subprocess
THETA_D, LAMBDAS, BETA, CLIP, LR = 70.0, (0.1, 1.0, 1.0), 0.01, 0.2, 1e-6


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _sample():
    import numpy as np

    from navimaster_jax.actions import Action, ActionType, Domain
    from navimaster_jax.data.trajectory import Step, Trajectory

    image = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    step = Step(
        image=image, action=Action(ActionType.MOVETO, point=(120.0, 150.0)), thought="free floor ahead"
    )
    return Trajectory(
        "Point to the free space on the floor between the table and the sofa, close to the window.",
        Domain.EMBODIED,
        [step],
        "bench",
        "bench-0",
        {"task": "affordance"},
    )


def run_ours(model_dir: str, reps: int, warmup: int, new: int, group: int) -> dict:
    """Steps of the GRPO loop on a one-sample dataset; phase times from the loop's own timers."""
    from navimaster_jax.data.dataset import DatasetWriter
    from navimaster_jax.train import loop
    from navimaster_jax.train.config import default_config, validate

    work = tempfile.mkdtemp(prefix="bench_grpo_ours_")
    with DatasetWriter(os.path.join(work, "data")) as w:
        w.append(_sample())
    c = default_config()
    c.model_path, c.data.dataset_dirs, c.data.mix_ratio = model_dir, os.path.join(work, "data"), "0:1"
    c.dtype = c.param_dtype = "float32"
    c.rollout.group_size, c.rollout.prompts_per_rollout, c.rollout.max_new_tokens = group, 1, new
    c.train.prompts_per_update, c.train.micro_batch_size, c.train.remat = 1, group, False
    c.reward.theta_d, c.objective.beta = THETA_D, BETA
    c.optim.learning_rate, c.optim.schedule = LR, "constant"
    c.total_steps, c.checkpoint.every_steps = 1000, None
    c.log.progress_bar, c.log.text_every_steps = False, None
    run = loop._Run(validate(c), os.path.join(work, "run"))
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


def _py_reward(text: str, gt_point: tuple[float, float], scale: tuple[float, float]) -> float:
    """The dense reward of one moveto response in plain Python: λ1·R_F + λ2·R_T + λ3·R_G (no depth)."""
    from navimaster_jax.actions import ActionType, ParseStatus, parse_response

    p = parse_response(text)
    if p.status != ParseStatus.OK:
        return 0.0
    r = LAMBDAS[0]
    if p.action.type is ActionType.MOVETO:
        x, y = p.action.point[0] / scale[0], p.action.point[1] / scale[1]
        d = math.hypot(x - gt_point[0], y - gt_point[1])
        inside = 0 <= x < SIZE and 0 <= y < SIZE
        r += LAMBDAS[1] + (LAMBDAS[2] * (1 - d / THETA_D) if d < THETA_D and inside else 0.0)
    return r


def _resp_logp(model, batch, n_prompt: int):
    """(G, T) teacher-forced log-probs of the responses: one forward over [prompt ; response]."""
    seq, mask, pv, grid, resp = batch
    logits = model(input_ids=seq, attention_mask=mask, pixel_values=pv, image_grid_thw=grid).logits
    return logits[:, n_prompt - 1 : -1].float().log_softmax(-1).gather(-1, resp[..., None])[..., 0]


def run_torch(model_dir: str, reps: int, warmup: int, new: int, group: int, threads: int) -> dict:
    """The same step with transformers + torch (module docstring)."""
    import copy

    import numpy as np
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    from navimaster_jax.data.prompts import policy_prompt
    from navimaster_jax.data.samples import samples_from_trajectory
    from navimaster_jax.models import flops
    from navimaster_jax.models.loading import read_config
    from navimaster_jax.models.tokenizer import PromptEncoder

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    policy = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, dtype=torch.float32)
    ref = copy.deepcopy(policy).eval()
    for p in ref.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(policy.parameters(), lr=LR, weight_decay=0.01)
    enc = PromptEncoder.from_pretrained(model_dir)
    (sample,) = samples_from_trajectory(_sample())
    messages, cmap = policy_prompt(sample, enc.image_processor)  # the prompt our trainer builds
    p = enc.encode(messages)
    ids = torch.tensor(p.input_ids[None], dtype=torch.long)
    pv, grid = torch.tensor(p.pixel_values), torch.tensor(p.grid_thw)
    n_prompt = ids.shape[1]
    eos = list(enc.eos_token_ids)
    mc, grid_thw = read_config(model_dir), np.asarray(p.grid_thw).reshape(-1, 3)
    # generate, then G unpacked [prompt ; response] forwards with logits at every position (π_ref), the
    # update = 3 × one.
    fwd = flops.forward_flops(mc, n_prompt + new, batch=group, grid_thw=np.tile(grid_thw, (group, 1)))
    fl = {"flops_rollout": hf_generate_flops(mc, n_prompt, new, group, grid_thw), "flops_logprobs": fwd}
    fl["flops_update"] = flops.forward_backward_flops(fwd)
    rows = []
    for _ in range(warmup + reps):
        t0 = time.perf_counter()
        policy.eval()
        with torch.no_grad():
            out = policy.generate(
                input_ids=ids,
                attention_mask=torch.ones_like(ids),
                pixel_values=pv,
                image_grid_thw=grid,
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
        seq = out.sequences  # (G, L + T)
        resp = seq[:, n_prompt:]
        old = torch.stack(out.logits, 1).float().log_softmax(-1).gather(-1, resp[..., None])[..., 0]  # (G, T)
        t1 = time.perf_counter()
        texts = [enc.decode(r.tolist()) for r in resp]
        rewards = torch.tensor([_py_reward(t, sample.action.point, cmap.scale_xy) for t in texts])
        adv = (rewards - rewards.mean()) / (rewards.std() + 1e-6)
        t2 = time.perf_counter()
        batch = (seq, torch.ones_like(seq), pv.repeat(group, 1), grid.repeat(group, 1), resp)
        with torch.no_grad():
            ref_lp = _resp_logp(ref, batch, n_prompt)
        t3 = time.perf_counter()
        policy.train()
        logp = _resp_logp(policy, batch, n_prompt)
        ratio = torch.exp(logp - old)
        pg = -torch.minimum(ratio * adv[:, None], ratio.clamp(1 - CLIP, 1 + CLIP) * adv[:, None])
        diff = torch.clamp(ref_lp - logp, -10, 10)
        kl = torch.exp(diff) - diff - 1  # k3
        loss = (pg + BETA * kl).mean()  # every response token is valid (forced length)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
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
    res["prompt_tokens"] = int(n_prompt)
    res["finite_loss"] = bool(np.isfinite(float(loss.detach())))
    return res


def run_trl(model_dir: str, reps: int, warmup: int, new: int, group: int, threads: int) -> dict:
    """TRL's GRPOTrainer on the same weights and prompt (module docstring); seconds per optimizer step."""
    import torch
    from datasets import Dataset
    from PIL import Image
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration, TrainerCallback
    from transformers.models.qwen2_5_vl import Qwen2_5_VLProcessor
    from transformers.models.qwen2_vl import image_processing_pil_qwen2_vl as ip
    from trl import GRPOConfig, GRPOTrainer

    from navimaster_jax.data.prompts import policy_prompt
    from navimaster_jax.data.samples import samples_from_trajectory
    from navimaster_jax.models.processor import ImageProcessor

    class Processor(Qwen2_5_VLProcessor):  # no video processor: AutoProcessor would need torchvision
        def check_argument_for_proper_class(self, name, arg):
            return None if arg is None else super().check_argument_for_proper_class(name, arg)

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    with open(os.path.join(model_dir, "chat_template.jinja")) as f:
        template = f.read()
    images = ip.Qwen2VLImageProcessorPil.from_pretrained(model_dir)
    proc = Processor(images, AutoTokenizer.from_pretrained(model_dir), None, chat_template=template)
    (sample,) = samples_from_trajectory(_sample())
    messages, cmap = policy_prompt(sample, ImageProcessor.from_pretrained(model_dir))
    bare = [  # one user turn; TRL takes the image from the dataset's "image" column
        {**m, "content": [{"type": "image"} if c["type"] == "image" else c for c in m["content"]]}
        for m in messages
    ]
    data = Dataset.from_list([{"prompt": bare, "image": Image.fromarray(sample.image)}] * (warmup + reps))

    def reward(completions, **_):
        texts = [c[-1]["content"] if isinstance(c, list) else c for c in completions]
        return [_py_reward(t, sample.action.point, cmap.scale_xy) for t in texts]

    # TRL's defaults already match: temperature 1, top_p 1, top_k 0, grad clip 1.0, no vLLM, fp16 off.
    args = GRPOConfig(
        output_dir=tempfile.mkdtemp(prefix="bench_grpo_trl_"),
        num_generations=group,
        per_device_train_batch_size=group,  # one prompt × G completions per optimizer step
        max_completion_length=new,
        generation_kwargs={"min_new_tokens": new},
        beta=BETA,
        epsilon=CLIP,
        learning_rate=LR,
        lr_scheduler_type="constant",
        weight_decay=0.01,
        max_steps=warmup + reps,
        bf16=False,
        gradient_checkpointing=False,  # TRL defaults to on; ours (no remat) and torch recompute nothing
        use_cpu=True,
        report_to=[],
        save_strategy="no",
        logging_steps=10**6,
        disable_tqdm=True,
        seed=0,
    )
    policy = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, dtype=torch.float32)
    trainer = GRPOTrainer(policy, reward, args=args, train_dataset=data, processing_class=proc)
    torch.set_num_threads(threads)
    times: list[float] = []

    class StepTimer(TrainerCallback):
        def on_step_begin(self, *_, **__):
            self.t0 = time.perf_counter()

        def on_step_end(self, *_, **__):
            times.append(time.perf_counter() - self.t0)

    trainer.add_callback(StepTimer())
    trainer.train()
    loss = [h["train_loss"] for h in trainer.state.log_history if "train_loss" in h]
    return {
        "s_per_step": statistics.median(times[warmup:]),
        "steps": len(times),
        "threads": torch.get_num_threads(),
        "finite_loss": bool(loss and math.isfinite(loss[-1])),
    }


def _median_of(results: list[dict]) -> dict:
    """Per numeric field, the median over a side's subprocess runs; the peak RSS of each run is kept too."""
    out = {
        k: statistics.median(r[k] for r in results)
        for k, v in results[0].items()
        if isinstance(v, int | float) and not isinstance(v, bool)
    }
    out.update({k: v for k, v in results[0].items() if k not in out})
    out["peak_rss_mb_runs"] = [r["peak_rss_mb"] for r in results]
    return out


def _side(side: str, model_dir: str) -> dict:
    """Runs one side in a subprocess and returns its JSON (with its peak RSS)."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    cmd = [sys.executable, os.path.abspath(__file__), f"--side={side}", f"--model_dir={model_dir}"]
    cmd += [f"--result={path}"] + [f"--{n}={flags.FLAGS[n].value}" for n in SIDE_FLAGS]
    subprocess.run(cmd, check=True, env=subprocess_env())
    with open(path) as f:
        return json.load(f)


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    model_dir = _MODEL.value
    if model_dir is None:
        from navimaster_jax.models.standin import write_standin

        model_dir = write_standin(tempfile.mkdtemp(prefix="bench_grpo_standin_"), "standin")
    if _SIDE.value != "both":
        args = (model_dir, _REPS.value, _WARMUP.value, _NEW.value, _GROUP.value)
        if _SIDE.value == "ours":
            from navimaster_jax.runtime import setup_jax_process

            setup_jax_process()  # what experiments/grpo.py does (no PyTorch import, compiler heap trimmed)
            res = run_ours(*args)
        else:
            res = (run_torch if _SIDE.value == "torch" else run_trl)(*args, _THREADS.value)
        res["peak_rss_mb"] = _peak_rss_mb()
        with open(_RESULT.value, "w") as f:
            json.dump(res, f)
        return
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
    ours, torch_ = _median_of(runs["ours"]), _median_of(runs["torch"])
    out = {f"ours_{k}": v for k, v in ours.items()} | {f"torch_{k}": v for k, v in torch_.items()}
    out["speedup"] = torch_["s_per_step"] / ours["s_per_step"]
    out["rss_ratio"] = ours["peak_rss_mb"] / torch_["peak_rss_mb"]
    out.update(
        group=_GROUP.value, new_tokens=_NEW.value, image=SIZE, reps=_REPS.value, runs=len(runs["ours"])
    )
    out["trl_available"] = not trl_missing
    if "trl" in runs:
        trl = _median_of(runs["trl"])
        out |= {f"trl_{k}": v for k, v in trl.items()}
        out["speedup_vs_trl"] = trl["s_per_step"] / ours["s_per_step"]
    if _PEAK.value:  # bench_peak.py in its own process, at ours' update shapes
        peak = measure(model_dir, ours["update_rows"], _GROUP.value * _NEW.value, ours["vision_rows"])
        out |= {f"matmul_gflops_{k}": v for k, v in peak["gflops"].items()}
        out["matmul_peak_gflops"], out["update_gflops"] = peak["matmul_peak_gflops"], ours["update_gflops"]
        out["update_peak_fraction"] = ours["update_gflops"] / peak["matmul_peak_gflops"]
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
