"""The per-agent controller: EMA filter → law → saturation, with hold and idle.

:class:`AgentController` is the one stateful per-agent step, used by the agent daemon
and by ``swarm replay --verify``; :class:`OutEdge` is one of its sensing edges with the
sector assigned at t₀; :class:`StepResult` one step's output; :class:`EmaFilter` the
vectorised filter of the batch simulator (the controller's own filter computes the same
expressions on plain floats). Frames: world ENU, metres, seconds; time in int ns.

Pure: numpy and the standard library only; no clocks, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from swarm import fov
from swarm.control.kernel import (
    clip_speed,
    collision_xy,
    edge_terms_xy,
    margins_xy,
    saturate_xy,
)
from swarm.control.params import ControlError, ControlParams, checked_array
from swarm.control.reference import Reference

__all__ = ["AgentController", "EmaFilter", "OutEdge", "StepResult"]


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
        name = f"OutEdge({self.target})"
        off = checked_array(f"{name}.offsets_sector_m", self.offsets_sector_m, (4, 2))
        rad = checked_array(f"OutEdge({self.target}).radii_m", self.radii_m, (4,))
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

    Public, one name per quantity: cmd_mps (2,) the saturated command, ENU (exactly zero
    in hold/idle); mode; reason (why hold/idle, "" in track); filtered_pos_m (2,) and
    vel_est_mps (2,) from the filter; margins_m (k,4) (positive = safe side);
    inside_sector (k,) bool (target in the true sector); inside_s_tilde (k,) bool (in
    s̃: all four margins >= 0); energy (k,) Σ_q V^q; in_collision (k,) target within
    R_c; clamped: any barrier clamp engaged; saturated: speed or acceleration limit
    engaged. Link diagnostics are computed from the filtered own position and the given
    neighbour positions; they are NaN/False for a target with no position.

    The step stores plain floats and lists (the ``_``-fields) and builds the arrays on
    first access: the agent reads only ``cmd_xy_mps``, ``filtered_xy_m`` and
    ``vel_est_xy_mps`` (the same values as ``cmd_mps``, ``filtered_pos_m`` and
    ``vel_est_mps``, as float pairs) for its cmd and pose, and the arrays only for its
    ~5 Hz status, so the array constructions are off the uwb -> cmd path (~25 us there,
    in situ, of ~250).
    """

    cmd_xy_mps: tuple[float, float]
    mode: str
    reason: str
    filtered_xy_m: tuple[float, float]
    vel_est_xy_mps: tuple[float, float]
    _margins_m: list[Sequence[float]]
    _inside_sector: list[bool]
    _inside_s_tilde: list[bool]
    _energy: list[float]
    _in_collision: list[bool]
    clamped: bool
    saturated: bool

    cmd_mps = _array_of("cmd_xy_mps")
    filtered_pos_m = _array_of("filtered_xy_m")
    vel_est_mps = _array_of("vel_est_xy_mps")
    margins_m = _array_of("_margins_m", cols=4)
    inside_sector = _array_of("_inside_sector", bool)
    inside_s_tilde = _array_of("_inside_s_tilde", bool)
    energy = _array_of("_energy")
    in_collision = _array_of("_in_collision", bool)


#: An out-edge's constants as plain floats (the step's fast path): target id, sector-frame
#: offsets (8,) flattened, radii (4,), mount angle (rad), cos(β/2), ρ_s (m).
_EdgeConst = tuple[str, list[float], list[float], float, float, float]

#: The per-edge part of one step (:meth:`AgentController._edge_pass`): the FOV terms' sum
#: (ux, uy, clamped), the link diagnostics (margins, inside the sector, inside s̃, energy,
#: in collision, per edge) and the targets with no position.
_Links = tuple[float, float, bool, list[Sequence[float]], list[bool], list[bool], list[float],
               list[bool], list[str]]

#: The margins of an edge whose target has no position (shared: never mutated).
_NO_MARGINS = (math.nan, math.nan, math.nan, math.nan)


