"""The cores a learned model's prediction may use: a batch's rows split across threads.

Each thread runs torch with one intra-op thread on its own rows, so no thread spins waiting for
another (torch's own intra-op pool does, and is far slower on a busy machine than one thread:
`registry._load_network`). The matrix products release the GIL, so the rows run in parallel.
A process-wide setting, as torch's thread count is; `prediction.threads` in the config sets it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

# Below this many rows a thread's share is too small to pay for the hand-over.
MIN_ROWS_PER_THREAD = 32

_threads = 0
_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def set_threads(threads: int) -> None:
    """Use at most `threads` threads for one batch; 0: every usable core. The pool's threads stay
    (a smaller count leaves some idle), so changing the count back and forth costs nothing."""
    global _threads
    if threads < 0:
        raise ValueError(f"threads must be 0 (every usable core) or more, got {threads}")
    _threads = threads


def threads() -> int:
    return _threads or usable_cores()


def by_rows(rows_of: Callable[..., Any], *tensors: Any) -> Any:
    """`rows_of(*tensors)`, with the tensors' first dimension split across threads and the
    results joined along it. `rows_of` must treat each row alone. Under autograd (training) it
    runs in one piece: grad and inference modes are per thread."""
    import torch

    global _pool, _pool_size
    n = len(tensors[0])
    parts = min(threads(), n // MIN_ROWS_PER_THREAD)
    if parts < 2 or torch.is_grad_enabled():
        return rows_of(*tensors)
    if _pool_size < parts - 1:
        if _pool is not None:
            _pool.shutdown(wait=False)
        _pool, _pool_size = ThreadPoolExecutor(max_workers=parts - 1, thread_name_prefix="predict"), parts - 1
    bounds = [round(n * k / parts) for k in range(parts + 1)]

    def run(start: int, stop: int) -> Any:
        with torch.inference_mode():
            return rows_of(*(t[start:stop] for t in tensors))

    others = [_pool.submit(run, bounds[k], bounds[k + 1]) for k in range(1, parts)]
    first = run(bounds[0], bounds[1])
    return torch.cat([first, *(f.result() for f in others)])
