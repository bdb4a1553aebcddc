"""Objects built once per game shape (templates, solvers, derivative functions), bounded by memory.

A CasADi template with its PIQP and IPOPT set-ups takes about 10 kB per QP variable and row
(measured: 46 MB for 2 robots x 300 steps, 420 MB for 10 robots x 300 steps), so a count limit
means nothing: a dozen large shapes once took a worker from 228 MB to 1.5 GB. Entries are dropped
least recently used first once their estimated bytes pass the budget; the newest entry always
stays, so one shape larger than the whole budget is still built once per use, not per call.
"""

from __future__ import annotations

import ctypes
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

from core.model.game import GameShape

T = TypeVar("T")

DEFAULT_BUDGET_MB = 1024.0
# Measured resident bytes per QP variable plus row, for a shape's template with PIQP and IPOPT set up.
SOLVER_BYTES_PER_ENTRY = 10_000
# The symbolic parameter derivatives of learning (core/inverse/sensitivity.py), per variable plus row.
SENSITIVITY_BYTES_PER_ENTRY = 2_000


def qp_size(shape: GameShape) -> int:
    """Variables plus constraint rows of the shape's QP (dynamics and hyperplanes)."""
    return shape.n_variables + shape.steps * shape.n_robots * shape.state_dim + shape.n_hyperplane_rows


class ShapeCache:
    def __init__(self, budget_mb: float = DEFAULT_BUDGET_MB) -> None:
        self.budget_bytes = int(budget_mb * 2**20)
        self._entries: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._lock = threading.RLock()

    @property
    def used_bytes(self) -> int:
        return sum(size for _, size in self._entries.values())

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: Hashable, build: Callable[[], T], estimate_bytes: int) -> T:
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return self._entries[key][0]
        value = build()  # outside the lock: building a large template takes seconds
        with self._lock:
            if key not in self._entries:
                self._entries[key] = (value, estimate_bytes)
                self._evict()
            return self._entries[key][0]

    def set_budget_mb(self, budget_mb: float) -> None:
        with self._lock:
            self.budget_bytes = int(budget_mb * 2**20)
            self._evict()

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
        _return_freed_memory()

    def _evict(self) -> None:
        evicted = False
        while len(self._entries) > 1 and self.used_bytes > self.budget_bytes:
            self._entries.popitem(last=False)
            evicted = True
        if evicted:
            _return_freed_memory()


def _return_freed_memory() -> None:
    """Ask glibc to hand freed heap pages back to the kernel, so the resident size really falls."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass  # not glibc: the memory is reused by later allocations instead


SHAPE_CACHE = ShapeCache()
