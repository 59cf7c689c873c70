"""The allocator setting of the model runner: freed large blocks are reused, not faulted in again."""

from __future__ import annotations

import subprocess
import sys

import pytest

from betop_planner.common import allocator

# A fresh process holds four 4 MB blocks at once (as a forward holds several pair tensors), frees
# them, 30 times over, and prints the minor page faults of the loop: np.ones writes every page.
_LOOP = """
import resource, sys
import numpy as np
from betop_planner.common.allocator import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
np.ones(2**19)  # warm numpy's own first-use allocations
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(30):
    blocks = [np.ones(2**19) for _ in range(4)]  # 4 x 4 MB of float64
    del blocks
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""

PAGES_PER_BLOCK = 2**22 // 4096


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _LOOP, mode], capture_output=True, text=True, timeout=60, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(allocator._glibc() is None, reason="glibc's mallopt is needed")
def test_retained_memory_is_reused_where_the_default_faults_every_block_in_again() -> None:
    # glibc's dynamic thresholds serve the blocks from the heap after the first frees, but the
    # 16 MB freed at its top exceed its trim threshold (twice the largest freed block): the
    # default hands them back and faults them in again in every round
    default, retained = _faults("default"), _faults("retain")
    assert default >= 10 * 4 * PAGES_PER_BLOCK  # over ten rounds of the four blocks (about half of each round here)
    assert retained <= 4 * PAGES_PER_BLOCK  # the first round's pages at most


def test_retain_freed_memory_decides_once() -> None:
    first = allocator.retain_freed_memory()
    assert allocator.retain_freed_memory() is first
    assert first == (allocator._glibc() is not None)
