r"""The machine's matmul peak as XLA reaches it: fp32 jitted matmuls at the model's shapes and a large square.

  python experiments/bench_peak.py --json=runs/bench/bench_peak.json

Shapes (m × k @ k × n) for the ``--preset`` stand-in (or ``--model_dir``'s config) at ``--tokens`` rows,
the row count of one packed GRPO update (P·(L + G·T)): the text q projection, gate/up, down, the LM head
over ``--head_rows`` response positions, the vision qkv and MLP over ``--vision_rows`` patches, and a
``--square``³ matmul whose rate is ``matmul_peak_gflops`` (the figure the benches divide by). Each rate is
2·m·k·n over the median of ``--reps`` timed repetitions after ``--warmup`` untimed ones; a repetition
runs the jitted product back to back until ≥ 20 ms have passed (``block_until_ready`` on the last), so
dispatch overhead is included as the model's own small kernels pay it.

The GRPO and rollout benches import :func:`measure` (this file, run in a subprocess, so its buffers stay
out of their peak RSS), :func:`phase_rates` and :func:`hf_generate_flops`.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence

from absl import app, flags

MIN_REP_S = 0.02


def model_shapes(config, tokens: int, head_rows: int, vision_rows: int) -> dict[str, tuple[int, int, int]]:
    """The model's main matmul shapes (m, k, n), keyed by a name.

    Args:
      config: a models.config.ModelConfig.
      tokens: rows of the text projections and MLP.
      head_rows: rows of the vocabulary projection.
      vision_rows: rows of the vision blocks.

    Returns:
      {name: (m, k, n)}.
    """
    t, v = config.text, config.vision
    return {
        "q_proj": (tokens, t.hidden_size, t.num_heads * t.head_dim),
        "gate_up": (tokens, t.hidden_size, t.intermediate_size),
        "down": (tokens, t.intermediate_size, t.hidden_size),
        "lm_head": (head_rows, t.hidden_size, t.vocab_size),
        "vision_qkv": (vision_rows, v.width, 3 * v.width),
        "vision_mlp": (vision_rows, v.width, v.mlp_dim),
    }


def matmul_peak_gflops(
    shapes: Mapping[str, tuple[int, int, int]], square: int = 2048, reps: int = 5, warmup: int = 2
) -> dict:
    """Measure fp32 XLA matmul rates.

    Args:
      shapes: {name: (m, k, n)} products to time.
      square: side of the large square product; its rate is the peak.
      reps: timed repetitions (the median is kept).
      warmup: untimed repetitions first.

    Returns:
      {"matmul_peak_gflops": the square's GFLOP/s, "gflops": {name: GFLOP/s}, "shapes": {name: [m, k, n]}},
      the shapes' names plus "square".
    """
    import jax
    import jax.numpy as jnp

    mm = jax.jit(lambda a, b: a @ b)

    def rate(m: int, k: int, n: int) -> float:
        ka, kb = jax.random.split(jax.random.PRNGKey(m * 31 + k * 7 + n))
        a = jax.random.normal(ka, (m, k), jnp.float32)
        b = jax.random.normal(kb, (k, n), jnp.float32)
        mm(a, b).block_until_ready()  # compile
        t0 = time.perf_counter()
        mm(a, b).block_until_ready()
        inner = max(1, int(MIN_REP_S / max(time.perf_counter() - t0, 1e-6)))  # calls per repetition
        times = []
        for r in range(warmup + reps):
            t0 = time.perf_counter()
            for _ in range(inner):
                out = mm(a, b)
            out.block_until_ready()
            if r >= warmup:
                times.append((time.perf_counter() - t0) / inner)
        return 2 * m * k * n / statistics.median(times) / 1e9

    shapes = {**shapes, "square": (square, square, square)}
    out = {name: rate(*shape) for name, shape in shapes.items()}
    return {
        "matmul_peak_gflops": out["square"],
        "gflops": out,
        "shapes": {k: list(v) for k, v in shapes.items()},
    }


def measure(model_dir: str, tokens: int, head_rows: int, vision_rows: int) -> dict:
    """Runs this file in a subprocess at the given shapes (``model_dir``'s config) and returns its result.

    Returns:
      matmul_peak_gflops' result.
    """
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    cmd = [sys.executable, os.path.abspath(__file__), f"--model_dir={model_dir}", f"--result={path}"]
    cmd += [f"--tokens={int(tokens)}", f"--head_rows={int(head_rows)}", f"--vision_rows={int(vision_rows)}"]
    subprocess.run(cmd, check=True, env=subprocess_env())
    with open(path) as f:
        return json.load(f)


def subprocess_env() -> dict[str, str]:
    """os.environ with the repository root on PYTHONPATH (for the benches' subprocesses)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}


def phase_rates(rows: Sequence[Mapping[str, float]], phases: Sequence[str]) -> dict[str, float]:
    """Per phase, ``{phase}_gflop`` (the FLOP count, median) and ``{phase}_gflops`` (achieved GFLOP/s,
    median over the rows) from rows holding ``flops_{phase}`` and the phase's seconds under ``phase``."""
    out = {}
    for k in phases:
        out[f"{k}_gflop"] = statistics.median(r[f"flops_{k}"] for r in rows) / 1e9
        out[f"{k}_gflops"] = statistics.median(r[f"flops_{k}"] / max(r[k], 1e-9) for r in rows) / 1e9
    return out


def hf_generate_flops(config, prompt_len: int, new: int, group: int, grid) -> int:
    """Matmul FLOPs of transformers' ``generate(num_return_sequences=G)`` of ``new`` tokens: the images
    encoded once (transformers 5 expands the encoder output, not the pixels), a G-row prefill with
    last-position logits, then new − 1 decode steps over a growing cache."""
    from navimaster_jax.models import flops

    return (
        flops.vision_flops(config, grid)
        + flops.forward_flops(config, prompt_len, batch=group, head_positions=1)
        + flops.decode_flops(config, prompt_len, new - 1, batch=group)
    )


def _define_flags() -> None:
    """Flags of this file's own main (defined there only, so importing it adds none to a bench)."""
    flags.DEFINE_string("json", None, "Write the result object here.")
    flags.DEFINE_string("result", None, "Subprocess use: write the result object here.")
    flags.DEFINE_string("preset", "standin", "Stand-in preset whose shapes are measured.")
    flags.DEFINE_string("model_dir", None, "Take the shapes from this HF directory's config.json instead.")
    flags.DEFINE_integer("tokens", 576, "Rows of the text matmuls (one packed update: L + G·T).")
    flags.DEFINE_integer("head_rows", 320, "Rows of the LM-head matmul (G·T response positions).")
    flags.DEFINE_integer("vision_rows", 256, "Rows of the vision matmuls (patches of a 224² image).")
    flags.DEFINE_integer("square", 2048, "Side of the large square matmul (the peak).")
    flags.DEFINE_integer("reps", 5, "Timed repetitions per shape.")
    flags.DEFINE_integer("warmup", 2, "Untimed repetitions first (compilation happens here).")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    from navimaster_jax.runtime import setup_jax_process

    setup_jax_process()  # the same process set-up as the benches' JAX side
    f = flags.FLAGS
    from navimaster_jax.models.config import from_hf_dict

    if f.model_dir:
        with open(os.path.join(f.model_dir, "config.json")) as fh:
            config = from_hf_dict(json.load(fh))
    else:
        from navimaster_jax.models.standin import get_preset, hf_config

        config = from_hf_dict(hf_config(get_preset(f.preset)))
    shapes = model_shapes(config, f.tokens, f.head_rows, f.vision_rows)
    res = matmul_peak_gflops(shapes, f.square, f.reps, f.warmup)
    for name, g in res["gflops"].items():
        m, k, n = res["shapes"][name]
        print(f"{name:<11} {m:>5}x{k}x{n:<6} {g:8.1f} GFLOP/s")
    print(f"matmul_peak_gflops {res['matmul_peak_gflops']:.1f}")
    for path in (f.result, f.json):
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            with open(path, "w") as fh:
                json.dump(res, fh, indent=2)


if __name__ == "__main__":
    _define_flags()
    app.run(main)
