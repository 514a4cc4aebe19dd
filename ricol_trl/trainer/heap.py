"""Giving the C heap's freed memory back to the operating system between phases of a run.

PyTorch's CPU tensors come from the C allocator. glibc keeps the blocks a phase frees (an update's
activations, a scoring batch's logits) in its heap for later reuse, so the resident set of a
process grows to the sum of what several phases left fragmented, not to the largest phase's need.
``malloc_trim(0)`` hands every whole free page of the heap back (``madvise(MADV_DONTNEED)``):
the pages stay mapped and are faulted in again, zeroed, when a later allocation touches them.

:func:`release_freed_memory` is that call where the C library has it (glibc on Linux) and a no-op
elsewhere; :class:`~ricol_trl.trainer.RICOLTrainer` calls it after each iteration's collection,
every optimizer step and each evaluation when ``RICOLConfig.release_memory`` is set
(docs/trainer.md, "Memory", has the measurement).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_freed_memory", "can_release"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or ``None`` where the C library has none (musl, macOS, Windows)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        trim = getattr(ctypes.CDLL(name), "malloc_trim")
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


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
