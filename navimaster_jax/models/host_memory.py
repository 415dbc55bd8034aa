"""Host memory and host copies: glibc's `malloc_trim` to return freed memory to the OS (after a sampler call
once the resident set has grown, `HeapTrimmer`, and, through `navimaster_jax.runtime`, after every
compilation), and `to_host`, the whole value of an array that may span several processes."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


def _libc_malloc_trim() -> Any:
    """glibc's malloc_trim, or None where it does not exist (macOS, musl)."""
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _libc_malloc_trim()


def release_host_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim(0)``; a no-op elsewhere).

    XLA:CPU runs each execution's temporaries on pool threads, so they land in per-thread malloc arenas;
    freed but not returned, they add up to one copy per arena (a rollout worker once grew by ~140 MB over
    six 448² generate calls on the stand-in; on 2026-12-25's code it levels off ≈ 60 MB above a trimmed
    heap). The sampler calls it through `HeapTrimmer`, the compiler listener (runtime.py) after every
    compilation.
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


# Growth of the resident set (MiB) since the last trim that makes `HeapTrimmer` trim again.
TRIM_GROWTH_MB = 64.0


def resident_mb() -> float | None:
    """This process's resident set in MiB (/proc/self/statm, ≈ 20 µs); None where there is no /proc."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class HeapTrimmer:
    """`release_host_memory` after a sampler call only once the resident set has grown by more than
    ``growth_mb`` since the last trim (or since the first call), not after every call.

    A trim walks every arena and hands its free pages back, and the next call faults them in again: at the
    448² bench shape, trimming after every call made a call 7–18 % slower (0.183 against 0.155 s median,
    blocks of 8 calls alternating in one process), while without it the resident set levels off (460–466 MB
    over 21 calls; transformers' `generate` peaks at 586). The growth rule keeps the bound: memory freed but
    retained by the arenas is returned once it passes ``growth_mb``, and a working set that grows for good
    (a larger batch) becomes the new base after one trim. Where the resident set cannot be read, every call
    trims, as before.
    """

    def __init__(
        self,
        growth_mb: float = TRIM_GROWTH_MB,
        resident: Callable[[], float | None] | None = None,
        trim: Callable[[], None] | None = None,
    ):
        if not growth_mb >= 0:
            raise ValueError(f"HeapTrimmer: growth_mb must be ≥ 0, got {growth_mb!r}")
        self.growth_mb = float(growth_mb)
        self._resident = resident or resident_mb
        self._trim = trim or release_host_memory
        self.base: float | None = None
        self.trims = 0

    def __call__(self) -> bool:
        """Trim if the resident set outgrew the base; True when it trimmed."""
        rss = self._resident()
        if rss is not None and (self.base is None or rss - self.base <= self.growth_mb):
            if self.base is None:
                self.base = rss
            return False
        self._trim()
        self.trims += 1
        after = self._resident()
        self.base = after if after is not None else rss
        return True


def to_host(x: Any) -> np.ndarray:
    """The whole value of a jax.Array as numpy, also when its shards live in several processes (a
    multi-host batch split over every device: each process then gets the full array, which is what the
    host-side reward and bookkeeping of every process expect; `process_allgather` is a collective, so
    every process must call it for the same array)."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable or x.is_fully_replicated:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))
