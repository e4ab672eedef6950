"""What the MAVLink bridge streams differently to PX4 (see :mod:`bridges.mavlink`): the
take-off climb and the zero-velocity hold, both velocity setpoints shaped from PX4's own
local position (LOCAL_POSITION_NED, ENU here).

Why: PX4 flies velocity-only OFFBOARD setpoints with its velocity loop alone, which holds
no position (four idle copters on SIH drifted 0.1-0.2 m/s apart while the start gate
waited: margins -1.5 -> -3.3 m in 15 s); ArduCopter's GUIDED holds the position itself.
Owned by the bridge's one thread.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

__all__ = ["PULL_GAIN_PER_S", "PULL_MAX_MPS", "Px4Setpoints", "pull"]

Vec3 = tuple[float, float, float]

#: PX4's zero-velocity hold by velocity setpoints: gain, 1/s, and the largest pull, m/s
PULL_GAIN_PER_S: Final[float] = 1.0
PULL_MAX_MPS: Final[float] = 0.5
#: the climb's slowest speed near the take-off altitude, m/s
CLIMB_MIN_MPS: Final[float] = 0.2


def pull(target: Sequence[float], here: Sequence[float]) -> Vec3:
    """Velocity (3,) toward ``target`` from ``here`` (both (3,) ENU m): PULL_GAIN_PER_S
    times the error, at most PULL_MAX_MPS in norm."""
    err = [float(t) - float(h) for t, h in zip(target, here, strict=True)]
    norm = math.sqrt(sum(c * c for c in err))
    scale = min(PULL_GAIN_PER_S, PULL_MAX_MPS / max(norm, 1e-9))
    return (err[0] * scale, err[1] * scale, err[2] * scale)


class Px4Setpoints:
    """The velocity to send PX4, from the one the watchdog chose.

    ``climb_to``: the take-off altitude while climbing (m above home; None otherwise),
    set by the take-off step. ``climb_mps``: the climb speed.
    """

    def __init__(self, climb_mps: float) -> None:
        self.climb_mps = climb_mps
        self.climb_to: float | None = None
        self._hold_at: Vec3 | None = None

    def shape(self, vel: Vec3, here: Vec3 | None) -> Vec3:
        """The setpoint (ENU m/s) for ``vel`` with PX4's local position ``here`` (ENU m,
        None before the first): while climbing, straight up, slowing within 1 m of the
        altitude (zero horizontally: not back over the point where the EKF put the
        copter on the ground, which on SIH was 1-3 m off the truth before take-off and
        moved the copters 2-3 m during the climb); otherwise a zero velocity becomes a
        hold of the position where it began."""
        if self.climb_to is not None:
            self._hold_at = None  # a hold begins where the climb ends
            if here is None:
                return (0.0, 0.0, self.climb_mps)
            return (0.0, 0.0, min(self.climb_mps, max(CLIMB_MIN_MPS, self.climb_to - here[2])))
        if any(c != 0.0 for c in vel) or here is None:
            self._hold_at = None
            return vel
        if self._hold_at is None:
            self._hold_at = here
        return pull(self._hold_at, here)
