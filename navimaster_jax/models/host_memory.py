"""Returning freed host memory to the OS: glibc's `malloc_trim`, used after every sampler call and (through
`navimaster_jax.runtime`) after every compilation."""

from __future__ import annotations

from typing import Any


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
    freed but not returned, they add up to one copy per arena: without this a rollout worker's RSS grew
    by ~140 MB over six 448² generate calls on the stand-in (423 → 567 MB), with it it stays at ~440 MB.
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)
