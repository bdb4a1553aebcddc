"""Keepout's maths: HCW dynamics, the rotating-hyperplane game, its QP, and learning from demonstrations."""

from core.learning import learn
from core.riccati_ipm import warm_up
from core.solve import solve

__all__ = ["learn", "solve", "warm_up"]
