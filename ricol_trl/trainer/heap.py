"""Giving the C heap's freed memory back to the operating system between phases of a run.

PyTorch's CPU tensors come from the C allocator. glibc keeps the blocks a phase frees (an update's
activations, a scoring batch's logits) in its heap for later reuse, so the resident set of a
process grows to the sum of what several phases left fragmented, not to the largest phase's need.
``malloc_trim(0)`` hands every whole free page of the heap back (``madvise(MADV_DONTNEED)``):
the pages stay mapped and are faulted in again, zeroed, when a later allocation touches them.
Blocks above glibc's *mmap threshold* get a mapping of their own, which ``free`` unmaps at once;
but glibc raises that threshold (from 128 KiB up to 32 MiB) each time such a block is freed, so
after the first large tensor is freed most activations land in the heap instead and outlive
their use there. :func:`return_large_blocks_at_free` fixes the threshold, which stops the raising.

Both are calls into the C library where it has them (glibc on Linux) and no-ops elsewhere. With
``RICOLConfig.release_memory`` set, :class:`~ricol_trl.trainer.RICOLTrainer` fixes the threshold
when it is built and calls :func:`release_freed_memory` after each iteration's collection, every
optimizer step and each evaluation (docs/trainer.md, "Memory", has the measurement).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_freed_memory", "can_release", "return_large_blocks_at_free", "MMAP_THRESHOLD"]

#: glibc's initial mmap threshold (bytes), kept fixed by :func:`return_large_blocks_at_free`
MMAP_THRESHOLD = 128 * 1024
_M_MMAP_THRESHOLD = -3   # mallopt's parameter number in glibc's malloc.h


@functools.lru_cache(maxsize=None)
def _glibc_function(name: str, argtypes: tuple):
    """A glibc allocator function (``malloc_trim``, ``mallopt``), or ``None`` where the C library
    has none (musl, macOS, Windows)."""
    library = ctypes.util.find_library("c")
    if library is None:
        return None
    try:
        function = getattr(ctypes.CDLL(library), name)
    except (OSError, AttributeError):
        return None
    function.argtypes, function.restype = list(argtypes), ctypes.c_int
    return function


def _malloc_trim():
    return _glibc_function("malloc_trim", (ctypes.c_size_t,))


def can_release() -> bool:
    """Whether :func:`release_freed_memory` does anything here (a C library with ``malloc_trim``)."""
    return _malloc_trim() is not None


def release_freed_memory() -> bool:
    """Return the heap's free pages to the operating system; ``True`` if any memory was released.

    Nothing live is touched: only pages no allocation holds. Where the C library has no
    ``malloc_trim`` it does nothing and returns ``False``.
    """
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False


def return_large_blocks_at_free(threshold: int = MMAP_THRESHOLD) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes for the rest of the process, so every
    block at least that large is mapped on its own and returned to the operating system by
    ``free``; ``True`` if the C library took the setting (``False``: no glibc, nothing changed).

    It changes where blocks live, not what they hold: results are the same. Each large block then
    costs a ``mmap``/``munmap`` pair and its pages' first-touch faults (system time).
    """
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0 bytes, got {threshold}")
    mallopt = _glibc_function("mallopt", (ctypes.c_int, ctypes.c_int))
    return bool(mallopt(_M_MMAP_THRESHOLD, int(threshold))) if mallopt is not None else False
