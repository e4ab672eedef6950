"""Batch simulation of a swarm under the FOV control law, in pure numpy.

Models (shared with ``bridges/vehicle.py``):

- :func:`vehicle_model` — each vehicle's own velocity loop, as the scenario's
  ``[vehicle]`` names it: :class:`ArduCopterVehicle` (ArduCopter's GUIDED response to
  velocity setpoints: dead time, its jerk-limited kinematic shaping, a tracking lag;
  identified on SITL), :class:`Px4SihVehicle` (PX4's OFFBOARD velocity loop on SIH: a
  dead time, then first order; identified on PX4 SITL) or :class:`FirstOrderVehicle`
  (:func:`vehicle_step`: a first-order response, time constant τ, acceleration-limited).
  All take the residual wind.
- :class:`WindModel` — gusty wind as a velocity disturbance: a mean plus a 2-D
  Ornstein–Uhlenbeck gust (correlation time T, half of it shared by the whole swarm),
  its magnitude clipped at the configured peak, times the rejection factor of the
  vehicle's velocity loop (what the loop leaves).
- :class:`UwbNoise` — a UWB tag's position: Gaussian σ per axis, dropouts (invalid
  samples), and occasional NLOS bias in a random horizontal direction.

:func:`simulate` runs a scenario: UWB samples at the UWB rate feed each agent's EMA
filter; at the control rate every agent runs the law (:func:`swarm.control.swarm_command_detail`
on the filtered positions, as each daemon would on the poses it receives), the command is
saturated, and the vehicles move. Everything is drawn from one ``numpy.random.Generator``
seeded by the scenario (or ``seed``), so a run is deterministic.

Link state is judged on the TRUE positions: an edge i→j is held while x_j stays inside s̃
of its sector (hence inside the true sector). Events are coalesced: one event when a
condition starts (a condition that returns within EVENT_HOLDOFF_S continues the same
episode), never one per step; the time series keep every step.

Pure: numpy and the standard library only (plus our own pure ``swarm.control`` and
``swarm.fov``); no clocks, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from swarm import control, fov, plan
from swarm.errors import SwarmError

if TYPE_CHECKING:  # swarm.config imports this module (the vehicle model's parameters)
    from swarm.config import Scenario

__all__ = [
    "ARDUCOPTER_KEYS",
    "ARDUCOPTER_RANGES",
    "PX4_SIH_KEYS",
    "ArduCopterParams",
    "ArduCopterVehicle",
    "FirstOrderVehicle",
    "NoiseParams",
    "Px4SihProfile",
    "Px4SihVehicle",
    "SimError",
    "SimEvent",
    "SimResult",
    "SimSetup",
    "UwbNoise",
    "WindModel",
    "WindParams",
    "profile_response",
    "setup_from_scenario",
    "sim_swarm",
    "simulate",
    "simulate_setup",
    "vehicle_model",
    "vehicle_step",
]

#: Swarms up to this size get the exact pairwise minimum distance every step (O(n²) but
#: cheap); larger ones get it from the spatial grid (exact when below R_c, else +inf).
EXACT_MIN_DISTANCE_N = 256

#: A condition (link broken, clamp, saturation, pair inside a radius) that returns within
#: this time of ending continues the same episode: no new event.
EVENT_HOLDOFF_S = 1.0


class SimError(SwarmError, ValueError):
    """A simulation that cannot be set up; the message names what is wrong."""


# ------------------------------------------------------------------- vehicle


def vehicle_step(
    pos_m: np.ndarray,
    vel_mps: np.ndarray,
    cmd_mps: np.ndarray,
    disturbance_mps: np.ndarray,
    dt_s: float,
    *,
    tau_s: float,
    a_max_mps2: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance vehicles by dt_s: v → v + clip(α (cmd + d − v), a_max·dt), x → x + ½(v + v')dt.

    α = 1 − exp(−dt/τ) (exact for the first-order lag over one step with a held target);
    the change of velocity is limited to a_max·dt in norm. pos_m, vel_mps, cmd_mps,
    disturbance_mps: (n, d) float64, ENU, m and m/s (d = 2 or 3). Returns new (pos, vel).
    """
    if not (dt_s > 0 and tau_s > 0 and a_max_mps2 > 0):
        raise SimError(
            f"vehicle_step needs dt_s, tau_s, a_max_mps2 > 0, got {dt_s}, {tau_s}, {a_max_mps2}"
        )
    alpha = -math.expm1(-dt_s / tau_s)
    dv = alpha * (cmd_mps + disturbance_mps - vel_mps)
    nrm = np.sqrt(np.einsum("ij,ij->i", dv, dv))
    lim = a_max_mps2 * dt_s
    over = nrm > lim
    if np.any(over):
        dv[over] *= (lim / nrm[over])[:, None]
    new_vel = vel_mps + dv
    new_pos = pos_m + 0.5 * (vel_mps + new_vel) * dt_s
    return new_pos, new_vel


def _sqrt_controller(err: np.ndarray, p: float, second_ord_lim: float, dt_s: float) -> np.ndarray:
    """ArduPilot's ``sqrt_controller`` (AP_Math/control.cpp) on error norms err (n,) ≥ 0.

    Linear (p·e) up to e = lim/p², then √(2·lim·(e − lim/(2p²))) so the correction's own
    rate of change stays within ``second_ord_lim``; never more than e/dt (no overshoot
    within one step).
    """
    linear_dist = second_ord_lim / (p * p)
    out = np.where(
        err > linear_dist,
        np.sqrt(2.0 * second_ord_lim * np.maximum(err - 0.5 * linear_dist, 0.0)),
        err * p,
    )
    return np.minimum(out, err / dt_s)


def _shrink(norm: np.ndarray, lim: np.ndarray | float) -> np.ndarray:
    """Factor (n,) that brings vectors of these norms down to at most lim (1 within it)."""
    lim_a = np.maximum(lim, 1e-300)
    return lim_a / np.maximum(norm, lim_a)


