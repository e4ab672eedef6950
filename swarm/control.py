"""FOV barrier potentials, collision avoidance, references, saturation and filtering.

The control law of MATH.md §3 (the paper's eq. ext_dyn:1), in the world ENU frame,
metres and seconds. For every sensing edge i→j and each of the four virtual points
q of the sector of i that holds j (x_i^q = x_i + R(θ) o_q, θ = ψ_i + θ̄_k):

    s_q   = d_q² − ρ_q²,                 d_q = ‖x_i^q − x_j‖
    V^q   = 1 / s_q²
    ∇V^q  = −4 (x_i^q − x_j) / s_q³      (∂x_i^q/∂x_i = I)

with the sign-safe clamp s_1 ← min(s_1, −ε_1), s_α ← max(s_α, ε_α), ε_q = eps_frac·ρ_q²
(q = 1 keeps j inside its disk, α = 2, 3, 4 keep j outside theirs; without the clamp the
gradient points the wrong way once a sample has crossed a boundary). Collision
avoidance for every pair closer than R_c, with s = d²:

    V_c      = k_c (R_c² − s)² / (s − r_h²)
    ∂V_c/∂s  = −k_c (R_c² − s)(s + R_c² − 2 r_h²) / (s − r_h²)²
    ∇_{x_i} V_c = 2 (x_i − x_j) ∂V_c/∂s

with the same kind of guard: s ← max(s, r_h² + eps_frac·r_h²), so that a sample inside
the hard radius r_h gets the strongest push apart instead of none (MATH.md leaves V_c
undefined there). The command of agent i is

    u_i = −k_fov Σ_{j∈N_i⁺} Σ_q ∇V^q − Σ_{‖x_i−x_j‖<R_c} ∇_{x_i} V_c
          + Σ_attraction k (x_j − x_i) + u_ref,i

then saturated: ‖u‖ ≤ v_max, and ‖u − u_prev‖ ≤ a_max·dt.

Entry points:
- :func:`agent_command` — one agent (numpy arrays in, like the daemon's inputs);
- :func:`swarm_command` — every agent at once, vectorised (the simulator);
- :class:`AgentController` — the one stateful per-agent step (filter, law, saturation,
  hold/idle) used by the daemon and by ``swarm replay --verify``.

The two command functions evaluate the same floating-point expressions per term (the
per-agent path in plain Python floats, which is several times faster than numpy on
arrays of 4 points); they agree to ~1e-15 relative, the remaining difference being the
order in which collision terms are summed.

Pure: numpy and the standard library only; no clocks, no I/O; time is an argument.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np

from swarm.errors import SwarmError

__all__ = [
    "AgentController",
    "ControlError",
    "ControlParams",
    "EmaFilter",
    "FovGradient",
    "OutEdge",
    "Reference",
    "StepResult",
    "SwarmTerms",
    "agent_command",
    "collision_terms",
    "constant_velocity",
    "cosine_velocity",
    "fov_gradient",
    "fov_potential",
    "grid_pairs",
    "saturate",
    "saturate_flags",
    "swarm_command",
    "swarm_command_detail",
    "waypoint_velocity",
]

#: The acceleration limiter never allows more change than a_max·MAX_LIMITER_DT_S in one
#: step: after a long gap between samples the previous output is stale and a large jump
#: would be a velocity step, not a ramp.
MAX_LIMITER_DT_S = 0.5


class ControlError(SwarmError, ValueError):
    """Bad input to the control law; the message names the argument and what is wrong."""


# ------------------------------------------------------------------ parameters


@dataclass(frozen=True)
class ControlParams:
    """Gains and limits of the control law (MATH.md §3 defaults).

    k_fov: FOV barrier gain; eps_frac: clamp ε_q = eps_frac·ρ_q²; collision: avoidance on;
    k_c, r_c_m, r_h_m: collision gain, soft and hard radius (m); v_max_mps: speed cap;
    a_max_mps2: the command may change by at most a_max·dt per step. predict_s: the law's
    look-ahead T_p, s (MATH.md §3 "Loop lag"): the potentials are evaluated at the
    configuration predicted T_p ahead, x̂ = x + T_p·v̂ for the agent and each neighbour
    (v̂ their velocity estimates); 0 is the paper's law.
    """

    k_fov: float = 3.0
    eps_frac: float = 0.02
    collision: bool = True
    k_c: float = 0.05
    r_c_m: float = 2.0
    r_h_m: float = 0.6
    v_max_mps: float = 3.0
    a_max_mps2: float = 3.0
    predict_s: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.predict_s, int | float) and math.isfinite(self.predict_s)
                and 0.0 <= self.predict_s <= 5.0):
            raise ControlError(
                f"ControlParams.predict_s must be a number in [0, 5] s, got {self.predict_s!r}")
        for name in ("k_fov", "v_max_mps", "a_max_mps2", "r_c_m", "r_h_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ControlError(f"ControlParams.{name} must be a finite number > 0, got {v!r}")
        if not (0.0 < self.eps_frac < 1.0):
            raise ControlError(f"ControlParams.eps_frac must be in (0, 1), got {self.eps_frac!r}")
        if not (math.isfinite(self.k_c) and self.k_c >= 0.0):
            raise ControlError(f"ControlParams.k_c must be a finite number >= 0, got {self.k_c!r}")
        if self.r_h_m >= self.r_c_m:
            raise ControlError(
                f"ControlParams.r_h_m ({self.r_h_m}) must be smaller than r_c_m ({self.r_c_m})"
            )


# --------------------------------------------------------------- shape checks


def _arr(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as float64 with the given shape (None = any length); ControlError otherwise."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
    ):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        if a.ndim >= 1 and a.shape[-1] == 3 and len(shape) >= 1 and shape[-1] == 2:
            raise ControlError(
                f"{name}: 3-D positions are not supported (planar flight), got shape {a.shape}"
            )
        raise ControlError(f"{name}: expected shape {want}, got {a.shape}")
    if not _all_finite(a):
        raise ControlError(f"{name}: contains non-finite values")
    return a


def _all_finite(a: np.ndarray) -> bool:
    # np.isfinite(a).all() costs ~1 µs even for 2 elements; a plain loop is faster up to ~64.
    if a.size <= 64:
        return all(map(math.isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())


# -------------------------------------------------------------- FOV barriers


class FovGradient(NamedTuple):
    """Barrier terms of k edges: grad_m (k,4,2) = ∇_{x_i^q} V^q (clamped), energy (k,4) = V^q,
    clamped (k,4) bool (the clamp replaced s_q), s_m2 (k,4) the raw s_q = d_q² − ρ_q² (m²)."""

    grad_m: np.ndarray
    energy: np.ndarray
    clamped: np.ndarray
    s_m2: np.ndarray


def _fov_terms(
    diff: np.ndarray, radii: np.ndarray, eps_frac: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised barrier terms. diff (...,4,2) = x_i^q − x_j; radii (...,4).

    Returns (coef, s_clamped, s_raw, clamped, d2): ∇V^q = −coef·diff with coef = 4/s³.
    The expressions are written out term by term so that the plain-float path computes
    bit-identical values.
    """
    dx = diff[..., 0]
    dy = diff[..., 1]
    d2 = dx * dx + dy * dy
    r2 = radii * radii
    s_raw = d2 - r2
    eps = eps_frac * r2
    s = s_raw.copy()
    s1 = s[..., 0]
    np.minimum(s1, -eps[..., 0], out=s1)
    sa = s[..., 1:]
    np.maximum(sa, eps[..., 1:], out=sa)
    clamped = s != s_raw
    coef = 4.0 / (s * s * s)
    return coef, s, s_raw, clamped, d2