class AgentController:
    """The per-agent control step (filter → law → saturation), pure and deterministic.

    State: the EMA filter of the own position, the previous output (for the accel limit;
    after a hold, the velocity estimate instead: the first tracked step ramps from what
    the vehicle does, not from the hold's zero) and the time of the previous step.
    Same inputs in the same order give the same
    outputs bit for bit (the daemon and ``swarm replay --verify`` both rely on that).
    :func:`swarm.plan.controller_for` builds it from a scenario's agent plan.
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
        self._edge_const: list[_EdgeConst] = [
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
        # per edge at the cached yaw: (world offsets (8,), cos θ, sin θ)
        self._wo: list[tuple[list[float], float, float]] = []
        self.reset()

    def _rotate_offsets(self, yaw: float) -> None:
        """The edges' points at R(yaw + mount) o_q, cached until the yaw changes."""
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
    ) -> list[tuple[float, ...] | None]:
        """Margins (m, > 0 inside) of the four points of each out-edge, in out-edge order,
        at the given positions (ENU m) and yaw (None: the configured one); None for an
        edge whose target is not in ``neighbours_m``. Same formula as :meth:`step`'s
        margins, without touching the controller's state.
        """
        yaw = self.yaw_rad if yaw_rad is None else float(yaw_rad)
        if yaw != self._wo_yaw:
            self._rotate_offsets(yaw)
        px, py = float(own_pos_m[0]), float(own_pos_m[1])
        out: list[tuple[float, ...] | None] = []
        for (tgt, _off, rad, _m, _ch, _rho), (wo, _c, _s) in zip(
            self._edge_const, self._wo, strict=True
        ):
            tpos = neighbours_m.get(tgt)
            if tpos is None:
                out.append(None)
                continue
            *_, d2s = edge_terms_xy(px, py, float(tpos[0]), float(tpos[1]), wo, rad,
                                    self.params.eps_frac)
            out.append(tuple(margins_xy(d2s, rad)))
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
        self._held = False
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
        own_vel_mps: Sequence[float] | np.ndarray | None = None,
    ) -> StepResult:
        """One step on a new own-position sample.

        t_ns: time of the own sample (sender clock, int ns); own_pos_m (2,) raw measured
        ENU m; neighbours_m: latest positions of out-neighbours and collision candidates
        by agent id (the own id, if present, is ignored); yaw_rad: current yaw (None: the
        configured one); started: False gives mode "idle"; hold_reason: not None gives
        mode "hold"; t_ref_s: seconds since the run started (for the reference);
        neighbour_vel_mps: their velocity estimates (ENU m/s, by id; a missing one counts
        as zero) for the look-ahead ``params.predict_s`` (the own velocity is the
        filter's, or ``own_vel_mps``: (2,) ENU m/s measured with the own sample, e.g. the
        autopilot's estimate with its position; a missing or non-finite one falls back to
        the filter's, which advances either way). Margins, sector membership and collision
        flags are those of the measured positions; only the commanded terms use the
        predicted ones.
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
        vx, vy = self._vx, self._vy
        if own_vel_mps is not None:
            ox_v, oy_v = float(own_vel_mps[0]), float(own_vel_mps[1])
            if math.isfinite(ox_v) and math.isfinite(oy_v):
                vx, vy = ox_v, oy_v
        have_pos = self._ft_ns is not None
        yaw = self.yaw_rad if yaw_rad is None else float(yaw_rad)
        if yaw != self._wo_yaw:
            self._rotate_offsets(yaw)

        nbrs, bad_nbr = _finite_positions(neighbours_m, self.agent_id)
        if self.params.predict_s > 0.0:
            qx, qy, ahead = self._predicted(px, py, (vx, vy), nbrs, neighbour_vel_mps)
        else:
            qx, qy, ahead = px, py, nbrs
        ux, uy, clamped, margins, ins, ina, energy, incol, missing = self._edge_pass(
            px, py, qx, qy, nbrs, ahead, have_pos)
        if have_pos:
            ux, uy, clamped = self._other_terms(
                ux, uy, clamped, missing, px, py, qx, qy, ahead, float(t_ref_s))
        if started and hold_reason is None and have_pos and own_ok and not missing:
            mode, reason = "track", ""  # the common case, without a call
        else:
            mode, reason = _mode_of(started, hold_reason, have_pos, own_ok, missing, bad_nbr)

        saturated = False
        if mode == "track":
            if self._held:
                # Resume from the velocity the vehicle has, not from the hold's zero: a
                # hold of a step or two (a late sample) barely slows the vehicle, and
                # ramping up from zero at a_max after it left a follower ~0.5 m behind
                # each time (a speed-4 soak: 285 short holds, every link broke).
                self._ux, self._uy, _ = clip_speed(vx, vy, self.params.v_max_mps)
            ox, oy, saturated = saturate_xy(ux, uy, self._ux, self._uy, dt_s, self.params)
        else:
            ox = oy = 0.0
        self._ux, self._uy = ox, oy
        self._held = mode == "hold"
        return _step_result(
            cmd_xy_mps=(ox, oy),
            mode=mode,
            reason=reason,
            filtered_xy_m=(px, py),
            vel_est_xy_mps=(vx, vy),
            _margins_m=margins,
            _inside_sector=ins,
            _inside_s_tilde=ina,
            _energy=energy,
            _in_collision=incol,
            clamped=clamped,
            saturated=saturated,
        )

    def _predicted(
        self,
        px: float,
        py: float,
        own_v: tuple[float, float],
        nbrs: dict[str, tuple[float, float]],
        vels: Mapping[str, Sequence[float] | np.ndarray] | None,
    ) -> tuple[float, float, dict[str, tuple[float, float]]]:
        """The configuration the law acts on, T_p = params.predict_s > 0 ahead (a phase
        lead for the vehicle's lag; a missing or non-finite neighbour velocity counts as 0):
        (own x, own y, the neighbours' positions)."""
        tp = self.params.predict_s
        vels = vels or {}
        ahead: dict[str, tuple[float, float]] = {}
        for name, (x, y) in nbrs.items():
            v = vels.get(name)
            vx, vy = (float(v[0]), float(v[1])) if v is not None else (0.0, 0.0)
            if not (math.isfinite(vx) and math.isfinite(vy)):
                vx = vy = 0.0
            ahead[name] = (x + tp * vx, y + tp * vy)
        return px + tp * own_v[0], py + tp * own_v[1], ahead

    def _edge_pass(  # noqa: PLR0917 - private, one call site
        self,
        px: float,
        py: float,
        qx: float,
        qy: float,
        nbrs: dict[str, tuple[float, float]],
        ahead: dict[str, tuple[float, float]],
        have_pos: bool,
    ) -> _Links:
        """FOV terms (on the predicted configuration) and link diagnostics (on the
        measured one) of every out-edge; a target without a position is missing."""
        k = len(self._edge_const)
        margins: list[Sequence[float]] = [_NO_MARGINS] * k
        ins = [False] * k
        ina = [False] * k
        energy = [math.nan] * k
        incol = [False] * k
        missing: list[str] = []
        clamped = False
        ux = 0.0
        uy = 0.0
        kf = self.params.k_fov
        eps_frac = self.params.eps_frac
        rc2 = self.params.r_c_m * self.params.r_c_m
        predicted = ahead is not nbrs
        in_sector = fov.in_sector_xy
        for e, ((tgt, _off, rad, _mount, cos_half, rho_s), (wo, c, s)) in enumerate(
            zip(self._edge_const, self._wo, strict=True)
        ):
            tpos = nbrs.get(tgt)
            if tpos is None or not have_pos:
                missing.append(tgt)
                continue
            tx, ty = tpos
            gx, gy, en, cl, d2s = edge_terms_xy(px, py, tx, ty, wo, rad, eps_frac)
            if predicted:
                ax, ay = ahead[tgt]
                gx, gy, _en, cl, _d2s = edge_terms_xy(qx, qy, ax, ay, wo, rad, eps_frac)
            ux = ux + kf * gx
            uy = uy + kf * gy
            energy[e] = en
            clamped = clamped or cl
            m = margins_xy(d2s, rad)
            margins[e] = m
            ina[e] = m[0] >= 0.0 and m[1] >= 0.0 and m[2] >= 0.0 and m[3] >= 0.0
            rx = tx - px
            ry = ty - py
            ins[e] = in_sector(rx, ry, c, s, cos_half, rho_s)
            incol[e] = rx * rx + ry * ry < rc2
        return ux, uy, clamped, margins, ins, ina, energy, incol, missing

    def _other_terms(  # noqa: PLR0917 - private, one call site
        self,
        ux: float,
        uy: float,
        clamped: bool,
        missing: list[str],
        px: float,
        py: float,
        qx: float,
        qy: float,
        ahead: dict[str, tuple[float, float]],
        t_ref_s: float,
    ) -> tuple[float, float, bool]:
        """(ux, uy, clamped) plus collision avoidance and attraction (on the predicted
        configuration) and the reference (at the measured own position); an attraction
        target with no position is added to ``missing``."""
        params = self.params
        if params.collision:
            cx, cy, ccl = collision_xy(qx, qy, list(ahead.values()), params)
            ux = ux + cx
            uy = uy + cy
            clamped = clamped or ccl
        if self.attraction:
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
        if self.reference is not None:
            rx, ry = self.reference.velocity_xy(t_ref_s, px, py)
            ux = ux + rx
            uy = uy + ry
        return ux, uy, clamped


def _step_result(**fields: Any) -> StepResult:
    """A :class:`StepResult` with its instance dict filled in one update: the frozen
    dataclass ``__init__`` sets each of the 12 fields through ``object.__setattr__``,
    ~3 us of a ~10 us step. The result is as frozen as any other."""
    result = object.__new__(StepResult)
    result.__dict__.update(fields)
    return result


def _finite_positions(
    neighbours_m: Mapping[str, Sequence[float] | np.ndarray], own_id: str
) -> tuple[dict[str, tuple[float, float]], list[str]]:
    """Neighbour positions as float pairs (the own id left out), and the ids whose
    position is not a finite pair (named in the hold reason)."""
    nbrs: dict[str, tuple[float, float]] = {}
    bad: list[str] = []
    for name, v in neighbours_m.items():
        if name == own_id:
            continue
        try:
            x, y = float(v[0]), float(v[1])
        except (TypeError, ValueError, IndexError):
            bad.append(name)
            continue
        if math.isfinite(x) and math.isfinite(y):
            nbrs[name] = (x, y)
        else:
            bad.append(name)
    return nbrs, bad


def _mode_of(  # noqa: PLR0917 - private
    started: bool,
    hold_reason: str | None,
    have_pos: bool,
    own_ok: bool,
    missing: list[str],
    bad_nbr: list[str],
) -> tuple[str, str]:
    """(mode, reason) of a step, by precedence: idle, the caller's hold, no own position,
    a non-finite own sample, missing or non-finite neighbours; else ("track", "")."""
    if not started:
        return "idle", "not started"
    if hold_reason is not None:
        return "hold", hold_reason or "hold"
    if not have_pos:
        return "hold", "no valid own position yet"
    if not own_ok:
        return "hold", "non-finite own position sample"
    if not missing:
        return "track", ""
    names = sorted(set(missing))
    bad = [m for m in names if m in bad_nbr]
    absent = [m for m in names if m not in bad_nbr]
    parts = []
    if absent:
        parts.append("no position of out-neighbour " + ", ".join(absent))
    if bad:
        parts.append("non-finite position of " + ", ".join(bad))
    return "hold", "; ".join(parts)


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