def _limit_accel_corner(
    vx: np.ndarray, vy: np.ndarray, ax: np.ndarray, ay: np.ndarray, a_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """ArduPilot's ``limit_accel_corner_xy`` on components (n,): ‖a‖ ≤ a_max.

    Along the velocity v: accelerating, the cross-track part has priority and the
    along-track part gets what is left; braking, the along-track part (≤ a_max) has
    priority. A vehicle at rest gets a plain norm limit. (Components, not (n, 2) rows:
    this runs every sub-step of every vehicle, and small-array numpy calls are the cost.)
    """
    speed = np.hypot(vx, vy)
    moving = speed > 0.0
    inv = 1.0 / np.where(moving, speed, 1.0)
    ux, uy = vx * inv, vy * inv
    n_a = np.hypot(ax, ay)
    pre = _shrink(n_a, 2.0 * a_max)  # pre-limit, as ArduPilot does
    px, py = ax * pre, ay * pre
    along = px * ux + py * uy
    cx, cy = px - ux * along, py - uy * along
    n_c = np.hypot(cx, cy)
    a2 = a_max * a_max
    accel = along > 0.0
    # accelerating: cross-track first; braking: along-track first
    along_acc = np.minimum(along, np.sqrt(np.maximum(a2 - np.minimum(n_c, a_max) ** 2, 0.0)))
    along_brk = np.maximum(along, -a_max)
    cross_lim = np.where(accel, a_max, np.sqrt(np.maximum(a2 - along_brk * along_brk, 0.0)))
    c_s = _shrink(n_c, cross_lim)
    al = np.where(accel, along_acc, along_brk)
    rest = _shrink(n_a, a_max)
    out_x = np.where(moving, cx * c_s + ux * al, ax * rest)
    out_y = np.where(moving, cy * c_s + uy * al, ay * rest)
    return out_x, out_y


@dataclass(frozen=True)
class ArduCopterParams:
    """ArduCopter 4.7's response to GUIDED velocity setpoints (identified on SITL).

    delay_s: dead time from the setpoint's arrival until the kinematic path starts to
    move (MAVLink handling, the 400 Hz loop, the attitude response's own onset).
    accel_max_mps2 / jerk_max_mps3: the horizontal kinematic shaping of
    ``AC_PosControl::input_vel_accel_xy`` (WPNAV_ACCEL = 250 cm/s², PSC_JERK_XY = 5 m/s³);
    accel_z_max_mps2 / jerk_z_max_mps3: the vertical one (WPNAV_ACCEL_Z, PSC_JERK_Z).
    pos_p / vel_p: the position and velocity loops that make the airframe track the path
    (PSC_POSXY_P = 1, PSC_VELXY_P = 2, 1/s); lag_s: the time constant of the airframe's
    acceleration behind the loops' demand (the lean-angle response: ATC_INPUT_TC and the
    rate loops). substep_s: the largest integration step (ArduCopter runs at 400 Hz; at
    20 ms the rise times are within 15 ms of a 2.5 ms step's, and the defaults were fitted
    at 20 ms). The defaults are the ``paper`` scenario's.
    """

    delay_s: float = 0.05
    accel_max_mps2: float = 2.5
    jerk_max_mps3: float = 5.0
    lag_s: float = 0.08
    pos_p: float = 1.0
    vel_p: float = 2.0
    accel_z_max_mps2: float = 1.0
    jerk_z_max_mps3: float = 5.0
    substep_s: float = 0.02

    def __post_init__(self) -> None:
        for name, (lo, hi) in ARDUCOPTER_RANGES.items():
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise SimError(
                    f"vehicle model 'arducopter': {name} must be in [{lo:g}, {hi:g}], got {v}"
                )
        if self.lag_s * self.pos_p > ARDUCOPTER_MAX_LAG_POS_P:
            raise SimError(
                f"vehicle model 'arducopter': lag_s × pos_p must be ≤ "
                f"{ARDUCOPTER_MAX_LAG_POS_P:g} (the tracking loop is unstable from 1), got "
                f"{self.lag_s:g} × {self.pos_p:g}"
            )
        if not (math.isfinite(self.substep_s) and 1e-4 <= self.substep_s <= 0.05):
            raise SimError(f"vehicle model 'arducopter': substep_s must be in [1e-4, 0.05], "
                           f"got {self.substep_s}")


#: The tracking loop (lag_s·s³ + s² + vel_p·s + vel_p·pos_p) is stable only for
#: lag_s·pos_p < 1 (Routh); the model asks for a margin of 2.
ARDUCOPTER_MAX_LAG_POS_P = 0.5

#: The range each ArduCopter model term may take: wider than ArduPilot's own parameter
#: ranges (WPNAV_ACCEL 0.5-5 m/s², PSC_JERK_XY 1-20 m/s³, PSC_POSXY_P 0.5-2, PSC_VELXY_P
#: 0.1-6), narrow enough that the shaping's gain J/A and the loops stay finite and stable
#: at the 20 ms step (vel_p·h ≤ 0.4); lag_s and pos_p also obey ARDUCOPTER_MAX_LAG_POS_P.
ARDUCOPTER_RANGES: dict[str, tuple[float, float]] = {
    "delay_s": (0.0, 2.0),
    "accel_max_mps2": (0.05, 20.0),
    "jerk_max_mps3": (0.1, 100.0),
    "lag_s": (0.0, 1.0),
    "pos_p": (0.0, 5.0),
    "vel_p": (0.0, 20.0),
    "accel_z_max_mps2": (0.05, 20.0),
    "jerk_z_max_mps3": (0.1, 100.0),
}


#: The [vehicle] keys of model "arducopter": every ArduCopterParams field but the step size.
ARDUCOPTER_KEYS: tuple[str, ...] = tuple(
    f.name for f in fields(ArduCopterParams) if f.name != "substep_s"
)


class _DeadTime:
    """A setpoint history for a dead time ``delay_s``: (t_s, cmd (n, d)) oldest first;
    before the first entry the setpoint is ``before`` (n, d)."""

    def __init__(self, delay_s: float, before: np.ndarray) -> None:
        self.delay_s = float(delay_s)
        self._hist: list[tuple[float, np.ndarray]] = []
        self._before = np.array(before, dtype=np.float64)

    def push(self, t_s: float, cmd: np.ndarray) -> None:
        """``cmd`` commanded at ``t_s`` (which must not decrease)."""
        if self._hist and t_s < self._hist[-1][0]:
            raise SimError(f"vehicle model: time went backwards ({self._hist[-1][0]} -> {t_s})")
        self._hist.append((float(t_s), cmd))

    def at(self, t_s: float) -> np.ndarray:
        """The setpoint in force at t_s: the last one commanded at or before t_s − delay."""
        due = t_s - self.delay_s + 1e-9
        h = self._hist
        k = 0
        while k + 1 < len(h) and h[k + 1][0] <= due:
            k += 1
        if k:
            self._before = h[k - 1][1]
            del h[:k]
        return h[0][1] if h and h[0][0] <= due else self._before

    def reset(self, mask: np.ndarray, vel_mps: np.ndarray) -> None:
        """Vehicles ``mask`` (n,) bool: every setpoint still to come into force is now
        ``vel_mps`` (n, d)."""
        for _t, c in self._hist:
            c[mask] = vel_mps[mask]
        self._before[mask] = vel_mps[mask]


class FirstOrderVehicle:
    """:func:`vehicle_step` behind the vehicle-model interface (no state of its own)."""

    name = "first-order"

    def __init__(self, tau_s: float, a_max_mps2: float) -> None:
        if not (tau_s > 0 and a_max_mps2 > 0):
            raise SimError(
                f"vehicle model 'first-order': tau_s and a_max_mps2 must be > 0, got "
                f"{tau_s}, {a_max_mps2}"
            )
        self.tau_s = float(tau_s)
        self.a_max_mps2 = float(a_max_mps2)

    def step(
        self,
        pos_m: np.ndarray,
        vel_mps: np.ndarray,
        cmd_mps: np.ndarray,
        disturbance_mps: np.ndarray,
        *,
        t_s: float,
        dt_s: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance from t_s to t_s + dt_s under cmd_mps (see :class:`ArduCopterVehicle`)."""
        return vehicle_step(
            pos_m, vel_mps, self._setpoint(cmd_mps, t_s), disturbance_mps, dt_s,
            tau_s=self.tau_s, a_max_mps2=self.a_max_mps2,
        )  # fmt: skip

    def _setpoint(self, cmd_mps: np.ndarray, t_s: float) -> np.ndarray:
        """The setpoint in force at ``t_s`` with ``cmd_mps`` commanded then: at once."""
        return cmd_mps

    def reset(self, mask: np.ndarray, vel_mps: np.ndarray) -> None:
        """Nothing to forget: the state is the caller's (pos, vel)."""


class ArduCopterVehicle:
    """n vehicles flying ArduCopter's GUIDED velocity control, vectorised.

    The chain, per vehicle (frames: ENU, m/s; shapes (n, d), d = 2 or 3):

    1. dead time: the setpoint in force at t is the one commanded at t − delay_s;
    2. kinematic shaping, as ``AC_PosControl::input_vel_accel_xy`` → ``shape_vel_accel_xy``
       (AP_Math/control.cpp) does it: a path (v_p, a_p) with v_p' = a_p; the acceleration
       target is ``sqrt_controller(v_sp − v_p, J/A, J)`` (linear 1/s gain J/A, then a
       square-root law so the approach stays jerk-limited), limited to A with braking
       priority (``limit_accel_corner_xy``), and a_p moves toward it at most J·dt
       (``shape_accel_xy``). The vertical axis the same with (A_z, J_z), clipped;
    3. tracking, as ``AC_PosControl::update_xy_controller``: the demand
       a_d = a_p + vel_p·(v_p + pos_p·(x_p − x) − v) (feed-forward plus the P terms of
       the position and velocity loops on the path's position x_p), and the airframe's
       acceleration follows a_d with time constant lag_s (the lean-angle response).
       The residual wind adds to the airframe's velocity after this loop (the wind
       model already is what the loop leaves, so it is not rejected a second time).

    State: the path (v_p, a_p), the tracking error x_p − x, the airframe's own tracked
    velocity and acceleration, and the setpoint history for the dead time.
    Time comes in (``t_s``): pure, no clock. ``reset`` re-starts the path of the vehicles
    in ``mask`` at a given velocity (a vehicle on the ground, a mode change).
    """

    name = "arducopter"

    def __init__(self, params: ArduCopterParams, n: int, dim: int,
                 vel_mps: np.ndarray | None = None) -> None:
        if dim not in (2, 3):
            raise SimError(f"vehicle model 'arducopter': dim must be 2 or 3, got {dim}")
        self.p = params
        self.n = int(n)
        self.dim = int(dim)
        v0 = np.zeros((n, dim)) if vel_mps is None else np.array(vel_mps, dtype=np.float64)
        if v0.shape != (n, dim):
            raise SimError(f"vehicle model: vel_mps must have shape ({n}, {dim}), got {v0.shape}")
        self.path_vel_mps = v0.copy()
        self.path_acc_mps2 = np.zeros((n, dim))
        self.track_err_m = np.zeros((n, dim))  # x_p − x (the wind's share left out)
        self.track_vel_mps = v0.copy()
        self.track_acc_mps2 = np.zeros((n, dim))
        # the setpoint history for the dead time; before the first entry the setpoint is
        # the velocity the vehicles started with (a hold)
        self._dead = _DeadTime(params.delay_s, v0)

    def reset(self, mask: np.ndarray, vel_mps: np.ndarray) -> None:
        """Restart the path of vehicles ``mask`` (n,) bool at ``vel_mps`` (n, d), no accel."""
        m = np.asarray(mask, dtype=bool)
        if not np.any(m):
            return
        v = np.asarray(vel_mps, dtype=np.float64)
        self.path_vel_mps[m] = v[m]
        self.path_acc_mps2[m] = 0.0
        self.track_err_m[m] = 0.0
        self.track_vel_mps[m] = v[m]
        self.track_acc_mps2[m] = 0.0
        self._dead.reset(m, v)

    def _shape(self, sp: np.ndarray, dt_s: float) -> None:
        """One step of the path toward setpoint sp (n, d): ArduPilot's order of updates."""
        p = self.p
        v, a = self.path_vel_mps, self.path_acc_mps2
        v += a * dt_s  # update_pos_vel_accel_xy: the path moves first
        # horizontal: shape_vel_accel_xy with limit_total_accel = false
        vx, vy = v[:, 0], v[:, 1]
        ex, ey = sp[:, 0] - vx, sp[:, 1] - vy
        e = np.hypot(ex, ey)
        rate = _sqrt_controller(e, p.jerk_max_mps3 / p.accel_max_mps2, p.jerk_max_mps3, dt_s)
        k = rate / np.where(e > 0.0, e, 1.0)
        tx, ty = _limit_accel_corner(vx, vy, ex * k, ey * k, p.accel_max_mps2)
        dx, dy = tx - a[:, 0], ty - a[:, 1]
        j = _shrink(np.hypot(dx, dy), p.jerk_max_mps3 * dt_s)  # shape_accel_xy
        a[:, 0] += dx * j
        a[:, 1] += dy * j
        if self.dim == 3:  # vertical: shape_vel_accel (1-D), accel within ±A_z
            ez = sp[:, 2] - v[:, 2]
            rz = _sqrt_controller(np.abs(ez), p.jerk_z_max_mps3 / p.accel_z_max_mps2,
                                  p.jerk_z_max_mps3, dt_s)
            tz = np.clip(np.copysign(rz, ez), -p.accel_z_max_mps2, p.accel_z_max_mps2)
            jz = p.jerk_z_max_mps3 * dt_s
            a[:, 2] += np.clip(tz - a[:, 2], -jz, jz)

    def step(
        self,
        pos_m: np.ndarray,
        vel_mps: np.ndarray,
        cmd_mps: np.ndarray,
        disturbance_mps: np.ndarray,
        *,
        t_s: float,
        dt_s: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance from t_s to t_s + dt_s with cmd_mps commanded at t_s; returns (pos, vel).

        pos_m, vel_mps: the airframe's state (n, d); cmd_mps: the velocity setpoint
        (n, d); disturbance_mps: residual wind (n, d), added to what the airframe tracks.
        Internally in sub-steps of at most ``substep_s``; t_s must not decrease.
        """
        if not dt_s > 0:
            raise SimError(f"vehicle model 'arducopter': dt_s must be > 0, got {dt_s}")
        cmd = np.array(cmd_mps, dtype=np.float64)
        if cmd.shape != (self.n, self.dim):
            raise SimError(
                f"vehicle model: cmd_mps must have shape ({self.n}, {self.dim}), got {cmd.shape}"
            )
        self._dead.push(t_s, cmd)
        p = self.p
        k = max(1, math.ceil(dt_s / p.substep_s - 1e-9))
        h = dt_s / k
        beta = 1.0 if p.lag_s == 0 else -math.expm1(-h / p.lag_s)
        pos = np.array(pos_m, dtype=np.float64)
        vel = np.array(vel_mps, dtype=np.float64)
        dist = np.asarray(disturbance_mps, dtype=np.float64)
        vt, at, err = self.track_vel_mps, self.track_acc_mps2, self.track_err_m
        for i in range(k):
            self._shape(self._dead.at(t_s + i * h), h)
            demand = self.path_acc_mps2 + p.vel_p * (self.path_vel_mps + p.pos_p * err - vt)
            at += beta * (demand - at)
            vt_new = vt + at * h
            err += (self.path_vel_mps - 0.5 * (vt + vt_new)) * h
            new_vel = vt_new + dist
            pos += 0.5 * (vel + new_vel) * h
            vt[:] = vt_new
            vel = new_vel
        return pos, vel


@dataclass(frozen=True)
class Px4SihProfile:
    """PX4 v1.15.2 SITL (SIH) in OFFBOARD: its response to velocity setpoints.

    A dead time ``delay_s``, then the first-order response ``tau_s`` with the acceleration
    limit ``a_max_mps2`` (:func:`vehicle_step`). Identified on SIH with the velocity loop
    and estimator settings ``bridges.px4_sih.PARAMS`` gives every instance (steps of 0.5,
    1 and 2 m/s and a ramp to 1.5 m/s at 50 Hz, ``tests/sitl/_px4fly.py``; the dead time
    includes the LOCAL_POSITION_NED the response was read from): RMS error 0.028 m/s,
    largest 0.15 m/s with EKF2's default noise settings (a first-order vehicle without
    the dead time: 0.12 m/s); with the instances' EKF2 settings within the comparison
    test's bounds (``tests/sitl/test_px4_sih.py``: RMS <= 0.06 m/s).
    """

    delay_s: float = 0.2
    tau_s: float = 0.3
    a_max_mps2: float = 4.0


#: The ``[vehicle]`` keys of model "px4-sih" (:class:`Px4SihProfile`'s fields).
PX4_SIH_KEYS: tuple[str, ...] = tuple(f.name for f in fields(Px4SihProfile))


class Px4SihVehicle(FirstOrderVehicle):
    """n vehicles flying PX4's OFFBOARD velocity control as :class:`Px4SihProfile` says:
    the setpoint in force at t is the one commanded at t − delay_s, followed to first
    order with the acceleration limit (:class:`FirstOrderVehicle`). Frames ENU; shapes
    (n, d); time comes in (``t_s``, not decreasing): pure, no clock."""

    name = "px4-sih"

    def __init__(self, profile: Px4SihProfile, n: int, dim: int) -> None:
        if not profile.delay_s >= 0:
            raise SimError(f"vehicle model 'px4-sih': delay_s must be >= 0, got {profile}")
        super().__init__(profile.tau_s, profile.a_max_mps2)
        self.p = profile
        self._dead = _DeadTime(profile.delay_s, np.zeros((n, dim)))

    def _setpoint(self, cmd_mps: np.ndarray, t_s: float) -> np.ndarray:
        """The setpoint commanded delay_s before ``t_s`` (``cmd_mps`` is commanded now)."""
        self._dead.push(t_s, np.array(cmd_mps, dtype=np.float64))
        return self._dead.at(t_s)

    def reset(self, mask: np.ndarray, vel_mps: np.ndarray) -> None:
        """The setpoints of vehicles ``mask`` still to come into force become ``vel_mps``."""
        self._dead.reset(np.asarray(mask, dtype=bool), np.asarray(vel_mps, dtype=np.float64))


def profile_response(profile: Px4SihProfile, t_s: np.ndarray, cmd_mps: np.ndarray, *,
                     dt_s: float = 0.01) -> np.ndarray:
    """Velocity (N,) m/s at the times ``t_s`` (N,) s, ascending, of one
    :class:`Px4SihVehicle` at rest commanded ``cmd_mps`` (N,) m/s along one axis (linear
    between samples, 0 before the first)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    cmd_mps = np.asarray(cmd_mps, dtype=np.float64)
    if t_s.ndim != 1 or t_s.shape != cmd_mps.shape or len(t_s) < 2:
        raise SimError(f"profile_response: t_s and cmd_mps must be (N,) with N >= 2, got "
                       f"{t_s.shape} and {cmd_mps.shape}")
    grid = np.arange(float(t_s[0]), float(t_s[-1]) + dt_s, dt_s)
    cmd = np.interp(grid, t_s, cmd_mps, left=0.0)
    vehicle = Px4SihVehicle(profile, 1, 1)
    pos, vel = np.zeros((1, 1)), np.zeros((1, 1))
    out = np.empty_like(grid)
    for k, c in enumerate(cmd):
        pos, vel = vehicle.step(pos, vel, np.array([[c]]), np.zeros((1, 1)),
                                t_s=float(grid[k]), dt_s=dt_s)
        out[k] = vel[0, 0]
    return np.interp(t_s, grid + dt_s, out, left=0.0)


def vehicle_model(cfg: Any, n: int, dim: int) -> FirstOrderVehicle | ArduCopterVehicle:
    """The vehicle model a ``[vehicle]`` config (``swarm.config.VehicleConfig``) names.

    ``cfg.model``: "first-order" (tau_s, a_max_mps2), "arducopter" (delay_s,
    accel_max_mps2, jerk_max_mps3, lag_s, pos_p, vel_p, accel_z_max_mps2,
    jerk_z_max_mps3) or "px4-sih" (delay_s, tau_s, a_max_mps2); a config
    without ``model`` is first-order. n vehicles in d = 2 or 3 dimensions, at rest.
    """
    kind = getattr(cfg, "model", "first-order")
    if kind == "first-order":
        return FirstOrderVehicle(float(cfg.tau_s), float(cfg.a_max_mps2))
    if kind == "px4-sih":
        return Px4SihVehicle(Px4SihProfile(**{k: float(getattr(cfg, k)) for k in PX4_SIH_KEYS}),
                             n, dim)
    if kind == "arducopter":
        d = ArduCopterParams()
        params = ArduCopterParams(
            **{
                k: float(getattr(cfg, k, getattr(d, k)))
                for k in ARDUCOPTER_KEYS
            }
        )
        return ArduCopterVehicle(params, n, dim)
    raise SimError(f"vehicle model {kind!r} is not one of 'first-order', 'arducopter', "
                   "'px4-sih'")


# ---------------------------------------------------------------------- wind


@dataclass(frozen=True)
class WindParams:
    """Wind model parameters (same fields as ``swarm.config.WindConfig``)."""

    gust_max_mps: float = 0.0
    mean_mps: tuple[float, float] = (0.0, 0.0)
    rejection: float = 0.11
    correlation_s: float = 3.0
    shared_fraction: float = 0.5


class WindModel:
    """Gusty wind as the velocity disturbance the vehicles' loops leave, (n, 2) m/s ENU.

    w_i(t) = mean + g_i(t), g_i = √f (shared OU) + √(1−f) (own OU), each a 2-D
    Ornstein–Uhlenbeck process with correlation time T and stationary
    σ = (peak − ‖mean‖)/3 per axis (the gusts' reach above the mean; peak/3 with no
    mean); ‖w_i‖ is clipped at ``gust_max_mps`` (the peak, mean included); the result is
    multiplied by ``rejection``. With gust_max 4.5 m/s and rejection 0.11 the vehicle
    sees at most ≈0.5 m/s. ``disturbance_mps`` must be called with non-decreasing t_s
    and a fixed n (the OU state advances by the exact discretisation). f =
    ``shared_fraction`` (default ½ when the config has no such field) is the part of the
    gust variance common to the whole swarm (1: one air mass, no relative disturbance).
    """

    def __init__(self, cfg: Any, rng: np.random.Generator) -> None:
        self.gust_max_mps = float(cfg.gust_max_mps)
        self.mean_mps = np.array([float(cfg.mean_mps[0]), float(cfg.mean_mps[1])])
        self.rejection = float(cfg.rejection)
        self.correlation_s = float(cfg.correlation_s)
        self.shared_fraction = float(getattr(cfg, "shared_fraction", 0.5))
        if not (0.0 <= self.shared_fraction <= 1.0):
            raise SimError(f"wind: shared_fraction must be in [0, 1], got {self.shared_fraction}")
        if not (self.gust_max_mps >= 0 and 0 <= self.rejection <= 1 and self.correlation_s > 0):
            raise SimError(
                "wind: need gust_max_mps >= 0, 0 <= rejection <= 1, correlation_s > 0, got "
                f"{self.gust_max_mps}, {self.rejection}, {self.correlation_s}"
            )
        self._rng = rng
        self._t_s: float | None = None
        self._shared: np.ndarray | None = None
        self._own: np.ndarray | None = None

    @property
    def off(self) -> bool:
        return self.gust_max_mps == 0.0 or self.rejection == 0.0

    def disturbance_mps(self, t_s: float, n: int) -> np.ndarray:
        """Residual wind velocity (n, 2) m/s at t_s for n vehicles: ``rejection × w_i``."""
        if self.off:
            return np.zeros((n, 2))
        return self.rejection * self.wind_mps(t_s, n)

    def wind_mps(self, t_s: float, n: int) -> np.ndarray:
        """The wind itself, w_i(t) (n, 2) m/s ENU (mean + gusts, clipped at gust_max), before
        any loop's rejection: what ArduCopter SITL is given to fly in (``swarm
        sitl-wind``). Zeros when ``gust_max_mps`` is 0 (the config then has no mean)."""
        if self.gust_max_mps == 0.0:
            return np.zeros((n, 2))
        sigma = max(0.0, self.gust_max_mps - float(np.hypot(*self.mean_mps))) / 3.0
        if self._own is None or self._t_s is None:
            self._shared = self._rng.normal(scale=sigma, size=(1, 2))
            self._own = self._rng.normal(scale=sigma, size=(n, 2))
            self._t_s = float(t_s)
        else:
            if self._own.shape[0] != n:
                raise SimError(
                    f"wind: model was started for {self._own.shape[0]} vehicles, got {n}"
                )
            dt = float(t_s) - self._t_s
            if dt < 0:
                raise SimError(f"wind: time went backwards ({self._t_s} s -> {t_s} s)")
            if dt > 0:
                a = math.exp(-dt / self.correlation_s)
                b = sigma * math.sqrt(1.0 - a * a)
                assert self._shared is not None
                self._shared = a * self._shared + b * self._rng.normal(size=(1, 2))
                self._own = a * self._own + b * self._rng.normal(size=(n, 2))
                self._t_s = float(t_s)
        assert self._shared is not None
        f = self.shared_fraction
        w = self.mean_mps + math.sqrt(f) * self._shared + math.sqrt(1.0 - f) * self._own
        mag = np.sqrt(np.einsum("ij,ij->i", w, w))
        over = mag > self.gust_max_mps
        if np.any(over):
            w[over] *= (self.gust_max_mps / mag[over])[:, None]
        return w


# ---------------------------------------------------------------------- UWB


@dataclass(frozen=True)
class NoiseParams:
    """UWB noise parameters (same fields as ``swarm.config.NoiseConfig``)."""

    rate_hz: float = 50.0
    sigma_m: float = 0.0
    dropout: float = 0.0
    nlos_prob: float = 0.0
    nlos_bias_m: float = 0.0


class UwbNoise:
    """UWB tag position samples: true + N(0, σ²) per axis (+ NLOS bias), with dropouts.

    With probability ``nlos_prob`` a sample carries an extra ``nlos_bias_m`` in a random
    horizontal direction (a non-line-of-sight range bias seen as a position error);
    with probability ``dropout`` a sample is lost (``valid`` False, position NaN).
    """

    def __init__(self, cfg: Any, rng: np.random.Generator) -> None:
        self.rate_hz = float(cfg.rate_hz)
        self.sigma_m = float(cfg.sigma_m)
        self.dropout = float(cfg.dropout)
        self.nlos_prob = float(cfg.nlos_prob)
        self.nlos_bias_m = float(cfg.nlos_bias_m)
        if not (
            self.rate_hz > 0
            and self.sigma_m >= 0
            and 0 <= self.dropout <= 1
            and 0 <= self.nlos_prob <= 1
            and self.nlos_bias_m >= 0
        ):
            raise SimError(f"noise: invalid parameters {cfg!r}")
        self._rng = rng

    def sample(self, true_pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Samples of true_pos_m (n, d) (d = 2 or 3, ENU m) -> (pos_m (n, d), valid (n,))."""
        p = np.asarray(true_pos_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise SimError(f"true_pos_m: expected shape (n, 2) or (n, 3), got {p.shape}")
        n = p.shape[0]
        out = p.copy()
        if self.sigma_m > 0:
            out += self._rng.normal(scale=self.sigma_m, size=p.shape)
        if self.nlos_prob > 0 and self.nlos_bias_m > 0:
            hit = self._rng.random(n) < self.nlos_prob
            ang = self._rng.uniform(-math.pi, math.pi, size=n)
            out[hit, 0] += self.nlos_bias_m * np.cos(ang[hit])
            out[hit, 1] += self.nlos_bias_m * np.sin(ang[hit])
        valid = np.ones(n, dtype=bool)
        if self.dropout > 0:
            valid = self._rng.random(n) >= self.dropout
            out[~valid] = np.nan
        return out, valid


class UwbTags:
    """The TDMA schedule of n UWB tags sharing one channel, and their noise.

    Tags range in turn, as Pozyx tags polling one after another do: round r starts at
    ``t_r`` (period ``1/rate_hz``); tag k of n is sampled at ``t_r + s(k)·Δ`` with
    ``Δ = 1/(n·rate_hz)`` and ``s(k) = k − k mod g``: tags closer than ``min_slot_s``
    share the slot of the first of their group of ``g = ⌈min_slot_s·n·rate_hz⌉``.
    The noise offsets of all n tags (:class:`UwbNoise` applied to zeros: N(0, σ²) per
    axis, NLOS bias, dropouts) are drawn at the round's start, so a seed gives the same
    noise sequence whatever the slot timing. After a stall the next round starts at the
    time of the call (late samples, not a burst).

    The caller owns the true positions: :meth:`due` says which tags are due by ``t_s``
    (a time on the caller's clock, s, non-decreasing), each as ``(k, slot_s, offset_m)``,
    and the sample is the tag's true position at ``slot_s`` plus ``offset_m`` ((3,) ENU,
    m). Used by ``swarm vehicles`` (simulated truth) and ``swarm sitl-tags`` (SITL's).
    """

    def __init__(self, noise: UwbNoise, n: int, *, min_slot_s: float = 0.0) -> None:
        if n < 1:
            raise SimError(f"uwb tags: need n >= 1, got {n}")
        if not (min_slot_s >= 0 and math.isfinite(min_slot_s)):
            raise SimError(f"uwb tags: min_slot_s must be >= 0, got {min_slot_s}")
        self.noise = noise
        self.n = int(n)
        self.period_s = 1.0 / noise.rate_hz
        self.slot_dt_s = self.period_s / self.n  # between tag k and k + 1
        self.group = max(1, math.ceil(min_slot_s * self.n * noise.rate_hz - 1e-9))
        self._round_s = 0.0
        self._next_round_s = 0.0
        self._k = self.n  # next tag of the round; n = round done
        self._offset_m = np.zeros((self.n, 3))
        self._valid = np.zeros(self.n, dtype=bool)

    def next_slot_s(self) -> float:
        """Time of the next slot (the next round's start when this round is done), s."""
        if self._k >= self.n:
            return self._next_round_s
        return self._round_s + (self._k - self._k % self.group) * self.slot_dt_s

    def due(self, t_s: float) -> list[tuple[int, float, np.ndarray]]:
        """Every valid tag sample due by ``t_s``: ``[(k, slot_s, offset_m (3,)), ...]``."""
        out: list[tuple[int, float, np.ndarray]] = []
        while (slot_s := self.next_slot_s()) <= t_s:
            if self._k >= self.n:
                self._round_s = slot_s
                self._next_round_s = max(slot_s + self.period_s, float(t_s))
                offset, valid = self.noise.sample(np.zeros((self.n, 3)))
                self._offset_m = offset
                self._valid = np.asarray(valid, dtype=bool)
                self._k = 0
                continue
            k = self._k
            self._k += 1
            if self._valid[k]:
                out.append((k, slot_s, self._offset_m[k]))
        return out


# -------------------------------------------------------------------- set-up


@dataclass(frozen=True, eq=False)
class SimSetup:
    """Everything :func:`simulate_setup` needs, as arrays (n agents, E edges).

    start_pos_m (n,2) ENU m; yaw_rad (n,); edges (E,2) int (i senses j); per edge the
    assigned sector: offsets_sector_m (E,4,2) (sector frame), radii_m (E,4), mount_rad
    (E,), beta_rad (E,), radius_m (E,) (the true sector's ρ_s); leaders: agent indices
    that follow ``reference``; v_max_mps (n,) per-agent speed caps (the law's v_max for
    followers); attraction_edges (A,2) with attraction_gain (A,).
    """

    ids: tuple[str, ...]
    start_pos_m: np.ndarray
    yaw_rad: np.ndarray
    edges: np.ndarray
    offsets_sector_m: np.ndarray
    radii_m: np.ndarray
    mount_rad: np.ndarray
    beta_rad: np.ndarray
    radius_m: np.ndarray
    leaders: tuple[int, ...]
    reference: control.Reference
    params: control.ControlParams
    v_max_mps: np.ndarray
    vehicle_tau_s: float
    vehicle_a_max_mps2: float
    noise: Any
    wind: Any
    filter_tau_s: float
    duration_s: float
    control_rate_hz: float
    seed: int
    attraction_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    attraction_gain: np.ndarray = field(default_factory=lambda: np.zeros(0))
    name: str = "custom"
    #: the ``[vehicle]`` config (see :func:`vehicle_model`); None: the first-order model
    #: with vehicle_tau_s and vehicle_a_max_mps2
    vehicle: Any = None

    @property
    def n(self) -> int:
        return len(self.ids)

    def edge_names(self) -> list[str]:
        return [f"{self.ids[i]}>{self.ids[j]}" for i, j in self.edges.tolist()]


def setup_from_scenario(
    scenario: Scenario,
    *,
    duration_s: float | None = None,
    seed: int | None = None,
    leader_v_max_mps: float | None = None,
    allow_bad_start: bool = False,
) -> SimSetup:
    """Arrays for :func:`simulate_setup` from a scenario, per edge from the agents'
    plans (:func:`swarm.plan.plans_for`: the sector assigned at t₀, MATH.md §2). An edge
    whose target starts in no s̃ (possible in a scenario loaded with ``force``) is a
    :class:`swarm.plan.PlanError` naming it, unless ``allow_bad_start`` (``swarm simulate
    --force``) asks for the sector with the nearest axis (reported broken at t = 0).
    ``leader_v_max_mps`` caps the leaders' speed (default: the scenario's
    ``limits.leader_v_max_mps`` if it has one, else ``limits.v_max_mps``).
    """
    n = scenario.n
    edges = scenario.edges_array()
    E = edges.shape[0]
    off = np.zeros((E, 4, 2))
    rad = np.zeros((E, 4))
    mount = np.zeros(E)
    beta = np.zeros(E)
    rho = np.zeros(E)
    for p in plan.plans_for(scenario, allow_bad_start=allow_bad_start):
        for e, out in zip(p.edge_indices, p.out_edges, strict=True):
            off[e] = out.offsets_sector_m
            rad[e] = out.radii_m
            mount[e] = out.mount_rad
            beta[e] = out.sector_beta_rad()
            rho[e] = out.radii_m[0]  # ρ_1 = ρ_s in both constructions
    params = scenario.control_params()
    leaders = tuple(scenario.leader_indices)
    lv = leader_v_max_mps
    if lv is None:
        lv = scenario.limits.leader_v_max_mps
    vmax = np.full(n, params.v_max_mps)
    if lv is not None:
        vmax[list(leaders)] = float(lv)
    att = scenario.attraction
    return SimSetup(
        ids=tuple(scenario.ids),
        start_pos_m=scenario.start_positions_m(),
        yaw_rad=scenario.yaws_rad(),
        edges=edges,
        offsets_sector_m=off,
        radii_m=rad,
        mount_rad=mount,
        beta_rad=beta,
        radius_m=rho,
        leaders=leaders,
        reference=plan.reference_for(scenario.reference),
        params=params,
        v_max_mps=vmax,
        vehicle_tau_s=float(scenario.vehicle.tau_s),
        vehicle_a_max_mps2=float(scenario.vehicle.a_max_mps2),
        noise=scenario.noise,
        wind=scenario.wind,
        filter_tau_s=float(scenario.filter_tau_s),
        duration_s=float(scenario.duration_s if duration_s is None else duration_s),
        control_rate_hz=float(scenario.control_rate_hz),
        seed=int(scenario.seed if seed is None else seed),
        attraction_edges=np.array([(a.source, a.target) for a in att], dtype=np.int64).reshape(
            -1, 2
        ),
        attraction_gain=np.array([a.k for a in att], dtype=np.float64),
        name=str(scenario.name),
        vehicle=scenario.vehicle,
    )


def sim_swarm(
    n: int,
    *,
    spacing_m: float = 4.0,
    row_spacing_m: float = 1.9,
    duration_s: float = 10.0,
    seed: int = 0,
    collision: bool = True,
    noise: Any = None,
    wind: Any = None,
    control_rate_hz: float = 50.0,
    beta_rad: float = math.pi / 2,
    radius_m: float = 8.0,
) -> SimSetup:
    """A synthetic swarm of n agents for benchmarks: a snake through a square grid.

    Agents sit on a grid of ⌈√n⌉ columns, ``spacing_m`` apart along a row and
    ``row_spacing_m`` between rows (default 1.9 m, inside R_c, so collision avoidance
    acts between the rows from the start); agent k senses agent k+1 (a
    chain, which is a stable tree), and the last agent is the leader on the paper's
    cosine reference. Four sectors per UAV at 0°, 90°, 180°, 270°, each edge using the
    one facing its target. Default noise/wind: the paper-noisy values (σ = 0.1 m, 5 %
    dropouts, gusts 4.5 m/s × 0.11).
    """
    if n < 2:
        raise SimError(f"sim_swarm needs n >= 2 agents, got {n}")
    cols = math.ceil(math.sqrt(n))
    pos = np.zeros((n, 2))
    mounts = np.zeros(n - 1)
    for k in range(n):
        row, c = divmod(k, cols)
        col = c if row % 2 == 0 else cols - 1 - c
        pos[k] = (col * spacing_m, row * row_spacing_m)
    for k in range(n - 1):
        d = pos[k + 1] - pos[k]
        mounts[k] = math.atan2(d[1], d[0])
    vp = fov.virtual_points(beta_rad, radius_m)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1).astype(np.int64)
    params = control.ControlParams(collision=collision)
    return SimSetup(
        ids=tuple(f"a{k}" for k in range(n)),
        start_pos_m=pos,
        yaw_rad=np.zeros(n),
        edges=edges,
        offsets_sector_m=np.broadcast_to(vp.offsets_m, (n - 1, 4, 2)).copy(),
        radii_m=np.broadcast_to(vp.radii_m, (n - 1, 4)).copy(),
        mount_rad=mounts,
        beta_rad=np.full(n - 1, beta_rad),
        radius_m=np.full(n - 1, radius_m),
        leaders=(n - 1,),
        reference=control.Reference.cosine(),
        params=params,
        v_max_mps=np.full(n, params.v_max_mps),
        vehicle_tau_s=0.3,
        vehicle_a_max_mps2=4.0,
        noise=noise if noise is not None else NoiseParams(50.0, 0.1, 0.05),
        wind=wind if wind is not None else WindParams(4.5, (0.0, 0.0), 0.11, 3.0),
        filter_tau_s=0.2,
        duration_s=duration_s,
        control_rate_hz=control_rate_hz,
        seed=seed,
        name=f"synthetic-{n}",
    )


# -------------------------------------------------------------------- result


@dataclass(frozen=True)
class SimEvent:
    """Something that started at t_s: kind, the agent concerned, a human-readable detail.

    kinds: "link_broken" (target left s̃ — detail says if it also left the true sector),
    "sector_lost" (target left the true sector: i cannot see j),
    "collision_radius" (pair closer than R_c), "collision" (pair closer than r_h),
    "clamp" (a barrier clamp engaged), "saturation" (speed or accel limit engaged).
    """

    t_s: float
    kind: str
    agent: str
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "kind": self.kind, "agent": self.agent, "detail": self.detail}


@dataclass(frozen=True, eq=False)
class SimResult:
    """Time series and events of one run (T samples at the control rate, n agents, E edges).

    t_s (T,); pos_m (T,n,2) true positions; vel_mps (T,n,2) true velocities; cmd_mps
    (T,n,2) saturated commands; est_pos_m (T,n,2) filtered positions; margins_m (T,E,4)
    on true positions (positive = safe side); inside_sector / inside_approx (T,E) bool
    on true positions; energy (T,E) Σ_q V^q as the law saw it; clamped (T,E) bool;
    min_distance_m (T,) smallest pairwise true distance (see EXACT_MIN_DISTANCE_N);
    events (coalesced). ids and edge names identify rows.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    cmd_mps: np.ndarray
    est_pos_m: np.ndarray
    margins_m: np.ndarray
    inside_sector: np.ndarray
    inside_approx: np.ndarray
    energy: np.ndarray
    clamped: np.ndarray
    min_distance_series_m: np.ndarray
    events: list[SimEvent]
    ids: tuple[str, ...]
    edge_names: tuple[str, ...]
    name: str = ""
    seed: int = 0

    # -- verdict ---------------------------------------------------------------------

    @property
    def links_held(self) -> np.ndarray:
        """(E,) bool: the target stayed inside s̃ (so inside the true sector) throughout."""
        return np.all(self.inside_approx, axis=0)

    @property
    def sectors_held(self) -> np.ndarray:
        """(E,) bool: the target stayed inside the true sector throughout."""
        return np.all(self.inside_sector, axis=0)

    @property
    def all_links_held(self) -> bool:
        return bool(np.all(self.links_held))

    @property
    def min_margin_m(self) -> float:
        """Smallest margin over time, edges and the four constraints (m; < 0: s̃ left)."""
        return float(np.min(self.margins_m)) if self.margins_m.size else math.inf

    @property
    def min_distance_m(self) -> float:
        """Smallest pairwise distance over the run (m)."""
        return (
            float(np.min(self.min_distance_series_m))
            if self.min_distance_series_m.size
            else math.inf
        )

    @property
    def max_speed_mps(self) -> float:
        """Largest commanded speed over the run (m/s)."""
        c = self.cmd_mps
        return float(np.sqrt(np.max(c[..., 0] ** 2 + c[..., 1] ** 2))) if c.size else 0.0

    @property
    def max_ground_speed_mps(self) -> float:
        """Largest true vehicle speed (command response plus wind) over the run (m/s)."""
        v = self.vel_mps
        return float(np.sqrt(np.max(v[..., 0] ** 2 + v[..., 1] ** 2))) if v.size else 0.0

    @property
    def max_energy(self) -> float:
        """Largest barrier energy Σ_q V^q the law saw (finite: no blow-up)."""
        return float(np.max(self.energy)) if self.energy.size else 0.0

    @property
    def clamp_steps(self) -> int:
        """Number of (step, edge) samples in which a barrier clamp was engaged."""
        return int(np.count_nonzero(self.clamped))

    @property
    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.pos_m)) and np.all(np.isfinite(self.cmd_mps)))

    def events_of(self, kind: str) -> list[SimEvent]:
        return [e for e in self.events if e.kind == kind]

    def summary(self) -> dict[str, Any]:
        """A JSON-able verdict (min_distance_m is None when no pair came within R_c in a
        swarm too large for the exact all-pairs minimum)."""
        md = self.min_distance_m
        return {
            "scenario": self.name,
            "seed": self.seed,
            "duration_s": float(self.t_s[-1]) if self.t_s.size else 0.0,
            "links_held": {
                n: bool(h) for n, h in zip(self.edge_names, self.links_held, strict=True)
            },
            "all_links_held": self.all_links_held,
            "min_margin_m": self.min_margin_m,
            "min_distance_m": md if math.isfinite(md) else None,
            "max_speed_mps": self.max_speed_mps,
            "max_ground_speed_mps": self.max_ground_speed_mps,
            "max_energy": self.max_energy,
            "clamp_steps": self.clamp_steps,
            "finite": self.finite,
            "events": [e.as_dict() for e in self.events],
        }


# ------------------------------------------------------------------ simulate


def _candidate_pairs(
    pos: np.ndarray, est: np.ndarray, r_c_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One grid search serving both the law (estimates) and the truth (true positions).

    With δ = max_i ‖est_i − pos_i‖, any pair closer than R_c in the estimates is closer
    than R_c + 2δ in truth (triangle inequality), so the pairs found on the true
    positions with radius R_c + 2δ are complete candidates for both.
    Returns (candidates (C,2), true pairs within R_c (P,2), their true distances (P,)).
    """
    dd = est - pos
    delta = float(np.sqrt(np.max(dd[:, 0] * dd[:, 0] + dd[:, 1] * dd[:, 1]))) if len(pos) else 0.0
    cand, cdist = control.grid_pairs(pos, r_c_m + 2.0 * delta + 1e-9)
    near = cdist < r_c_m
    return cand, cand[near], cdist[near]


def _min_distance(pos: np.ndarray, pdist: np.ndarray, iu: np.ndarray | None) -> float:
    """Smallest pairwise distance: exact for small swarms, from the grid pairs otherwise."""
    if iu is not None:
        d = pos[iu[0]] - pos[iu[1]]
        return float(np.sqrt(np.min(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])))
    return float(pdist.min()) if pdist.size else math.inf


class _Coalescer:
    """Turns a boolean condition per item into events at its rising edges.

    A condition that comes back within ``holdoff`` steps of ending belongs to the same
    episode and gives no new event (a barrier or limiter that flickers on and off from
    one step to the next would otherwise flood the list); the time series keep every step.
    """

    def __init__(self, size: int, holdoff: int) -> None:
        self.active = np.zeros(size, dtype=bool)
        self.last_on = np.full(size, -(10**9), dtype=np.int64)
        self.holdoff = holdoff

    def rising(self, cond: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(new episodes, items whose condition ended at this step)."""
        rise = cond & ~self.active
        fall = np.flatnonzero(~cond & self.active)
        new = np.flatnonzero(rise & (step - self.last_on > self.holdoff))
        self.last_on[cond] = step
        self.active = cond.copy()
        return new, fall


class _PairCoalescer:
    """Rising edges of a condition on agent pairs (sparse: keys i·n + j), same hold-off."""

    def __init__(self, n: int, holdoff: int) -> None:
        self.n = n
        self.active = np.zeros(0, dtype=np.int64)
        self.last_on: dict[int, int] = {}
        self.holdoff = holdoff

    def rising(self, pairs: np.ndarray, step: int) -> list[int]:
        keys = pairs[:, 0] * self.n + pairs[:, 1]
        new = np.setdiff1d(keys, self.active, assume_unique=True).tolist()
        out = [k for k in new if step - self.last_on.get(k, -(10**9)) > self.holdoff]
        for k in keys.tolist():
            self.last_on[k] = step
        self.active = keys
        return out


def simulate(
    scenario: Scenario,
    *,
    duration_s: float | None = None,
    seed: int | None = None,
    leader_v_max_mps: float | None = None,
    allow_bad_start: bool = False,
) -> SimResult:
    """Simulate a scenario (see :func:`setup_from_scenario`)."""
    return simulate_setup(
        setup_from_scenario(
            scenario, duration_s=duration_s, seed=seed, leader_v_max_mps=leader_v_max_mps,
            allow_bad_start=allow_bad_start,
        )
    )


@dataclass(frozen=True, eq=False)
class _EdgeGeom:
    """Each edge's sector in the world frame (yaw held fixed, as in the paper), E edges:
    src, dst (E,) agent indices; off_w (E,4,2) offsets R(θ)o_q (m); rad (E,4) radii;
    cos_t, sin_t (E,) the sector axis; cos_half (E,) cos(β/2); rho_s (E,) ρ_s (m)."""

    edges: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    off_w: np.ndarray
    rad: np.ndarray
    cos_t: np.ndarray
    sin_t: np.ndarray
    cos_half: np.ndarray
    rho_s: np.ndarray

    @classmethod
    def of(cls, setup: SimSetup) -> _EdgeGeom:
        edges = np.asarray(setup.edges, dtype=np.int64).reshape(-1, 2)
        src, dst = edges[:, 0], edges[:, 1]
        theta = setup.yaw_rad[src] + setup.mount_rad
        c, s = np.cos(theta), np.sin(theta)
        o = setup.offsets_sector_m
        off_w = np.empty_like(o)
        off_w[..., 0] = c[:, None] * o[..., 0] - s[:, None] * o[..., 1]
        off_w[..., 1] = s[:, None] * o[..., 0] + c[:, None] * o[..., 1]
        rad = np.ascontiguousarray(setup.radii_m, dtype=np.float64)
        return cls(edges, src, dst, off_w, rad, c, s, np.cos(setup.beta_rad / 2.0),
                   setup.radius_m)

    def truth(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """On true positions pos (n,2): (margins (E,4), inside the sector (E,), inside s̃
        (E,), the target's distance (E,) m)."""
        src, dst = self.src, self.dst
        diff = (pos[src][:, None, :] + self.off_w) - pos[dst][:, None, :]
        d = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])
        marg = d - self.rad
        marg[:, 0] = -marg[:, 0]
        r = pos[dst] - pos[src]
        dist = np.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1])
        ins = (dist <= self.rho_s) & ((r[:, 0] * self.cos_t + r[:, 1] * self.sin_t)
                                      >= dist * self.cos_half)
        ina = np.all(marg >= 0.0, axis=1)
        return marg, ins, ina, dist


