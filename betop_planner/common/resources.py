"""How many worker processes this machine can hold: usable cores and available memory.

``workers=999`` on a 2-core machine would start hundreds of processes that each load a planner
(BeTop's model and features: about 300 MB) and then fight over the cores or exhaust memory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Tuple

#: [bytes] what one planner worker process holds (a BeTop worker: model, features, the scenario)
BYTES_PER_WORKER = 300 * 2**20
MEMINFO = Path("/proc/meminfo")
_KIB = 1024


def usable_cores() -> int:
    """:return: the cores this process may run on (its affinity mask where known), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # no affinity masks (macOS): every core counts
        return max(os.cpu_count() or 1, 1)


def available_memory_bytes(meminfo: Path = MEMINFO) -> Optional[int]:
    """:param meminfo: the kernel's memory report. :return: ``MemAvailable`` in bytes, or None where unreadable."""
    try:
        text = meminfo.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        name, _, value = line.partition(":")
        if name.strip() == "MemAvailable":
            parts = value.split()
            try:
                return int(parts[0]) * _KIB  # reported in kB
            except (IndexError, ValueError):
                return None
    return None


def cap_workers(
    requested: int,
    bytes_per_worker: int = BYTES_PER_WORKER,
    cores: Optional[int] = None,
    memory_bytes: Optional[int] = None,
    meminfo: Path = MEMINFO,
) -> Tuple[int, Optional[str]]:
    """Cap a worker count by the usable cores and by the memory available for workers.

    :param requested: the workers asked for (>= 1).
    :param bytes_per_worker: [bytes] memory one worker holds.
    :param cores: usable cores (default: :func:`usable_cores`).
    :param memory_bytes: [bytes] available memory (default: read from ``meminfo``; no memory cap
        where it cannot be read).
    :param meminfo: the kernel's memory report.
    :return: (workers to start, a one-line note saying why it is fewer, or None when not capped).
    """
    cores = usable_cores() if cores is None else max(int(cores), 1)
    memory = available_memory_bytes(meminfo) if memory_bytes is None else memory_bytes
    by_memory = max(memory // bytes_per_worker, 1) if memory is not None else None
    limits = [cores] + ([by_memory] if by_memory is not None else [])
    workers = max(min([int(requested)] + limits), 1)
    if workers == requested:
        return workers, None
    reasons = [f"{cores} usable cores"]
    if by_memory is not None:
        reasons.append(f"memory for {by_memory} workers at ~{bytes_per_worker // 2**20} MB each")
    return workers, f"workers={requested} capped to {workers} ({', '.join(reasons)})"
