"""Process set-up for JAX-only entry points.

`block_torch()` makes `import torch` fail for the rest of the process. The trainer, SFT, sweeps and
evaluator never use PyTorch, but two libraries they load import it when it is installed (it is, as the
test oracle): transformers' tokenizer loading (`is_torch_available()` → `import torch`) and tensorboardX's
writer module. Measured on the stand-in GRPO step (experiments/bench_grpo_step.py): ≈200 MB of resident
memory and about a second of start-up. Both libraries treat torch as optional and work without it.
Call it first thing in an entry point's main, never in library code or tests (the parity tests need torch).
"""

from __future__ import annotations

import os
import sys


def block_torch() -> bool:
    """Hides PyTorch from this process; returns False (and does nothing) when torch is already imported."""
    if sys.modules.get("torch") is not None:
        return False
    sys.modules["torch"] = None  # type: ignore[assignment]  # import → ImportError, find_spec → None
    # transformers' one "PyTorch was not found" advisory is expected here, not news.
    os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")
    return True


def torch_blocked() -> bool:
    """Whether block_torch() is in effect."""
    return "torch" in sys.modules and sys.modules["torch"] is None