class _Law:
    """The law as every agent runs it on its estimates, with the saturation: the leaders'
    reference, the look-ahead, the vectorised law, the speed and change limits (with the
    largest cap, then each agent's own v_max)."""

    def __init__(self, setup: SimSetup, geom: _EdgeGeom) -> None:
        n = setup.n
        params = setup.params
        self.setup = setup
        self.geom = geom
        self.params = params
        self.leaders = np.array(setup.leaders, dtype=np.int64).tolist()
        self.vmax = np.asarray(setup.v_max_mps, dtype=np.float64)
        self.att_e = setup.attraction_edges if setup.attraction_edges.size else None
        self.att_g = setup.attraction_gain if setup.attraction_edges.size else None
        vmax_all = float(self.vmax.max()) if n else params.v_max_mps
        self.sat_params = (
            params
            if vmax_all == params.v_max_mps
            else control.ControlParams(**{**params.__dict__, "v_max_mps": vmax_all})
        )
        self.per_agent_cap = bool(np.any(self.vmax != vmax_all))
        self.u_prev = np.zeros((n, 2))
        self.u_ref = np.zeros((n, 2))

    def command(
        self, t: float, est: np.ndarray, vel_est: np.ndarray, cand: np.ndarray, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, control.SwarmTerms]:
        """(u (n,2) saturated, speed-limited (n,), accel-limited (n,), the law's terms) at
        time t on the estimates est (n,2) with velocities vel_est (n,2); cand: the
        collision candidate pairs."""
        params = self.params
        for i in self.leaders:
            self.u_ref[i] = self.setup.reference.velocity_xy(t, est[i, 0], est[i, 1])
        # the law's look-ahead (ControlParams.predict_s): on x̂ = x + T_p·v̂
        law_pos = est + params.predict_s * vel_est if params.predict_s > 0 else est
        g = self.geom
        terms = control.swarm_command_detail(
            law_pos,
            g.edges,
            g.off_w,
            g.rad,
            params,
            u_ref_mps=self.u_ref,
            attraction_edges=self.att_e,
            attraction_gain=self.att_g,
            pairs=cand,
            check=False,
        )
        u, sp_lim, ac_lim = control.saturate_flags(terms.u_mps, self.u_prev, dt_s, self.sat_params)
        if self.per_agent_cap:
            vmax = self.vmax
            nrm = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
            over = nrm > vmax
            if np.any(over):
                u[over] *= (vmax[over] / nrm[over])[:, None]
                sp_lim = sp_lim | over
        self.u_prev = u
        return u, sp_lim, ac_lim, terms


