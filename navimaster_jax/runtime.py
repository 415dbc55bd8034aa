"""Process set-up for JAX-only entry points: `setup_jax_process()` = `block_torch()` + `trim_after_compiles()`.

`block_torch()` makes `import torch` fail for the rest of the process. The trainer, SFT, sweeps and
evaluator never use PyTorch, but two libraries they load import it when it is installed (it is, as the
test oracle): transformers' tokenizer loading (`is_torch_available()` → `import torch`) and tensorboardX's
writer module. Measured on the stand-in GRPO step (experiments/bench_grpo_step.py): ≈200 MB of resident
memory and about a second of start-up. Both libraries treat torch as optional and work without it.
Call it first thing in an entry point's main, never in library code or tests (the parity tests need torch).
einops picks a tensor's backend by trying every framework that has an entry in `sys.modules`, the blocked
torch included, so `block_torch()` loads einops' JAX backend first (one rearrange of a JAX array).

`trim_after_compiles()` returns the XLA compiler's freed heap to the OS after every compilation
(glibc `malloc_trim`, via a jax.monitoring listener on the backend-compile event, which fires before the
new executable first runs). LLVM frees what it allocated while compiling, but glibc keeps it, so each
compilation's transient stayed resident and stacked on the executable's first-run temporaries: on the
stand-in GRPO step the grad function's compile left +183 MB that a trim returns (744 → 562 MB, measured),
and the process peak fell from 914 to 793 MB. A trim costs milliseconds; compilations are few.
"""

from __future__ import annotations

import os
import sys


def block_torch() -> bool:
    """Hides PyTorch from this process; returns False (and does nothing) when torch is already imported."""
    if sys.modules.get("torch") is not None:
        return False
    import einops
    import jax.numpy as jnp

    einops.rearrange(jnp.zeros((1,)), "a -> a")  # einops' JAX backend, found while torch is not in sys.modules
    sys.modules["torch"] = None  # type: ignore[assignment]  # import → ImportError, find_spec → None
    # transformers' one "PyTorch was not found" advisory is expected here, not news.
    os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")
    return True


# Lowering ends just before the backend compile starts; the backend compile ends before the first run.
_TRIM_EVENTS = ("/jax/core/compile/jaxpr_to_mlir_module_duration", "/jax/core/compile/backend_compile_duration")
_trim_registered = False


def trim_after_compiles() -> bool:
    """Registers (once per process) the malloc_trim-after-compile listener; False if already registered."""
    global _trim_registered
    if _trim_registered:
        return False
    import jax

    from navimaster_jax.models.sampling import release_host_memory

    def listener(event: str, duration: float, **kwargs) -> None:
        del duration, kwargs
        if event in _TRIM_EVENTS:
            release_host_memory()

    jax.monitoring.register_event_duration_secs_listener(listener)
    _trim_registered = True
    return True


def setup_jax_process() -> None:
    """What every JAX-only entry point (experiments/grpo.py, sft.py, sweep.py, evaluate.py) runs first."""
    block_torch()
    trim_after_compiles()


def torch_blocked() -> bool:
    """Whether block_torch() is in effect."""
    return "torch" in sys.modules and sys.modules["torch"] is None
