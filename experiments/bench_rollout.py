r"""Rollout throughput: our jitted sampler vs transformers' PyTorch ``generate`` on the same stand-in weights.

  python experiments/bench_rollout.py --json=runs/bench_rollout.json [--runs=3]
  python experiments/bench_rollout.py --setting=science --json=runs/bench/bench_rollout_science.json

Setting (the GRPO rollout shape): the ``standin`` preset written to a temp dir, one image (224×224, then
448×448) and a ~200-token text prompt, G = 5 rollouts, 128 new tokens forced (no early EOS), temperature
1.0. Each side runs in its OWN subprocess (``--side=ours|hf --size=224|448``) so its peak RSS
(``ru_maxrss``) is its own; ``--runs`` processes per side (default 3), alternating ours / transformers (2
threads) / transformers (1 thread), and every figure is the median over a side's processes (this VM's speed
drifts by tens of per cent within minutes); ``speedup_paired`` is the median of each round's ours / transformers
ratio (adjacent processes, the same phase of the VM). Tokens/s = 5·128 / median wall time of a full generate call (vision + prefill
+ decode), after one warm-up call (median of --reps; ``*_best_*`` keys use the fastest call, the least
load-disturbed figure on a shared VM); ours also reports the first call's extra time as compile time.
transformers: ``generate(do_sample=True, num_return_sequences=5, min_new_tokens=128, max_new_tokens=128,
temperature=1.0)`` with ``torch.set_num_threads(2)`` (its generation defaults, e.g. top_k=50, apply).

The main invocation writes one flat JSON object: ours_tokens_per_s, hf_tokens_per_s, speedup,
ours_peak_rss_mb, hf_peak_rss_mb, ours_compile_s (224) and the same keys suffixed _448. FLOPs
(models/flops.py, matmuls only): ``{ours,hf}_rollout_gflop`` of one generate call as each side runs it
(ours: vision + prefill once per prompt, decode over the whole preallocated group cache; transformers:
images encoded once, a G-row prefill, decode over a growing cache) and the achieved
``{ours,hf}_rollout_gflops`` (GFLOP/s at the median call time).

``--setting=science`` (experiments/bench_common.py): issue #14's science baseline rollout instead, the
shape of one GRPO rollout step of ``configs/standin.py:base`` on assets/base_standin: its 4 prompts (2 GUI
216×480 + 2 embodied 448×252, the base's compact style, ≈230 tokens each, bucket 384) × G = 5, 32 new
tokens forced, temperature 1. Ours generates the 4 prompts in one call (as the trainer's rollout does);
transformers one batched ``generate`` of the 4 left-padded prompts with ``num_return_sequences=5``.
Tokens/s = 4·5·32 / the median call time; the keys are the bench setting's without the size suffix, plus
``setting``, ``prompts``, ``images``.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

from absl import app, flags
from bench_common import (  # experiments/bench_common.py, beside this file
    SETTINGS,
    bare_messages,
    median_of,
    paired_speedups,
    print_and_write,
    prompts_of,
    read_science,
    science_model_dir,
    science_samples,
    write_science_data,
)

_JSON = flags.DEFINE_string("json", None, "Write the flat result object here.")
_SIDE = flags.DEFINE_enum("side", "both", ["both", "ours", "hf"], "Which side to run (subprocess use).")
_SETTING = flags.DEFINE_enum("setting", "bench", list(SETTINGS), "bench | science (module docstring).")
_DATA = flags.DEFINE_string("data_dir", None, "Science: write_science_data's directory (default: new).")
_SIZE = flags.DEFINE_integer("size", 224, "Image side in pixels (bench setting; subprocess use).")
_MODEL = flags.DEFINE_string("model_dir", None, "Stand-in directory (default: write one to a temp dir).")
_RESULT = flags.DEFINE_string("result", None, "Subprocess: write this side's JSON result here.")
_REPS = flags.DEFINE_integer("reps", 5, "Timed repetitions per side (after one warm-up).")
_GROUP = flags.DEFINE_integer("group", 5, "Rollouts per prompt, G (bench setting; science: the config's).")
_NEW = flags.DEFINE_integer("new_tokens", 128, "Forced new tokens (bench setting; science: the config's).")
_THREADS = flags.DEFINE_integer("threads", 2, "torch threads of the hf side (the spec: 2).")
_RUNS = flags.DEFINE_integer("runs", 3, "Processes per side (alternating); figures are medians over them.")

_TEXT = (
    "You are a GUI agent. The screenshot shows the settings app of a phone. Task: turn on Wi-Fi, then "
    "open the network list and connect to the network named home, entering the password when asked. "
    "Previous actions: opened settings; scrolled down. Think step by step inside <think></think> and "
    "answer with one action as JSON inside <answer></answer>, for example click with a point, "
    "scroll with a direction, input_text with the text, navigate_back, navigate_home or wait."
)


def _image(size: int):
    import numpy as np

    return np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)


def _messages():
    return [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": _TEXT}]}]


def _prompts(model_dir: str, size: int) -> tuple[list, list, tuple[int, ...] | None]:
    """(conversations with bare image markers, one image per conversation, prompt buckets or None = the
    encoder's default) of the setting: the bench's one prompt at ``size``, or the science setting's four."""
    if _SETTING.value != "science":
        return [_messages()], [_image(size)], None
    from navimaster_jax.models.processor import ImageProcessor
    from navimaster_jax.models.tokenizer import read_prompt_style

    samples = science_samples(model_dir, _DATA.value)
    built = prompts_of(samples, ImageProcessor.from_pretrained(model_dir), read_prompt_style(model_dir))
    convs = [bare_messages(msgs) for msgs, _ in built]
    return convs, [s.image for s in samples], tuple(read_science(_DATA.value)[1]["buckets"])


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_ours(model_dir: str, size: int, reps: int, group: int, new: int) -> dict:
    """Our Policy.generate: returns tokens/s, compile seconds, prompt length, FLOPs and GFLOP/s."""
    from navimaster_jax.models import flops
    from navimaster_jax.models.policy import Policy

    convs, images, buckets = _prompts(model_dir, size)
    policy = Policy.from_pretrained(model_dir, **({} if buckets is None else {"buckets": buckets}))
    batch = policy.encode(convs, [[im] for im in images])
    kw = dict(group_size=group, max_new_tokens=new, temperature=1.0, force_length=True, prompts=batch)
    t0 = time.perf_counter()
    policy.generate(None, seed=0, **kw)
    first = time.perf_counter() - t0
    times = []
    for r in range(reps):
        t0 = time.perf_counter()
        ro = policy.generate(None, seed=r + 1, **kw)
        times.append(time.perf_counter() - t0)
    n_tok = len(convs) * group * new
    assert ro.mask.sum() == n_tok, "force_length must yield every token"
    med = statistics.median(times)
    fl = flops.rollout_flops(
        policy.config,
        ro.inputs.input_ids.shape[1],
        group,
        new,
        prompts=len(convs),
        steps=ro.steps,
        grid_thw=ro.inputs.grid_thw,
        fused=policy.sampler.fuse_weights,
    )
    return {
        "tokens_per_s": n_tok / med,
        "best_tokens_per_s": n_tok / min(times),
        "compile_s": max(0.0, first - med),
        "prompt_tokens": round(float(batch.lengths.mean())),
        "bucket": int(batch.input_ids.shape[1]),
        "gflop": fl / 1e9,
        "gflops": fl / med / 1e9,
    }


def run_hf(model_dir: str, size: int, reps: int, group: int, new: int, threads: int = 2) -> dict:
    """transformers generate on the same directory, inputs built by transformers' own tokenizer/processor."""
    import torch
    from bench_peak import hf_generate_flops  # experiments/bench_peak.py, beside this file
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl import image_processing_pil_qwen2_vl as ip

    from navimaster_jax.models.loading import read_config

    torch.set_num_threads(threads)
    tok = AutoTokenizer.from_pretrained(model_dir)
    proc = ip.Qwen2VLImageProcessorPil.from_pretrained(model_dir)
    with open(os.path.join(model_dir, "chat_template.jinja")) as f:
        template = f.read()
    convs, images, _ = _prompts(model_dir, size)
    img = proc(images=images, return_tensors="pt")  # every prompt's patches, concatenated in order
    texts = []
    for conv, grid in zip(convs, img["image_grid_thw"]):
        text = tok.apply_chat_template(
            conv, chat_template=template, tokenize=False, add_generation_prompt=True
        )
        texts.append(
            text.replace("<|image_pad|>", "<|image_pad|>" * (int(grid.prod()) // proc.merge_size**2))
        )
    enc = tok(texts, return_tensors="pt", add_special_tokens=False, padding=True, padding_side="left")
    image_id = tok.convert_tokens_to_ids("<|image_pad|>")
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, dtype=torch.float32).eval()
    kw = dict(
        input_ids=enc["input_ids"],
        attention_mask=enc["attention_mask"],
        pixel_values=img["pixel_values"],
        image_grid_thw=img["image_grid_thw"],
        mm_token_type_ids=(enc["input_ids"] == image_id).long(),
        do_sample=True,
        num_return_sequences=group,
        min_new_tokens=new,
        max_new_tokens=new,
        temperature=1.0,
        pad_token_id=tok.pad_token_id,
    )
    with torch.no_grad():
        model.generate(**kw)
        times = []
        for r in range(reps):
            torch.manual_seed(r)
            t0 = time.perf_counter()
            out = model.generate(**kw)
            times.append(time.perf_counter() - t0)
    rows = len(convs) * group
    assert out.shape == (rows, enc["input_ids"].shape[1] + new), out.shape
    n_prompt = int(enc["input_ids"].shape[1])  # the padded length every row runs at
    fl = hf_generate_flops(read_config(model_dir), n_prompt, new, rows, img["image_grid_thw"].numpy())
    return {
        "tokens_per_s": rows * new / statistics.median(times),
        "best_tokens_per_s": rows * new / min(times),
        "prompt_tokens": round(float(enc["attention_mask"].sum(1).float().mean())),
        "gflop": fl / 1e9,
        "gflops": fl / statistics.median(times) / 1e9,
    }


def _subprocess(side: str, size: int, model_dir: str, threads: int = 2) -> dict:
    with tempfile.NamedTemporaryFile("r", suffix=".json") as f:
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            f"--side={side}",
            f"--size={size}",
            f"--model_dir={model_dir}",
            f"--result={f.name}",
            f"--reps={_REPS.value}",
            f"--group={_GROUP.value}",
            f"--new_tokens={_NEW.value}",
            f"--threads={threads}",
            f"--setting={_SETTING.value}",
        ]
        cmd += [f"--data_dir={_DATA.value}"] if _DATA.value is not None else []
        subprocess.run(cmd, check=True)
        return json.load(open(f.name))


def _compare(size: int, model_dir: str, sfx: str) -> dict:
    """Both sides at one shape (transformers with 2 threads and with 1), as flat keys ending in ``sfx``.

    Each side runs in --runs processes, alternating ours / hf / hf 1-thread, and every figure is the median
    over its processes: this VM's speed drifts by tens of per cent within minutes, so one process per side
    can land the two sides in different regimes.
    """
    runs = [
        (
            _subprocess("ours", size, model_dir),
            _subprocess("hf", size, model_dir),
            _subprocess("hf", size, model_dir, threads=1),
        )
        for _ in range(_RUNS.value)
    ]
    ours, hf, hf1 = (median_of([r[i] for r in runs]) for i in range(3))
    paired = paired_speedups([r[0] for r in runs], [r[1] for r in runs])
    return {
        f"ours_tokens_per_s{sfx}": ours["tokens_per_s"],
        f"hf_tokens_per_s{sfx}": hf["tokens_per_s"],
        f"speedup{sfx}": ours["tokens_per_s"] / hf["tokens_per_s"],
        # Per round, ours over the transformers process run right after it (the same VM phase).
        f"speedup_paired{sfx}": paired["median"],
        f"speedup_paired_runs{sfx}": paired["runs"],
        f"ours_peak_rss_mb{sfx}": ours["peak_rss_mb"],
        f"hf_peak_rss_mb{sfx}": hf["peak_rss_mb"],
        f"ours_compile_s{sfx}": ours["compile_s"],
        # Matmul FLOPs of one generate call (models/flops.py) and the achieved rate of each side.
        f"ours_rollout_gflop{sfx}": ours["gflop"],
        f"hf_rollout_gflop{sfx}": hf["gflop"],
        f"ours_rollout_gflops{sfx}": ours["gflops"],
        f"hf_rollout_gflops{sfx}": hf["gflops"],
        f"hf_1thread_rollout_gflops{sfx}": hf1["gflops"],
        f"prompt_tokens{sfx}": ours["prompt_tokens"],
        f"hf_prompt_tokens{sfx}": hf["prompt_tokens"],
        f"bucket{sfx}": ours["bucket"],
        # On a shared 2-core VM torch's 2-thread OpenMP barriers can stall badly; the 1-thread
        # run shows the strongest transformers figure, and the speedup over it.
        f"hf_1thread_tokens_per_s{sfx}": hf1["tokens_per_s"],
        f"hf_1thread_peak_rss_mb{sfx}": hf1["peak_rss_mb"],
        f"speedup_vs_best_hf{sfx}": ours["tokens_per_s"] / max(hf["tokens_per_s"], hf1["tokens_per_s"]),
        # Fastest single call of each side: the least load-disturbed figure on a shared VM.
        f"ours_best_tokens_per_s{sfx}": ours["best_tokens_per_s"],
        f"hf_best_tokens_per_s{sfx}": max(hf["best_tokens_per_s"], hf1["best_tokens_per_s"]),
        f"speedup_best{sfx}": ours["best_tokens_per_s"]
        / max(hf["best_tokens_per_s"], hf1["best_tokens_per_s"]),
    }


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    science = _SETTING.value == "science"
    if _SIDE.value != "both":
        group, new = _GROUP.value, _NEW.value
        if science:
            hp = read_science(_DATA.value)[1]
            group, new = hp["group"], hp["new_tokens"]
        args = (_MODEL.value, _SIZE.value, _REPS.value, group, new)
        res = run_ours(*args) if _SIDE.value == "ours" else run_hf(*args, threads=_THREADS.value)
        res["peak_rss_mb"] = _peak_rss_mb()
        print(json.dumps({"side": _SIDE.value, "size": _SIZE.value, **res}))
        if _RESULT.value:
            with open(_RESULT.value, "w") as f:
                json.dump(res, f)
        return
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = _MODEL.value
        if science:
            if _DATA.value is None:
                flags.FLAGS.data_dir = write_science_data(os.path.join(tmp, "science"))
            model_dir = model_dir or science_model_dir()
            hp = read_science(_DATA.value)[1]
            out = {"setting": "science", "prompts": hp["prompts"], "group": hp["group"]}
            out |= {"new_tokens": hp["new_tokens"], "model_dir": model_dir}
            images = [s.image.shape[:2] for s in science_samples(model_dir, _DATA.value)]
            out["images"] = [f"{w}x{h}" for h, w in images]
            out |= _compare(0, model_dir, "")
        else:
            if model_dir is None:
                from navimaster_jax.models.standin import write_standin

                model_dir = write_standin(os.path.join(tmp, "standin"), "standin", 0)
            out = {}
            for size in (224, 448):
                out |= _compare(size, model_dir, "" if size == 224 else f"_{size}")
    print_and_write(out, _JSON.value)


if __name__ == "__main__":
    app.run(main)