class _Events:
    """The run's events: rising edges of each condition, coalesced (see _Coalescer)."""

    def __init__(self, setup: SimSetup, geom: _EdgeGeom, dt_s: float) -> None:
        n = setup.n
        E = geom.edges.shape[0]
        hold = max(1, round(EVENT_HOLDOFF_S / dt_s))
        self.n = n
        self.ids = setup.ids
        self.names = setup.edge_names()
        self.src = geom.src
        self.r_h_m = setup.params.r_h_m
        self.link = _Coalescer(E, hold)
        self.sector = _Coalescer(E, hold)
        self.clamp = _Coalescer(E, hold)
        self.speed = _Coalescer(n, hold)
        self.accel = _Coalescer(n, hold)
        self.coll_soft = _PairCoalescer(n, hold)
        self.coll_hard = _PairCoalescer(n, hold)
        self.events: list[SimEvent] = []

    def links(  # noqa: PLR0917 - private, one call site
        self, k: int, t: float, marg: np.ndarray, ins: np.ndarray, ina: np.ndarray,
        dist: np.ndarray, clamped: np.ndarray,
    ) -> None:
        """Link, sector and clamp events of step k (time t)."""
        ids, names, src, events = self.ids, self.names, self.src, self.events
        rise, _ = self.link.rising(~ina, k)
        for e in rise.tolist():
            q = int(np.argmin(marg[e]))
            also = "" if ins[e] else "; also outside the true sector"
            events.append(
                SimEvent(
                    float(t), "link_broken", ids[src[e]],
                    f"{names[e]}: target left s̃ (q{q + 1} margin {marg[e, q]:.3f} m){also}",
                )
            )  # fmt: skip
        rise, _ = self.sector.rising(~ins, k)
        for e in rise.tolist():
            events.append(
                SimEvent(
                    float(t), "sector_lost", ids[src[e]],
                    f"{names[e]}: target outside the true sector (distance {dist[e]:.2f} m)",
                )
            )  # fmt: skip
        rise, _ = self.clamp.rising(clamped, k)
        for e in rise.tolist():
            events.append(SimEvent(float(t), "clamp", ids[src[e]], f"{names[e]}: barrier clamp"))

    def agents(  # noqa: PLR0917 - private, one call site
        self, k: int, t: float, sp_lim: np.ndarray, ac_lim: np.ndarray, pairs: np.ndarray,
        pdist: np.ndarray, pos: np.ndarray,
    ) -> None:
        """Saturation and collision events of step k (time t); pairs (P,2) within R_c on
        the true positions pos, at distances pdist."""
        ids, events, n = self.ids, self.events, self.n
        for name, coal, flag in (("speed", self.speed, sp_lim), ("accel", self.accel, ac_lim)):
            rise, _ = coal.rising(flag, k)
            for i in rise.tolist():
                events.append(SimEvent(float(t), "saturation", ids[i], f"{name} limit"))
        if pairs.shape[0] or self.coll_soft.active.size:
            for key in self.coll_soft.rising(pairs, k):
                a, b = divmod(key, n)
                dd = float(np.hypot(*(pos[a] - pos[b])))
                events.append(
                    SimEvent(
                        float(t), "collision_radius", ids[a], f"{ids[a]}-{ids[b]} at {dd:.2f} m"
                    )
                )
            hard = pairs[pdist < self.r_h_m] if pairs.shape[0] else pairs
            for key in self.coll_hard.rising(hard, k):
                a, b = divmod(key, n)
                dd = float(np.hypot(*(pos[a] - pos[b])))
                events.append(
                    SimEvent(
                        float(t), "collision", ids[a], f"{ids[a]}-{ids[b]} at {dd:.2f} m < r_h"
                    )
                )


