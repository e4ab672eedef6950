"""The leader's velocity references (MATH.md §3 u_ref): cosine, constant, waypoints.

All in the world ENU frame, m/s; ``t_s`` counts seconds from the start of the run.
Pure: numpy and the standard library only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from swarm.control.params import ControlError

__all__ = ["Reference", "constant_velocity", "cosine_velocity", "waypoint_velocity"]


def cosine_velocity(
    t_s: float,
    amplitude_mps: float = 1.0,
    omega_radps: float = 2.0 * math.pi / 30.0,
    axis: Sequence[float] = (0.0, 1.0),
    phase_rad: float = 0.0,
) -> np.ndarray:
    """The paper's leader profile u(t) = A cos(ωt + φ)·â (â = axis normalised), (2,) m/s."""
    ax, ay = _unit(axis, "axis")
    v = amplitude_mps * math.cos(omega_radps * t_s + phase_rad)
    return np.array([v * ax, v * ay])


def constant_velocity(t_s: float, vel_mps: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """A constant velocity reference (2,) m/s (t_s unused, kept for a uniform signature)."""
    del t_s
    return np.array([float(vel_mps[0]), float(vel_mps[1])])


def waypoint_velocity(
    t_s: float,
    pos_m: Sequence[float],
    waypoints_m: Sequence[Sequence[float]],
    speed_mps: float = 1.0,
    gain_per_s: float = 1.0,
) -> np.ndarray:
    """Follow the polyline through ``waypoints_m`` at ``speed_mps``, then hover at the last.

    The desired point p(t) moves along the polyline from waypoint 0 at arc length
    speed·t; u = speed·tangent + gain·(p(t) − pos). (2,) m/s, ENU.
    """
    vx, vy = _waypoint_vel(
        t_s, float(pos_m[0]), float(pos_m[1]), waypoints_m, speed_mps, gain_per_s
    )
    return np.array([vx, vy])


def _unit(axis: Sequence[float], name: str) -> tuple[float, float]:
    ax, ay = float(axis[0]), float(axis[1])
    nrm = math.sqrt(ax * ax + ay * ay)
    if not (nrm > 0 and math.isfinite(nrm)):
        raise ControlError(f"{name}: must be a finite non-zero direction, got {tuple(axis)!r}")
    return ax / nrm, ay / nrm


def _waypoint_vel(  # noqa: PLR0917 - private fast path
    t_s: float,
    px: float,
    py: float,
    waypoints_m: Sequence[Sequence[float]],
    speed_mps: float,
    gain_per_s: float,
) -> tuple[float, float]:
    remaining = max(t_s, 0.0) * speed_mps
    pts = [(float(w[0]), float(w[1])) for w in waypoints_m]
    if not pts:
        raise ControlError("waypoints_m: needs at least one waypoint")
    tx, ty = 0.0, 0.0
    dx, dy = pts[-1]
    for (ax, ay), (bx, by) in itertools.pairwise(pts):
        seg = math.sqrt((bx - ax) ** 2 + (by - ay) ** 2)
        if seg == 0.0:
            continue
        if remaining < seg:
            f = remaining / seg
            dx, dy = ax + f * (bx - ax), ay + f * (by - ay)
            tx, ty = (bx - ax) / seg, (by - ay) / seg
            break
        remaining -= seg
    return speed_mps * tx + gain_per_s * (dx - px), speed_mps * ty + gain_per_s * (dy - py)


@dataclass(frozen=True)
class Reference:
    """A leader's velocity reference; ``velocity_mps(t_s, pos_m)`` -> (2,) m/s, ENU.

    kind "cosine": u = A cos(ωt + φ)·axis (defaults A = 1 m/s, ω = 2π/30 rad/s, axis +y);
    "constant": u = vel_mps; "waypoints": follow ``waypoints_m`` at ``speed_mps`` with
    position feedback ``gain_per_s`` (see :func:`waypoint_velocity`). t_s counts from the
    start of the run.
    """

    kind: str = "cosine"
    amplitude_mps: float = 1.0
    omega_radps: float = 2.0 * math.pi / 30.0
    axis: tuple[float, float] = (0.0, 1.0)
    phase_rad: float = 0.0
    vel_mps: tuple[float, float] = (0.0, 0.0)
    waypoints_m: tuple[tuple[float, float], ...] = ()
    speed_mps: float = 1.0
    gain_per_s: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ("cosine", "constant", "waypoints"):
            raise ControlError(
                f"Reference.kind must be 'cosine', 'constant' or 'waypoints', got {self.kind!r}"
            )
        if self.kind == "cosine":
            _unit(self.axis, "Reference.axis")
        if self.kind == "waypoints" and not self.waypoints_m:
            raise ControlError("Reference.waypoints_m: kind 'waypoints' needs at least one point")
        for name in ("amplitude_mps", "omega_radps", "phase_rad", "speed_mps", "gain_per_s"):
            if not math.isfinite(getattr(self, name)):
                raise ControlError(f"Reference.{name} must be finite")

    @classmethod
    def cosine(
        cls,
        amplitude_mps: float = 1.0,
        omega_radps: float = 2.0 * math.pi / 30.0,
        axis: tuple[float, float] = (0.0, 1.0),
        phase_rad: float = 0.0,
    ) -> Reference:
        return cls(
            "cosine", amplitude_mps, omega_radps, (float(axis[0]), float(axis[1])), phase_rad
        )

    @classmethod
    def constant(cls, vel_mps: tuple[float, float]) -> Reference:
        return cls("constant", vel_mps=(float(vel_mps[0]), float(vel_mps[1])))

    @classmethod
    def waypoints(
        cls, waypoints_m: Sequence[Sequence[float]], speed_mps: float = 1.0, gain_per_s: float = 1.0
    ) -> Reference:
        pts = tuple((float(w[0]), float(w[1])) for w in waypoints_m)
        return cls("waypoints", waypoints_m=pts, speed_mps=speed_mps, gain_per_s=gain_per_s)

    def velocity_xy(self, t_s: float, px: float, py: float) -> tuple[float, float]:
        """Same as :meth:`velocity_mps` on plain floats (the per-agent fast path)."""
        if self.kind == "cosine":
            ax, ay = _unit(self.axis, "Reference.axis")
            v = self.amplitude_mps * math.cos(self.omega_radps * t_s + self.phase_rad)
            return v * ax, v * ay
        if self.kind == "constant":
            return self.vel_mps[0], self.vel_mps[1]
        return _waypoint_vel(t_s, px, py, self.waypoints_m, self.speed_mps, self.gain_per_s)

    def velocity_mps(self, t_s: float, pos_m: Sequence[float] | np.ndarray) -> np.ndarray:
        """Reference velocity (2,) m/s at t_s (s since start) for an agent at pos_m (2,)."""
        vx, vy = self.velocity_xy(float(t_s), float(pos_m[0]), float(pos_m[1]))
        return np.array([vx, vy])

