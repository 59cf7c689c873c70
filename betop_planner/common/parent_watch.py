"""Pool workers that exit when their parent dies.

A process pool's workers and multiprocessing's resource tracker outlive a parent killed with
``kill -9`` (nothing runs in the parent to stop them): they are re-parented to PID 1 and each
BeTop worker keeps its model in memory. A worker that calls :func:`exit_with_parent` in its pool
initializer watches its parent's pid and exits as soon as it changes; the resource tracker then
sees its last client go and exits too.
"""

from __future__ import annotations

import os
import threading
import time

#: [s] how often a worker looks at its parent's pid
POLL_S = 0.5


def _watch(parent: int, poll_s: float) -> None:
    while True:
        if os.getppid() != parent:  # re-parented: the process that started us is gone
            os._exit(1)  # no cleanup to run: the parent that would collect our results is dead
        time.sleep(poll_s)


def exit_with_parent(poll_s: float = POLL_S) -> None:
    """Start a daemon thread that ends this process when its parent dies (call it in a pool initializer).

    :param poll_s: [s] polling period.
    """
    thread = threading.Thread(target=_watch, args=(os.getppid(), poll_s), name="exit-with-parent", daemon=True)
    thread.start()