class _Series:
    """The per-step time series of a run of T steps (n agents, E edges)."""

    def __init__(self, T: int, n: int, E: int, dt_s: float) -> None:
        self.t = np.arange(T) * dt_s
        self.pos = np.empty((T, n, 2))
        self.vel = np.empty((T, n, 2))
        self.cmd = np.empty((T, n, 2))
        self.est = np.empty((T, n, 2))
        self.marg = np.empty((T, E, 4))
        self.ins = np.empty((T, E), dtype=bool)
        self.ina = np.empty((T, E), dtype=bool)
        self.energy = np.empty((T, E))
        self.clamped = np.empty((T, E), dtype=bool)
        self.min_dist = np.empty(T)

    def result(self, setup: SimSetup, events: _Events) -> SimResult:
        return SimResult(
            t_s=self.t,
            pos_m=self.pos,
            vel_mps=self.vel,
            cmd_mps=self.cmd,
            est_pos_m=self.est,
            margins_m=self.marg,
            inside_sector=self.ins,
            inside_approx=self.ina,
            energy=self.energy,
            clamped=self.clamped,
            min_distance_series_m=self.min_dist,
            events=events.events,
            ids=tuple(setup.ids),
            edge_names=tuple(events.names),
            name=setup.name,
            seed=setup.seed,
        )


