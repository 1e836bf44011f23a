"""The one Levenberg-Marquardt driver: per-problem state, damping, decision and stopping rule.

(Being written: the constants below are the ones every backend uses.)
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["LM", "Constants"]


class Constants(NamedTuple):
    """The driver's constants; the compiled kernel receives them in this order (a double array).

    Attributes:
        damping_start: damping of a problem's first step.
        damping_down: factor on the damping after a kept step.
        damping_up: factor on the damping after a dropped step.
        damping_min: floor of the damping.
        damping_max: ceiling; a problem whose damping reaches it has converged (no step lowers
            its cost: a stationary point).
        damping_converged: damping at or below which a small gain means convergence.
    """

    damping_start: float = 1e-3
    damping_down: float = 0.2
    damping_up: float = 5.0
    damping_min: float = 1e-9
    damping_max: float = 1e10
    damping_converged: float = 1e-2


LM = Constants()
