r"""The TRL side of ``bench_grpo_step.py`` (``--side=trl``): ``GRPOTrainer`` on the same weights, prompts,
images, G, token budget (min = max), β, ε, learning rate, weight decay and grad clip as the other sides,
fp32, ``--threads``, no vLLM, no gradient checkpointing, the step's P prompts × G completions per optimizer
step (``per_device_train_batch_size`` = P·G, ``num_generations`` = G), timed per optimizer step by a
TrainerCallback. Its processor is ``Qwen2_5_VLProcessor`` with no video processor (``AutoProcessor`` needs
torchvision). Needs ``pip install -e '.[bench]'``.
"""

from __future__ import annotations

import math
import os
import statistics
import tempfile
import time

from bench_common import bare_messages, prompts_of, py_reward  # experiments/bench_common.py, beside this file


def run_trl(model_dir: str, samples: list, hp: dict, reps: int, warmup: int, threads: int) -> dict:
    """Seconds per optimizer step of TRL's GRPOTrainer on ``samples`` (one step = all of them × G).

    Args:
      model_dir: the HF model directory.
      samples: the step's prompts (data.trajectory.Sample).
      hp: group, new_tokens, beta, clip, lr, weight_decay, max_grad_norm, theta_d, lambdas.
      reps, warmup: timed and untimed optimizer steps.
      threads: torch threads.
    """
    import torch
    from datasets import Dataset
    from PIL import Image
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration, TrainerCallback
    from transformers.models.qwen2_5_vl import Qwen2_5_VLProcessor
    from transformers.models.qwen2_vl import image_processing_pil_qwen2_vl as ip
    from trl import GRPOConfig, GRPOTrainer

    from navimaster_jax.models.processor import ImageProcessor
    from navimaster_jax.models.tokenizer import read_prompt_style

    class Processor(Qwen2_5_VLProcessor):  # no video processor: AutoProcessor would need torchvision
        def check_argument_for_proper_class(self, name, arg):
            return None if arg is None else super().check_argument_for_proper_class(name, arg)

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    with open(os.path.join(model_dir, "chat_template.jinja")) as f:
        template = f.read()
    images = ip.Qwen2VLImageProcessorPil.from_pretrained(model_dir)
    # Left padding, as the processor TRL builds itself (its forward re-tokenizes the prompts with padding).
    tok = AutoTokenizer.from_pretrained(model_dir, padding_side="left", truncation_side="left")
    proc = Processor(images, tok, None, chat_template=template)
    built = prompts_of(samples, ImageProcessor.from_pretrained(model_dir), read_prompt_style(model_dir))
    rows = []
    for i, (sample, (messages, _)) in enumerate(zip(samples, built)):
        # One user turn; TRL takes the image from the dataset's "image" column.
        rows.append({"prompt": bare_messages(messages), "image": Image.fromarray(sample.image), "index": i})
    # One prompt: the row repeated (each step draws it). Several: each epoch of the P distinct rows is one
    # step, so every step holds every prompt once (a repeated list would let a step draw a prompt twice).
    data = Dataset.from_list(rows * (warmup + reps) if len(rows) == 1 else rows)

    def reward(completions, index, **_):
        texts = [c[-1]["content"] if isinstance(c, list) else c for c in completions]
        return [
            py_reward(t, samples[i], built[i][1].scale_xy, hp["theta_d"], hp["lambdas"])
            for t, i in zip(texts, index)
        ]

    group, new = hp["group"], hp["new_tokens"]
    # TRL's defaults already match: temperature 1, top_p 1, top_k 0, no vLLM, fp16 off.
    args = GRPOConfig(
        output_dir=tempfile.mkdtemp(prefix="bench_grpo_trl_"),
        num_generations=group,
        per_device_train_batch_size=group * len(rows),  # the step's prompts × G completions per step
        max_completion_length=new,
        generation_kwargs={"min_new_tokens": new},
        beta=hp["beta"],
        epsilon=hp["clip"],
        learning_rate=hp["lr"],
        lr_scheduler_type="constant",
        weight_decay=hp["weight_decay"],
        max_grad_norm=hp["max_grad_norm"],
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