def simulate_setup(setup: SimSetup) -> SimResult:
    """Run the batch simulation described by ``setup``; deterministic for setup.seed.

    Per control tick (dt = 1/control_rate): the UWB samples due since the last tick
    feed the EMA filters (dropouts skipped; every agent gets one valid sample at t = 0);
    the law runs on the filtered positions (predicted ``params.predict_s`` ahead with the
    filters' velocity estimates, as the agent does); commands are saturated per agent (speed cap
    v_max_mps[i], change a_max·dt); link margins, sector membership and distances are
    evaluated on the true positions; then the vehicles advance with wind. A collision
    barrier clamp (a pair inside r_h as the law saw it) shows up as a "collision" event
    on the true distance.
    """
    n = setup.n
    params = setup.params
    if setup.control_rate_hz <= 0 or setup.duration_s <= 0:
        raise SimError(
            f"{setup.name}: control_rate_hz and duration_s must be > 0, got "
            f"{setup.control_rate_hz}, {setup.duration_s}"
        )
    rng = np.random.default_rng(setup.seed)
    wind = WindModel(setup.wind, rng)
    uwb = UwbNoise(setup.noise, rng)
    filt = control.EmaFilter(setup.filter_tau_s)

    dt_ns = round(1e9 / setup.control_rate_hz)
    dt_s = dt_ns * 1e-9
    uwb_ns = round(1e9 / uwb.rate_hz)
    steps = round(setup.duration_s / dt_s)
    geom = _EdgeGeom.of(setup)
    law = _Law(setup, geom)
    events = _Events(setup, geom, dt_s)
    out = _Series(steps + 1, n, geom.edges.shape[0], dt_s)
    pos = np.array(setup.start_pos_m, dtype=np.float64)
    vel = np.zeros((n, 2))
    vehicles = (
        FirstOrderVehicle(setup.vehicle_tau_s, setup.vehicle_a_max_mps2)
        if setup.vehicle is None
        else vehicle_model(setup.vehicle, n, 2)
    )
    iu = np.triu_indices(n, 1) if 2 <= n <= EXACT_MIN_DISTANCE_N else None
    next_uwb_ns = 0
    for k in range(steps + 1):
        t_ns = k * dt_ns
        t = out.t[k]
        # --- sensing: UWB samples due by now feed the filters
        while next_uwb_ns <= t_ns:
            z, valid = uwb.sample(pos)
            if next_uwb_ns == 0:
                z = np.where(valid[:, None], z, pos)  # a first fix for everyone
                valid = np.ones(n, dtype=bool)
            est = filt.update(z, next_uwb_ns, valid)
            next_uwb_ns += uwb_ns
        # --- control on the estimates, then the truth: link geometry and distances
        cand, pairs, pdist = _candidate_pairs(pos, est, params.r_c_m)
        u, sp_lim, ac_lim, terms = law.command(t, est, filt.vel_mps, cand, dt_s)
        marg, ins, ina, dist = geom.truth(pos)
        out.pos[k] = pos
        out.vel[k] = vel
        out.cmd[k] = u
        out.est[k] = est
        out.marg[k] = marg
        out.ins[k] = ins
        out.ina[k] = ina
        out.energy[k] = terms.energy
        out.clamped[k] = terms.clamped
        out.min_dist[k] = _min_distance(pos, pdist, iu)
        # --- events (rising edges only)
        events.links(k, t, marg, ins, ina, dist, terms.clamped)
        events.agents(k, t, sp_lim, ac_lim, pairs, pdist, pos)
        # --- physics
        if k < steps:
            dist_w = wind.disturbance_mps(float(t), n)
            pos, vel = vehicles.step(pos, vel, u, dist_w, t_s=float(t), dt_s=dt_s)
    return out.result(setup, events)


def edge_table(result: SimResult) -> Sequence[tuple[str, bool, float]]:
    """(edge name, held, smallest margin in m) per edge, for printing."""
    mins = result.margins_m.min(axis=(0, 2)) if result.margins_m.size else np.zeros(0)
    return [
        (nm, bool(h), float(m))
        for nm, h, m in zip(result.edge_names, result.links_held, mins, strict=True)
    ]
