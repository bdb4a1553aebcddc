"""Index arrays of a game shape, computed once per shape.

GameShape's own index properties are cached per instance, but a fresh GameShape is built for
every scenario, so the per-solve code reads them from here instead (keyed by the shape's value).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from core.model.game import GameShape


@dataclass(frozen=True)
class ShapeIndices:
    controls: np.ndarray  # (N, K, dims) positions in z of every thrust
    states: np.ndarray  # (N, K, 2*dims) positions in z of every shifted state k=1..K
    positions: np.ndarray  # (N, K, dims) the position part of ``states``
    velocities: np.ndarray  # (N, K, dims) the velocity part of ``states``
    ego: np.ndarray  # (C,) robot index of each couple's ego
    obstacle: np.ndarray  # (C,) robot index of each couple's obstacle


@lru_cache(maxsize=256)
def indices_for(shape: GameShape) -> ShapeIndices:
    couples = np.array(shape.couples, dtype=int).reshape(-1, 2)
    states = shape.state_indices
    arrays = ShapeIndices(
        controls=shape.control_indices, states=states, positions=states[:, :, : shape.dims],
        velocities=states[:, :, shape.dims :], ego=couples[:, 0].copy(), obstacle=couples[:, 1].copy(),
    )
    for array in vars(arrays).values():
        array.setflags(write=False)
    return arrays