def fov_gradient(
    pos_i_m: object,
    pos_j_m: object,
    offsets_world_m: object,
    radii_m: object,
    eps_frac: float = 0.02,
) -> FovGradient:
    """Gradients ∇_{x_i^q} V^q of the four barriers of each of k edges of agent i.

    pos_i_m (2,) ENU m; pos_j_m (k,2) the targets; offsets_world_m (k,4,2) the virtual
    point offsets R(θ)o_q already rotated into ENU; radii_m (k,4) ρ_q. The sensing agent's
    command is −k_fov Σ grad. Because x_i^q = x_i + const, this is also ∂V^q/∂x_i.
    """
    pi = _arr("pos_i_m", pos_i_m, (2,))
    pj = _arr("pos_j_m", pos_j_m, (None, 2))
    k = pj.shape[0]
    off = _arr("offsets_world_m", offsets_world_m, (k, 4, 2))
    rad = _arr("radii_m", radii_m, (k, 4))
    diff = (pi + off) - pj[:, None, :]
    coef, s, s_raw, clamped, _ = _fov_terms(diff, rad, eps_frac)
    grad = -coef[..., None] * diff
    return FovGradient(grad, 1.0 / (s * s), clamped, s_raw)


def fov_potential(
    pos_i_m: object,
    pos_j_m: object,
    offsets_world_m: object,
    radii_m: object,
    eps_frac: float = 0.02,
) -> np.ndarray:
    """V^q = 1/s_q² (clamped s) per edge and point, (k,4); for tests and energy read-outs."""
    return fov_gradient(pos_i_m, pos_j_m, offsets_world_m, radii_m, eps_frac).energy


# ---------------------------------------------------------- collision avoidance


