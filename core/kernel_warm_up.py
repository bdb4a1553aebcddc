"""core.warm_up: compile (or load from numba's on-disk cache) everything a first solve or learn runs compiled.

That is the independent KKT check (core/forward/acceptance.py), which every path's answer passes
through, first, because it is quick (seconds) and a job waiting on it would otherwise wait behind
numba's compiler lock while the Riccati kernels compile (core/forward/solvers/riccati_ipm.py, ~20 s
each: planar, planar pair and spatial); then the learn's banded LU (core/inverse/band_lu.py, ~3 s), which would
otherwise compile in the first learn of every process that found no cache. core/forward/solvers/kernels.py
runs this in the background and under a file lock when asked, so a server serves meanwhile and
compiles once per machine. It lives above core/forward and core/inverse because it warms both.
"""

from __future__ import annotations

import threading
from pathlib import Path

from core.forward.acceptance import compile_check
from core.forward.solvers import kernels
from core.forward.solvers.riccati_ipm import compile_kernels
from core.inverse.band_lu import compile_band_lu


def warm_up(*, background: bool = False, lock_path: Path | None = None) -> threading.Thread | None:
    """Compile or load the KKT check, the three Riccati kernels and the banded LU, so no job pays for it.

    With ``background`` the work runs in a daemon thread and the Riccati path declines until it is
    done; ``lock_path`` makes concurrent processes compile once.
    """
    return kernels.load(_compile_all, background=background, lock_path=lock_path)


def _compile_all() -> str:
    compiled = compile_check() + compile_kernels() + compile_band_lu()
    return "compiled" if compiled else "loaded from cache"
