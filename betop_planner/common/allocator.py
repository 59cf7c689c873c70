"""Keep the memory a forward frees inside the process, for the next forward.

The paper-size decoder allocates and frees the same large temporaries at every call (its per-mode
pair tensors, [33, 6, 33, 128] floats: 3.3 MB each). glibc serves blocks above its mmap threshold
(128 kB at start, raised only as such blocks are freed) with fresh ``mmap`` calls and returns the
free top of its heap to the kernel past its trim threshold, so each forward wrote into pages the
kernel had to fault in and zero again: 1,500-7,800 minor page faults per forward at one thread, and
a fifth to a quarter of its time (``docs/speed.md``, 0.14.0). With both thresholds fixed above those
sizes the blocks stay in the heap and are reused; the arithmetic is the same, only where the
memory comes from changes. The cost is memory the process keeps after a peak: at most
:data:`TRIM_THRESHOLD_BYTES` of free heap top, beside what it holds anyway.

The setting is process-wide and lasts; it is made once, by the model runner on CPU
(:class:`~betop_planner.planners.betop.inference.BeTopInference`). Elsewhere than glibc (macOS,
musl) nothing is changed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from typing import Optional

#: [bytes] blocks below this come from the heap, not from their own mmap (glibc's largest allowed
#: value on 64-bit systems is 32 MiB); the pair tensors of a batch-1 forward are a few MB
MMAP_THRESHOLD_BYTES = 32 * 2**20
#: [bytes] free memory at the heap's top kept rather than returned to the kernel
TRIM_THRESHOLD_BYTES = 64 * 2**20
# glibc's mallopt parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_retained: Optional[bool] = None  # the outcome of the first call in this process


def _glibc() -> Optional[ctypes.CDLL]:
    """:return: the C library when it is glibc (it has ``mallopt`` and ``gnu_get_libc_version``), else None."""
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
    except OSError:
        return None
    if not (hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version")):
        return None  # musl and others: no glibc thresholds to set
    return libc


def retain_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds (:data:`MMAP_THRESHOLD_BYTES`, :data:`TRIM_THRESHOLD_BYTES`) for this process.

    Idempotent: the first call decides, later calls return its outcome.

    :return: whether the thresholds are set (False where the C library is not glibc or refused).
    """
    global _retained
    if _retained is None:
        libc = _glibc()
        _retained = bool(
            libc is not None
            and libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1  # mallopt returns 1 on success
            and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
        )
    return _retained