def _coll_coef(s: np.ndarray, params: ControlParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For squared distances s (< R_c²): (2·∂V_c/∂s, V_c, clamped) with the r_h guard."""
    rc2 = params.r_c_m * params.r_c_m
    rh2 = params.r_h_m * params.r_h_m
    floor = rh2 + params.eps_frac * rh2
    sc = np.maximum(s, floor)
    a = rc2 - sc
    b = sc - rh2
    dvds = -params.k_c * a * (sc + rc2 - 2.0 * rh2) / (b * b)
    return 2.0 * dvds, params.k_c * a * a / b, s < floor


def collision_terms(
    diff_m: object, params: ControlParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Collision terms of P pairs; diff_m (P,2) = x_i − x_j (ENU m).

    Returns (grad (P,2) = ∇_{x_i} V_c, energy (P,) = V_c, clamped (P,) bool). Pairs at
    or beyond R_c contribute exactly zero. For the partner, ∇_{x_j} V_c = −grad.
    """
    d = _arr("diff_m", diff_m, (None, 2))
    dx = d[:, 0]
    dy = d[:, 1]
    s = dx * dx + dy * dy
    rc2 = params.r_c_m * params.r_c_m
    near = s < rc2
    grad = np.zeros_like(d)
    energy = np.zeros(d.shape[0])
    clamped = np.zeros(d.shape[0], dtype=bool)
    if np.any(near):
        c2, v, cl = _coll_coef(s[near], params)
        grad[near, 0] = c2 * dx[near]
        grad[near, 1] = c2 * dy[near]
        energy[near] = v
        clamped[near] = cl
    return grad, energy, clamped


# --------------------------------------------------------------- spatial grid


def grid_pairs(pos_m: object, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """All pairs closer than ``radius_m``, found with a uniform grid (cell = radius_m).

    pos_m (n,2) ENU m. Returns (pairs (P,2) int64 with i < j, sorted lexicographically,
    dist_m (P,)). Cost O(n log n + P) (a sort of the cell keys and a search per point
    and neighbour cell); no n×n matrix is formed.
    """
    p = np.asarray(pos_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ControlError(f"pos_m: expected shape (n, 2), got {p.shape}")
    if not (radius_m > 0 and math.isfinite(radius_m)):
        raise ControlError(f"radius_m must be a finite number > 0, got {radius_m!r}")
    n = p.shape[0]
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    if n < 2:
        return empty
    if not np.all(np.isfinite(p)):
        raise ControlError("pos_m: contains non-finite values")
    cell = np.floor(p / radius_m).astype(np.int64)
    cell -= cell.min(axis=0)
    width = int(cell[:, 1].max()) + 3  # room for the y neighbours -1..+1 without wrap
    if (int(cell[:, 0].max()) + 3) * width > 2**62:
        raise ControlError("pos_m: the swarm spans too many grid cells for the pair finder")
    key = (cell[:, 0] + 1) * width + (cell[:, 1] + 1)
    order = np.argsort(key, kind="stable")
    skey = key[order]
    # Neighbour cells in one half plane (plus the own cell): each unordered pair once.
    # All five offsets are searched in one call: rows of q are (own, +x−y, +x, +x+y, +y).
    shift = np.array([0, width - 1, width, width + 1, 1], dtype=np.int64)
    q = (skey[None, :] + shift[:, None]).ravel()
    lo = np.searchsorted(skey, q, side="left")
    hi = np.searchsorted(skey, q, side="right")
    lo[:n] = np.arange(1, n + 1)  # own cell: later members only
    cnt = hi - lo
    total = int(cnt.sum())
    if total == 0:
        return empty
    a = np.repeat(np.tile(np.arange(n), 5), cnt)
    b = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(total)
    ia = order[a]
    ib = order[b]
    d = p[ia] - p[ib]
    d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    keep = np.flatnonzero(d2 < radius_m * radius_m)
    ia = ia[keep]
    ib = ib[keep]
    d2 = d2[keep]
    lo_i = np.minimum(ia, ib)
    hi_i = np.maximum(ia, ib)
    srt = np.argsort(lo_i * n + hi_i)
    pairs = np.stack([lo_i[srt], hi_i[srt]], axis=1)
    return pairs, np.sqrt(d2[srt])


# ---------------------------------------------------------------- references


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


# ------------------------------------------------------------- saturation


def saturate_flags(
    u_mps: object, u_prev_mps: object, dt_s: float, params: ControlParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Saturate commands (...,2): speed first (‖u‖ ≤ v_max), then change (‖u − u_prev‖ ≤ a_max·dt).

    Returns (u_sat, speed_limited (...) bool, accel_limited (...) bool). If u_prev obeys
    the speed cap the result does too (it lies on the segment from u_prev to the
    speed-capped u). A non-finite u is treated as zero (and flagged as speed-limited).
    """
    u = np.array(u_mps, dtype=np.float64)
    up = np.asarray(u_prev_mps, dtype=np.float64)
    if u.shape[-1:] != (2,) or up.shape != u.shape:
        raise ControlError(f"u_mps {u.shape} and u_prev_mps {up.shape} must both be (..., 2)")
    bad = ~np.all(np.isfinite(u), axis=-1)
    u[bad] = 0.0
    nrm = np.sqrt(u[..., 0] * u[..., 0] + u[..., 1] * u[..., 1])
    vmax = params.v_max_mps
    over = nrm > vmax
    if np.any(over):
        u[over] *= (vmax / nrm[over])[..., None]
    step = params.a_max_mps2 * min(max(float(dt_s), 0.0), MAX_LIMITER_DT_S)
    d = u - up
    dn = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    acc = dn > step
    if np.any(acc):
        u[acc] = up[acc] + d[acc] * (step / dn[acc])[..., None]
    return u, over | bad, acc


def saturate(u_mps: object, u_prev_mps: object, dt_s: float, params: ControlParams) -> np.ndarray:
    """Saturated commands (...,2); see :func:`saturate_flags`."""
    return saturate_flags(u_mps, u_prev_mps, dt_s, params)[0]


def _saturate_xy(  # noqa: PLR0917 - private fast path
    ux: float, uy: float, upx: float, upy: float, dt_s: float, params: ControlParams
) -> tuple[float, float, bool]:
    """Plain-float :func:`saturate_flags` for one agent; returns (ux, uy, limited)."""
    limited = False
    if not (math.isfinite(ux) and math.isfinite(uy)):
        ux = uy = 0.0
        limited = True
    nrm = math.sqrt(ux * ux + uy * uy)
    vmax = params.v_max_mps
    if nrm > vmax:
        f = vmax / nrm
        ux *= f
        uy *= f
        limited = True
    step = params.a_max_mps2 * min(max(dt_s, 0.0), MAX_LIMITER_DT_S)
    dx = ux - upx
    dy = uy - upy
    dn = math.sqrt(dx * dx + dy * dy)
    if dn > step:
        f = step / dn
        ux = upx + dx * f
        uy = upy + dy * f
        limited = True
    return ux, uy, limited


# ----------------------------------------------------------- per-agent core


def _edge_terms_xy(  # noqa: PLR0917 - private fast path
    px: float,
    py: float,
    tx: float,
    ty: float,
    wo: Sequence[float],
    rad: Sequence[float],
    eps_frac: float,
) -> tuple[float, float, float, bool, tuple[float, float, float, float]]:
    """One edge in plain floats: (Σ_q coef·diff_x, Σ_q coef·diff_y, energy, clamped, d²[4]).

    wo = world offsets flattened (8,), rad = (4,) radii. The same expressions, in the same
    order, as :func:`_fov_terms` (unrolled over q: this runs in the daemon's hot loop).
    """
    # q1: keep j inside (s ≤ −ε)
    dx1 = (px + wo[0]) - tx
    dy1 = (py + wo[1]) - ty
    d21 = dx1 * dx1 + dy1 * dy1
    r2 = rad[0] * rad[0]
    s1 = d21 - r2
    e = eps_frac * r2
    clamped = False
    if s1 > -e:
        s1 = -e
        clamped = True
    # q2..q4: keep j outside (s ≥ ε)
    dx2 = (px + wo[2]) - tx
    dy2 = (py + wo[3]) - ty
    d22 = dx2 * dx2 + dy2 * dy2
    r2 = rad[1] * rad[1]
    s2 = d22 - r2
    e = eps_frac * r2
    if s2 < e:
        s2 = e
        clamped = True
    dx3 = (px + wo[4]) - tx
    dy3 = (py + wo[5]) - ty
    d23 = dx3 * dx3 + dy3 * dy3
    r2 = rad[2] * rad[2]
    s3 = d23 - r2
    e = eps_frac * r2
    if s3 < e:
        s3 = e
        clamped = True
    dx4 = (px + wo[6]) - tx
    dy4 = (py + wo[7]) - ty
    d24 = dx4 * dx4 + dy4 * dy4
    r2 = rad[3] * rad[3]
    s4 = d24 - r2
    e = eps_frac * r2
    if s4 < e:
        s4 = e
        clamped = True
    q1 = s1 * s1
    q2 = s2 * s2
    q3 = s3 * s3
    q4 = s4 * s4
    c1 = 4.0 / (q1 * s1)
    c2 = 4.0 / (q2 * s2)
    c3 = 4.0 / (q3 * s3)
    c4 = 4.0 / (q4 * s4)
    gx = ((c1 * dx1 + c2 * dx2) + c3 * dx3) + c4 * dx4
    gy = ((c1 * dy1 + c2 * dy2) + c3 * dy3) + c4 * dy4
    energy = ((1.0 / q1 + 1.0 / q2) + 1.0 / q3) + 1.0 / q4
    return gx, gy, energy, clamped, (d21, d22, d23, d24)


def _collision_xy(
    px: float, py: float, others: Sequence[tuple[float, float]], params: ControlParams
) -> tuple[float, float, bool]:
    """Σ −∇_{x_i} V_c over the others within R_c, plain floats; (ux, uy, clamped)."""
    rc2 = params.r_c_m * params.r_c_m
    rh2 = params.r_h_m * params.r_h_m
    floor = rh2 + params.eps_frac * rh2
    k_c = params.k_c
    ux = 0.0
    uy = 0.0
    clamped = False
    for ox, oy in others:
        dx = px - ox
        dy = py - oy
        s = dx * dx + dy * dy
        if s >= rc2:
            continue
        if s < floor:
            clamped = True
            sc = floor
        else:
            sc = s
        a = rc2 - sc
        b = sc - rh2
        c2 = 2.0 * (-k_c * a * (sc + rc2 - 2.0 * rh2) / (b * b))
        ux = ux - c2 * dx
        uy = uy - c2 * dy
    return ux, uy, clamped


def agent_command(  # noqa: PLR0917 - positional order fixed by API.md
    pos_m: object,
    nbr_pos_m: object,
    offsets_world_m: object,
    radii_m: object,
    others_pos_m: object,
    params: ControlParams,
    *,
    u_ref_mps: object | None = None,
    attraction: Sequence[tuple[object, float]] = (),
) -> np.ndarray:
    """Raw command (2,) m/s of one agent, before saturation (MATH.md §3).

    pos_m (2,) own position; nbr_pos_m (k,2) its out-neighbours (the targets of its k
    edges, in edge order); offsets_world_m (k,4,2) the virtual-point offsets of the
    assigned sectors rotated into ENU; radii_m (k,4); others_pos_m (c,2) every other
    agent considered for collision avoidance (only those within R_c act; ignored when
    params.collision is False); u_ref_mps (2,) added as is (leader reference);
    attraction: (target position (2,), gain k) pairs adding k·(x_j − x_i).
    All ENU metres.
    """
    p = _arr("pos_m", pos_m, (2,))
    nb = _arr("nbr_pos_m", nbr_pos_m, (None, 2))
    k = nb.shape[0]
    off = _arr("offsets_world_m", offsets_world_m, (k, 4, 2)).reshape(k, 8).tolist()
    rad = _arr("radii_m", radii_m, (k, 4)).tolist()
    oth = _arr("others_pos_m", others_pos_m, (None, 2)).tolist()
    px, py = float(p[0]), float(p[1])
    ux = 0.0
    uy = 0.0
    kf = params.k_fov
    for e, (tx, ty) in enumerate(nb.tolist()):
        gx, gy, _, _, _ = _edge_terms_xy(px, py, tx, ty, off[e], rad[e], params.eps_frac)
        ux = ux + kf * gx
        uy = uy + kf * gy
    if params.collision and oth:
        cx, cy, _ = _collision_xy(px, py, oth, params)
        ux = ux + cx
        uy = uy + cy
    if attraction:
        ax = 0.0
        ay = 0.0
        for tgt, gain in attraction:
            t = _arr("attraction target", tgt, (2,))
            ax = ax + float(gain) * (float(t[0]) - px)
            ay = ay + float(gain) * (float(t[1]) - py)
        ux = ux + ax
        uy = uy + ay
    if u_ref_mps is not None:
        r = _arr("u_ref_mps", u_ref_mps, (2,))
        ux = ux + float(r[0])
        uy = uy + float(r[1])
    return np.array([ux, uy])


# ------------------------------------------------------------ vectorised path


@dataclass(frozen=True)
class SwarmTerms:
    """Everything one vectorised evaluation of the law yields (shapes for n agents, E edges).

    u_mps (n,2) raw command; energy (E,) Σ_q V^q; clamped (E,) any q clamped;
    margins_m (E,4) (q1: ρ1 − d1, q2..4: d_q − ρ_q; positive = safe side);
    pairs (P,2) collision pairs within R_c (i < j); pair_dist_m (P,); pair_clamped (P,).
    """

    u_mps: np.ndarray
    energy: np.ndarray
    clamped: np.ndarray
    margins_m: np.ndarray
    pairs: np.ndarray
    pair_dist_m: np.ndarray
    pair_clamped: np.ndarray


def swarm_command_detail(
    pos_m: object,
    edges: object,
    offsets_world_m: object,
    radii_m: object,
    params: ControlParams,
    *,
    u_ref_mps: object | None = None,
    attraction_edges: object | None = None,
    attraction_gain: object | None = None,
    pairs: np.ndarray | None = None,
    check: bool = True,
) -> SwarmTerms:
    """The law for every agent at once, with diagnostics; see :func:`swarm_command`."""
    if check:
        p = _arr("pos_m", pos_m, (None, 2))
        n = p.shape[0]
        ed = np.asarray(edges)
        if ed.size == 0:
            ed = np.zeros((0, 2), dtype=np.int64)
        if ed.ndim != 2 or ed.shape[1] != 2 or not np.issubdtype(ed.dtype, np.integer):
            raise ControlError(
                f"edges: expected an (E, 2) integer array, got {ed.shape} {ed.dtype}"
            )
        if ed.size and (ed.min() < 0 or ed.max() >= n):
            raise ControlError(f"edges: agent index out of range 0..{n - 1}")
        E = ed.shape[0]
        off = _arr("offsets_world_m", offsets_world_m, (E, 4, 2))
        rad = _arr("radii_m", radii_m, (E, 4))
    else:
        p = pos_m  # type: ignore[assignment]
        n = p.shape[0]
        ed = edges  # type: ignore[assignment]
        off = offsets_world_m  # type: ignore[assignment]
        rad = radii_m  # type: ignore[assignment]
    u = np.zeros((n, 2))
    src = ed[:, 0]
    diff = (p[src][:, None, :] + off) - p[ed[:, 1]][:, None, :]
    coef, s, _s_raw, clamped, d2 = _fov_terms(diff, rad, params.eps_frac)
    g = coef[..., None] * diff
    gsum = ((g[:, 0] + g[:, 1]) + g[:, 2]) + g[:, 3]
    # Accumulate edge by edge in edge order, as the per-agent path does.
    np.add.at(u, src, params.k_fov * gsum)
    inv = 1.0 / (s * s)
    energy = ((inv[:, 0] + inv[:, 1]) + inv[:, 2]) + inv[:, 3]
    dist = np.sqrt(d2)
    margins = dist - rad
    margins[:, 0] = -margins[:, 0]

    if params.collision and n > 1:
        if pairs is None:
            pr, pd = grid_pairs(p, params.r_c_m)
        else:
            pr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
            dd = p[pr[:, 0]] - p[pr[:, 1]]
            pd = np.sqrt(dd[:, 0] * dd[:, 0] + dd[:, 1] * dd[:, 1])
        if pr.shape[0]:
            ia, ib = pr[:, 0], pr[:, 1]
            dd = p[ia] - p[ib]
            s_c = dd[:, 0] * dd[:, 0] + dd[:, 1] * dd[:, 1]
            act = s_c < params.r_c_m * params.r_c_m
            c2, _, pcl = _coll_coef(s_c, params)
            c2 = np.where(act, c2, 0.0)
            gc = c2[:, None] * dd
            uc = np.zeros((n, 2))
            # agent a gets −c2·(x_a − x_b), agent b gets −c2·(x_b − x_a) = +c2·(x_a − x_b)
            np.add.at(uc, np.concatenate([ia, ib]), np.concatenate([-gc, gc]))
            u += uc
            pcl = pcl & act
        else:
            pcl = np.zeros(0, dtype=bool)
    else:
        pr = np.zeros((0, 2), dtype=np.int64)
        pd = np.zeros(0)
        pcl = np.zeros(0, dtype=bool)

    if attraction_edges is not None:
        ae = np.asarray(attraction_edges, dtype=np.int64).reshape(-1, 2)
        ag = np.asarray(attraction_gain, dtype=np.float64).reshape(-1)
        if ag.shape[0] != ae.shape[0]:
            raise ControlError(
                f"attraction_gain: expected {ae.shape[0]} gains (one per pair), got {ag.shape[0]}"
            )
        if ae.shape[0]:
            ua = np.zeros((n, 2))
            np.add.at(ua, ae[:, 0], ag[:, None] * (p[ae[:, 1]] - p[ae[:, 0]]))
            u += ua
    if u_ref_mps is not None:
        u += _arr("u_ref_mps", u_ref_mps, (n, 2)) if check else u_ref_mps
    return SwarmTerms(u, energy, clamped.any(axis=1), margins, pr, pd, pcl)


def swarm_command(
    pos_m: object,
    edges: object,
    offsets_world_m: object,
    radii_m: object,
    params: ControlParams,
    *,
    u_ref_mps: object | None = None,
    attraction_edges: object | None = None,
    attraction_gain: object | None = None,
    pairs: np.ndarray | None = None,
) -> np.ndarray:
    """Raw commands (n,2) m/s of all agents, vectorised; equal to :func:`agent_command` per agent.

    pos_m (n,2) ENU m; edges (E,2) int (i senses j); offsets_world_m (E,4,2) and radii_m
    (E,4) of each edge's assigned sector; u_ref_mps (n,2) added per agent (zero rows for
    followers); attraction_edges (A,2) int with attraction_gain (A,) add k·(x_j − x_i) to
    agent i; collision pairs come from :func:`grid_pairs` (cell R_c) unless ``pairs``
    (P,2) is given. No n×n matrix is formed.
    """
    return swarm_command_detail(
        pos_m,
        edges,
        offsets_world_m,
        radii_m,
        params,
        u_ref_mps=u_ref_mps,
        attraction_edges=attraction_edges,
        attraction_gain=attraction_gain,
        pairs=pairs,
    ).u_mps


# ---------------------------------------------------------------- filter


class EmaFilter:
    """Exponential moving average of positions with irregular sample times (pure).

    On a sample z at t: α = 1 − exp(−dt/τ), x ← x + α (z − x); the first sample sets x.
    A velocity estimate follows the same EMA of the finite difference of x:
    v ← v + α ((x_new − x_old)/dt − v). τ = 0 passes samples through.
    Works on (2,) or (n,2) positions (ENU m); ``valid`` (n,) masks rows (dropouts keep
    their previous state). Samples with t_ns not after the last accepted one are ignored.
    """

    def __init__(self, tau_s: float) -> None:
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ControlError(f"EmaFilter tau_s must be a finite number >= 0, got {tau_s!r}")
        self.tau_s = float(tau_s)
        self.pos_m: np.ndarray | None = None
        self.vel_mps: np.ndarray | None = None
        self.t_ns: np.ndarray | None = None  # per row, last accepted sample time
        self._init: np.ndarray | None = None

    def alpha(self, dt_s: float | np.ndarray) -> float | np.ndarray:
        """α = 1 − exp(−dt/τ) (1 when τ = 0)."""
        if self.tau_s == 0.0:
            return np.ones_like(dt_s) if isinstance(dt_s, np.ndarray) else 1.0
        return (
            -np.expm1(-np.asarray(dt_s) / self.tau_s)
            if isinstance(dt_s, np.ndarray)
            else -math.expm1(-dt_s / self.tau_s)
        )

    def update(self, pos_m: object, t_ns: int, valid: object | None = None) -> np.ndarray:
        """Feed samples taken at ``t_ns`` (int ns); returns the filtered positions (copy)."""
        z = np.asarray(pos_m, dtype=np.float64)
        if z.shape[-1:] != (2,) or z.ndim > 2:
            raise ControlError(f"pos_m: expected shape (2,) or (n, 2), got {z.shape}")
        z2 = z.reshape(-1, 2)
        n = z2.shape[0]
        ok = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(n)
        ok = ok & np.all(np.isfinite(z2), axis=1)
        if self.pos_m is None:
            self.pos_m = np.zeros((n, 2))
            self.vel_mps = np.zeros((n, 2))
            self.t_ns = np.zeros(n, dtype=np.int64)
            self._init = np.zeros(n, dtype=bool)
        elif self.pos_m.shape[0] != n:
            raise ControlError(f"pos_m: filter holds {self.pos_m.shape[0]} rows, got {n}")
        assert self.vel_mps is not None and self.t_ns is not None and self._init is not None
        t = int(t_ns)
        first = ok & ~self._init
        self.pos_m[first] = z2[first]
        self.t_ns[first] = t
        self._init |= first
        upd = ok & ~first & (self.t_ns < t)
        if np.any(upd):
            dt = (t - self.t_ns[upd]) * 1e-9
            a = np.asarray(self.alpha(dt)).reshape(-1, 1)
            old = self.pos_m[upd]
            new = old + a * (z2[upd] - old)
            v_raw = (new - old) / dt[:, None]
            self.vel_mps[upd] = self.vel_mps[upd] + a * (v_raw - self.vel_mps[upd])
            self.pos_m[upd] = new
            self.t_ns[upd] = t
        out = self.pos_m.copy()
        return out.reshape(z.shape)

    @property
    def initialised(self) -> np.ndarray:
        """(n,) bool: rows that have had a valid sample."""
        return np.zeros(0, dtype=bool) if self._init is None else self._init.copy()


# ------------------------------------------------------------- controller


@dataclass(frozen=True)
class OutEdge:
    """One sensing edge of an agent: the target id and the sector assigned to it at t₀.

    offsets_sector_m (4,2) virtual-point offsets in the SECTOR frame (apex at origin, axis
    +x; rows q1..q4), radii_m (4,), mount_rad the sector's body-frame mount angle; the
    world orientation is θ = yaw + mount. beta_rad (optional, addition to API.md) is the
    sector's true central angle, used for ``inside_sector``; when None it is inferred
    from the chord construction (φ_s = γ + π/2 − δ), which for the "lens" construction
    gives its 60° (a conservative answer).
    """

    target: str
    offsets_sector_m: np.ndarray
    radii_m: np.ndarray
    mount_rad: float
    beta_rad: float | None = None

    def __post_init__(self) -> None:
        off = _arr(f"OutEdge({self.target}).offsets_sector_m", self.offsets_sector_m, (4, 2))
        rad = _arr(f"OutEdge({self.target}).radii_m", self.radii_m, (4,))
        if np.any(rad <= 0):
            raise ControlError(f"OutEdge({self.target}).radii_m must be > 0, got {rad.tolist()}")
        object.__setattr__(self, "offsets_sector_m", off)
        object.__setattr__(self, "radii_m", rad)
        if not math.isfinite(self.mount_rad):
            raise ControlError(f"OutEdge({self.target}).mount_rad must be finite")

    def sector_beta_rad(self) -> float:
        """The true sector's central angle β (given, or inferred from the chord geometry)."""
        if self.beta_rad is not None:
            return float(self.beta_rad)
        rho_s = float(self.radii_m[0])
        r_side = float(self.radii_m[1])
        kappa = r_side / rho_s
        delta = math.asin(min(1.0, 1.0 / (2.0 * kappa)))
        phi = math.atan2(float(self.offsets_sector_m[1, 1]), float(self.offsets_sector_m[1, 0]))
        gamma = phi - math.pi / 2.0 + delta
        return 2.0 * gamma


def _array_of(name: str, dtype: type = float, cols: int | None = None) -> Any:
    """A cached property: the plain field ``name`` as an array ((n, cols) if cols)."""

    def get(self: Any) -> np.ndarray:
        a = np.array(getattr(self, name), dtype=dtype)
        return a.reshape(len(a), cols) if cols is not None else a

    return cached_property(get)


@dataclass(frozen=True)
class StepResult:
    """One control step's output and diagnostics (k = number of out-edges).

    cmd_mps (2,) saturated command, ENU (exactly zero in hold/idle); mode; reason (why
    hold/idle, "" in track); filtered_pos_m (2,) and vel_est_mps (2,) from the filter;
    margins_m (k,4) (positive = safe side); inside_sector / inside_approx (k,) bool;
    energy (k,) Σ_q V^q; in_collision (k,) target within R_c; clamped: any barrier clamp
    engaged; saturated: speed or acceleration limit engaged. Link diagnostics are
    computed from the filtered own position and the given neighbour positions; they are
    NaN/False for a target with no position.

    The step keeps plain floats (``cmd_xy``, ``filtered_xy``, ``vel_est_xy`` and the
    per-edge lists); the arrays are built on first access. The agent reads the floats
    for its cmd and pose and the arrays only for its ~5 Hz status, so the seven array
    constructions are off the uwb -> cmd path (~25 us there, in situ, of ~250).
    """

    cmd_xy: tuple[float, float]
    mode: str
    reason: str
    filtered_xy: tuple[float, float]
    vel_est_xy: tuple[float, float]
    margins: list[list[float]]
    inside: list[bool]
    inside_s_tilde: list[bool]
    energies: list[float]
    collisions: list[bool]
    clamped: bool
    saturated: bool

    cmd_mps = _array_of("cmd_xy")
    filtered_pos_m = _array_of("filtered_xy")
    vel_est_mps = _array_of("vel_est_xy")
    margins_m = _array_of("margins", cols=4)
    inside_sector = _array_of("inside", bool)
    inside_approx = _array_of("inside_s_tilde", bool)
    energy = _array_of("energies")
    in_collision = _array_of("collisions", bool)


class AgentController:
    """The per-agent control step (filter → law → saturation), pure and deterministic.

    State: the EMA filter of the own position, the previous output (for the accel limit)
    and the time of the previous step. Same inputs in the same order give the same
    outputs bit for bit (the daemon and ``swarm replay --verify`` both rely on that).
    """

    def __init__(
        self,
        *,
        agent_id: str,
        out_edges: Sequence[OutEdge],
        params: ControlParams,
        role: str = "follower",
        reference: Reference | None = None,
        filter_tau_s: float = 0.2,
        attraction: Mapping[str, float] | None = None,
        yaw_rad: float = 0.0,
    ) -> None:
        if role not in ("leader", "follower"):
            raise ControlError(f"role must be 'leader' or 'follower', got {role!r}")
        if not (math.isfinite(filter_tau_s) and filter_tau_s >= 0):
            raise ControlError(f"filter_tau_s must be a finite number >= 0, got {filter_tau_s!r}")
        self.agent_id = agent_id
        self.out_edges = tuple(out_edges)
        targets = [e.target for e in self.out_edges]
        if len(set(targets)) != len(targets):
            raise ControlError(f"{agent_id}: duplicate out-edge targets {targets}")
        if agent_id in targets:
            raise ControlError(f"{agent_id}: an agent cannot sense itself")
        self.params = params
        self.role = role
        self.reference = reference
        self.filter_tau_s = float(filter_tau_s)
        self.attraction = {str(k): float(v) for k, v in (attraction or {}).items()}
        self.yaw_rad = float(yaw_rad)
        # Per-edge constants as plain floats (the fast path).
        self._edge_const = [
            (
                e.target,
                e.offsets_sector_m.reshape(8).tolist(),
                e.radii_m.tolist(),
                float(e.mount_rad),
                math.cos(e.sector_beta_rad() / 2.0),
                float(e.radii_m[0]),
            )
            for e in self.out_edges
        ]
        self._wo_yaw = math.nan
        self._wo: list[tuple[list[float], float, float]] = []
        self.reset()

    def _rotate_offsets(self, yaw: float) -> None:
        """World offsets R(yaw + mount) o_q of every edge, cached until the yaw changes."""
        out = []
        for _tgt, off, _rad, mount, _ch, _rho in self._edge_const:
            th = yaw + mount
            c = math.cos(th)
            s = math.sin(th)
            wo = [
                c * off[0] - s * off[1], s * off[0] + c * off[1],
                c * off[2] - s * off[3], s * off[2] + c * off[3],
                c * off[4] - s * off[5], s * off[4] + c * off[5],
                c * off[6] - s * off[7], s * off[6] + c * off[7],
            ]  # fmt: skip
            out.append((wo, c, s))
        self._wo = out
        self._wo_yaw = yaw

    def edge_margins_m(
        self,
        own_pos_m: Sequence[float],
        neighbours_m: Mapping[str, Sequence[float]],
        yaw_rad: float | None = None,
    ) -> list[tuple[float, float, float, float] | None]:
        """Margins (m, > 0 inside) of the four points of each out-edge, in out-edge order,
        at the given positions (ENU m) and yaw (None: the configured one); None for an
        edge whose target is not in ``neighbours_m``. Same formula as :meth:`step`'s
        margins, without touching the controller's state.
        """
        yaw = self.yaw_rad if yaw_rad is None else float(yaw_rad)
        if yaw != self._wo_yaw:
            self._rotate_offsets(yaw)
        px, py = float(own_pos_m[0]), float(own_pos_m[1])
        out: list[tuple[float, float, float, float] | None] = []
        for e, (tgt, _off, rad, _mount, _ch, _rho) in enumerate(self._edge_const):
            tpos = neighbours_m.get(tgt)
            if tpos is None:
                out.append(None)
                continue
            *_, (d1, d2, d3, d4) = _edge_terms_xy(
                px, py, float(tpos[0]), float(tpos[1]), self._wo[e][0], rad, self.params.eps_frac)
            out.append((rad[0] - math.sqrt(d1), math.sqrt(d2) - rad[1],
                        math.sqrt(d3) - rad[2], math.sqrt(d4) - rad[3]))
        return out

    def reset(self) -> None:
        """Forget the filter state and the previous output."""
        self._fx = math.nan
        self._fy = math.nan
        self._vx = 0.0
        self._vy = 0.0
        self._ft_ns: int | None = None
        self._ux = 0.0
        self._uy = 0.0
        self._last_step_ns: int | None = None

    def _filter(self, t_ns: int, zx: float, zy: float) -> None:
        if self._ft_ns is None:
            self._fx, self._fy, self._ft_ns = zx, zy, t_ns
            return
        if t_ns <= self._ft_ns:
            return  # a repeated or out-of-order sample carries no new information
        dt = (t_ns - self._ft_ns) * 1e-9
        a = 1.0 if self.filter_tau_s == 0.0 else -math.expm1(-dt / self.filter_tau_s)
        nx = self._fx + a * (zx - self._fx)
        ny = self._fy + a * (zy - self._fy)
        self._vx = self._vx + a * ((nx - self._fx) / dt - self._vx)
        self._vy = self._vy + a * ((ny - self._fy) / dt - self._vy)
        self._fx, self._fy, self._ft_ns = nx, ny, t_ns

    def step(
        self,
        *,
        t_ns: int,
        own_pos_m: Sequence[float] | np.ndarray,
        neighbours_m: Mapping[str, Sequence[float] | np.ndarray],
        yaw_rad: float | None = None,
        started: bool = True,
        hold_reason: str | None = None,
        t_ref_s: float = 0.0,
        neighbour_vel_mps: Mapping[str, Sequence[float] | np.ndarray] | None = None,
    ) -> StepResult:
        """One step on a new own-position sample.

        t_ns: time of the own sample (sender clock, int ns); own_pos_m (2,) raw measured
        ENU m; neighbours_m: latest positions of out-neighbours and collision candidates
        by agent id (the own id, if present, is ignored); yaw_rad: current yaw (None: the
        configured one); started: False gives mode "idle"; hold_reason: not None gives
        mode "hold"; t_ref_s: seconds since the run started (for the reference);
        neighbour_vel_mps: their velocity estimates (ENU m/s, by id; a missing one counts
        as zero) for the look-ahead ``params.predict_s`` (the own velocity is the
        filter's). Margins, sector membership and collision flags are those of the
        measured positions; only the commanded terms use the predicted ones.
        A missing or non-finite out-neighbour position, or a non-finite own sample,
        puts the agent in hold with the reason named; the step never raises on data.
        """
        t_ns = int(t_ns)
        zx = float(own_pos_m[0])
        zy = float(own_pos_m[1])
        own_ok = math.isfinite(zx) and math.isfinite(zy)
        if own_ok:
            self._filter(t_ns, zx, zy)
        dt_s = 0.0 if self._last_step_ns is None else max(0, t_ns - self._last_step_ns) * 1e-9
        if self._last_step_ns is None or t_ns > self._last_step_ns:
            self._last_step_ns = t_ns
        px, py = self._fx, self._fy
        yaw = self.yaw_rad if yaw_rad is None else float(yaw_rad)
        params = self.params

        # Neighbour positions as floats; bad ones are named.
        nbrs: dict[str, tuple[float, float]] = {}
        bad_nbr: list[str] = []
        for name, v in neighbours_m.items():
            if name == self.agent_id:
                continue
            try:
                x, y = float(v[0]), float(v[1])
            except (TypeError, ValueError, IndexError):
                bad_nbr.append(name)
                continue
            if math.isfinite(x) and math.isfinite(y):
                nbrs[name] = (x, y)
            else:
                bad_nbr.append(name)

        tp = params.predict_s
        if tp > 0.0:
            # The law on the configuration T_p ahead (phase lead for the vehicle's lag).
            qx, qy = px + tp * self._vx, py + tp * self._vy
            vels = neighbour_vel_mps or {}
            ahead: dict[str, tuple[float, float]] = {}
            for name, (x, y) in nbrs.items():
                v = vels.get(name)
                vx, vy = (float(v[0]), float(v[1])) if v is not None else (0.0, 0.0)
                if not (math.isfinite(vx) and math.isfinite(vy)):
                    vx = vy = 0.0
                ahead[name] = (x + tp * vx, y + tp * vy)
        else:
            qx, qy, ahead = px, py, nbrs

        k = len(self._edge_const)
        margins = [[math.nan] * 4 for _ in range(k)]
        ins = [False] * k
        ina = [False] * k
        energy = [math.nan] * k
        incol = [False] * k
        clamped = False
        ux = 0.0
        uy = 0.0
        missing: list[str] = []
        have_pos = self._ft_ns is not None
        rc2 = params.r_c_m * params.r_c_m
        kf = params.k_fov
        if yaw != self._wo_yaw:
            self._rotate_offsets(yaw)
        wos = self._wo
        eps_frac = params.eps_frac
        for e, (tgt, _off, rad, _mount, cos_half, rho_s) in enumerate(self._edge_const):
            tpos = nbrs.get(tgt)
            if tpos is None or not have_pos:
                missing.append(tgt)
                continue
            tx, ty = tpos
            wo, c, s = wos[e]
            gx, gy, en, cl, (d1, d2, d3, d4) = _edge_terms_xy(px, py, tx, ty, wo, rad, eps_frac)
            if ahead is not nbrs:
                ax_, ay_ = ahead[tgt]
                gx, gy, _en, cl, _d = _edge_terms_xy(qx, qy, ax_, ay_, wo, rad, eps_frac)
            ux = ux + kf * gx
            uy = uy + kf * gy
            energy[e] = en
            clamped = clamped or cl
            m = [
                rad[0] - math.sqrt(d1),
                math.sqrt(d2) - rad[1],
                math.sqrt(d3) - rad[2],
                math.sqrt(d4) - rad[3],
            ]
            margins[e] = m
            ina[e] = m[0] >= 0.0 and m[1] >= 0.0 and m[2] >= 0.0 and m[3] >= 0.0
            rx = tx - px
            ry = ty - py
            r2 = rx * rx + ry * ry
            dist = math.sqrt(r2)
            ins[e] = dist <= rho_s and (rx * c + ry * s) >= dist * cos_half
            incol[e] = r2 < rc2

        if params.collision and have_pos:
            cx, cy, ccl = _collision_xy(qx, qy, list(ahead.values()), params)
            ux = ux + cx
            uy = uy + cy
            clamped = clamped or ccl
        if self.attraction and have_pos:
            ax = 0.0
            ay = 0.0
            for tgt, gain in self.attraction.items():
                tpos = ahead.get(tgt)
                if tpos is None:
                    missing.append(tgt)
                    continue
                ax = ax + gain * (tpos[0] - qx)
                ay = ay + gain * (tpos[1] - qy)
            ux = ux + ax
            uy = uy + ay
        if self.reference is not None and have_pos:
            rx, ry = self.reference.velocity_xy(float(t_ref_s), px, py)
            ux = ux + rx
            uy = uy + ry

        mode = "track"
        reason = ""
        if not started:
            mode, reason = "idle", "not started"
        elif hold_reason is not None:
            mode, reason = "hold", hold_reason or "hold"
        elif not have_pos:
            mode, reason = "hold", "no valid own position yet"
        elif not own_ok:
            mode, reason = "hold", "non-finite own position sample"
        elif missing:
            names = sorted(set(missing))
            bad = [m for m in names if m in bad_nbr]
            absent = [m for m in names if m not in bad_nbr]
            parts = []
            if absent:
                parts.append("no position of out-neighbour " + ", ".join(absent))
            if bad:
                parts.append("non-finite position of " + ", ".join(bad))
            mode, reason = "hold", "; ".join(parts)

        saturated = False
        if mode == "track":
            ox, oy, saturated = _saturate_xy(ux, uy, self._ux, self._uy, dt_s, params)
        else:
            ox = oy = 0.0
        self._ux, self._uy = ox, oy
        return StepResult(
            cmd_xy=(ox, oy),
            mode=mode,
            reason=reason,
            filtered_xy=(px, py),
            vel_est_xy=(self._vx, self._vy),
            margins=margins,
            inside=ins,
            inside_s_tilde=ina,
            energies=energy,
            collisions=incol,
            clamped=clamped,
            saturated=saturated,
        )
