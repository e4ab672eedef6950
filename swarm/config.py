"""Scenario TOML → typed, validated, frozen configuration.

A scenario describes one swarm flight: the agents (id, role, start position, yaw, FOV
sectors), the sensing graph, the control gains and limits, the vehicle response, the
UWB noise and wind models, the duration, the seed and a geodetic origin for GPS-based
deployments. Every key carries its unit in its name (``_m``, ``_s``, ``_deg``,
``_mps``, ``_hz``); angles are given in degrees in the file and held in radians here.

Frames: positions are local ENU in metres (x east, y north), yaw is the angle of the
body x axis from east, counter-clockwise, in radians.

``load_scenario(name_or_path)`` is the only entry point. Its errors are
:class:`ConfigError` and name the file, the key and the reason; a scenario that loads
is complete (no half-valid configuration reaches a process).
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from swarm import control, fov
from swarm.errors import SwarmError
from swarm.keys import validate_id
from swarm.sim import (
    ARDUCOPTER_KEYS,
    ARDUCOPTER_MAX_LAG_POS_P,
    ARDUCOPTER_RANGES,
    PX4_SIH_KEYS,
    ArduCopterParams,
    Px4SihProfile,
)

__all__ = [
    "VEHICLE_MODEL_KEYS",
    "AgentConfig",
    "CollisionConfig",
    "ConfigError",
    "FovConfig",
    "LimitsConfig",
    "NoiseConfig",
    "Origin",
    "ReferenceConfig",
    "SafetyConfig",
    "Scenario",
    "SectorConfig",
    "VehicleConfig",
    "WindConfig",
    "builtin_scenarios",
    "dump_scenario",
    "load_scenario",
    "parse_scenario",
]


class ConfigError(SwarmError, ValueError):
    """A scenario that cannot be used; the message names file, key and reason."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {reason}")


# --------------------------------------------------------------------------- types


@dataclass(frozen=True)
class SectorConfig:
    """One FOV sector (camera) of an agent: body-frame mount angle, central angle, range."""

    mount_rad: float
    beta_rad: float
    radius_m: float


@dataclass(frozen=True)
class AgentConfig:
    """One UAV: id (zenoh-safe), role, ENU start position (m), yaw (rad), its sectors."""

    id: str
    role: str  # "leader" | "follower"
    start_pos_m: tuple[float, float]
    yaw_rad: float
    sectors: tuple[SectorConfig, ...]


@dataclass(frozen=True)
class FovConfig:
    """s̃ construction (MATH.md §2), the FOV barrier gain and clamp (§3), and the law's
    look-ahead ``predict_s`` (T_p, s; 0 = the paper's law; see ControlParams)."""

    construction: str = "chord"  # "chord" | "lens"
    kappa: float = 1.0
    k_fov: float = 3.0
    eps_frac: float = 0.02
    predict_s: float = 0.6


@dataclass(frozen=True)
class CollisionConfig:
    """Collision avoidance (MATH.md §3): soft radius R_c, hard radius r_h, gain k_c."""

    enabled: bool = True
    k_c: float = 0.05
    r_c_m: float = 2.0
    r_h_m: float = 0.6


@dataclass(frozen=True)
class LimitsConfig:
    """Command saturation: speed ‖u‖ ≤ v_max, change per step ≤ a_max·dt."""

    v_max_mps: float = 3.0
    a_max_mps2: float = 3.0
    #: the leader's own speed cap (None: v_max_mps). A leader faster than the followers'
    #: v_max breaks links: the scenario can say so, and the verdict reports it.
    leader_v_max_mps: float | None = None


@dataclass(frozen=True)
class ReferenceConfig:
    """The leader's reference.

    ``cosine``: u = A cos(2π t / period) · axis; ``constant``: u = vel_mps;
    ``waypoints``: fly the ENU points in order at speed_mps, then hover.
    """

    kind: str = "cosine"  # "cosine" | "constant" | "waypoints"
    amplitude_mps: float = 1.0
    period_s: float = 30.0
    axis: tuple[float, float] = (0.0, 1.0)
    vel_mps: tuple[float, float] = (0.0, 0.0)
    waypoints_m: tuple[tuple[float, float], ...] = ()
    speed_mps: float = 1.0


#: The vehicle models a ``[vehicle]`` table can name, and the keys each one takes.
VEHICLE_MODEL_KEYS: dict[str, tuple[str, ...]] = {
    "first-order": ("tau_s", "a_max_mps2"),
    "arducopter": ARDUCOPTER_KEYS,
    "px4-sih": PX4_SIH_KEYS,
}


@dataclass(frozen=True)
class VehicleConfig:
    """The vehicle's own velocity loop (``swarm.sim.vehicle_model`` builds it).

    ``model = "arducopter"`` (the default): ArduCopter 4.7's GUIDED response to velocity
    setpoints, identified on SITL (README "Vehicle model"): dead time ``delay_s``, the
    kinematic shaping's ``accel_max_mps2`` / ``jerk_max_mps3`` (WPNAV_ACCEL, PSC_JERK_XY;
    ``accel_z_max_mps2`` / ``jerk_z_max_mps3`` vertically) and the airframe's tracking
    lag ``lag_s``. ``model = "first-order"``: the older model, a first-order response τ
    (``tau_s``) with an acceleration limit (``a_max_mps2``); a table with only those keys
    (scenarios written before the ArduCopter model) is first-order. The ArduCopter terms'
    ranges are ``swarm.sim.ARDUCOPTER_RANGES``. ``model = "px4-sih"``: PX4's OFFBOARD
    velocity loop on SIH (``swarm.sim.Px4SihProfile``): dead time ``delay_s`` (0.2 s when
    not given), then first order ``tau_s`` with ``a_max_mps2``.
    """

    model: str = "arducopter"
    tau_s: float = 0.3
    a_max_mps2: float = 4.0
    # the calibrated values live with the model (one place)
    delay_s: float = ArduCopterParams.delay_s
    accel_max_mps2: float = ArduCopterParams.accel_max_mps2
    jerk_max_mps3: float = ArduCopterParams.jerk_max_mps3
    lag_s: float = ArduCopterParams.lag_s
    pos_p: float = ArduCopterParams.pos_p
    vel_p: float = ArduCopterParams.vel_p
    accel_z_max_mps2: float = ArduCopterParams.accel_z_max_mps2
    jerk_z_max_mps3: float = ArduCopterParams.jerk_z_max_mps3


@dataclass(frozen=True)
class NoiseConfig:
    """UWB position source: rate, per-axis Gaussian σ, dropout probability, NLOS bias."""

    rate_hz: float = 50.0
    sigma_m: float = 0.0
    dropout: float = 0.0
    nlos_prob: float = 0.0
    nlos_bias_m: float = 0.0


@dataclass(frozen=True)
class WindConfig:
    """Gusty wind as a velocity disturbance, scaled by what the velocity loop leaves.

    The vehicle sees ``rejection × wind``: with gusts up to 4.5 m/s and rejection 0.11
    about 0.5 m/s peak remains. ``mean_mps`` is the mean wind (ENU, the direction it
    blows to); ``gust_max_mps`` the peak speed, mean included (so >= |mean_mps|; the
    gusts' σ per axis is (gust_max − |mean|)/3, their correlation time ``correlation_s``). On
    ArduCopter SITL the same fields become SIM_WIND_SPD/DIR/TURB, unscaled by
    ``rejection`` (the firmware's own loop rejects the wind there; mapping and what it
    does not reproduce in ``bridges/sitl.py``). ``shared_fraction`` of the gust is
    common to the whole formation: gusts are coherent over tens to hundreds of metres,
    far more than the paper's 14 m formation, so most of a gust hits every UAV alike; the
    rest is local turbulence, independent per vehicle.
    """

    gust_max_mps: float = 0.0
    mean_mps: tuple[float, float] = (0.0, 0.0)
    rejection: float = 0.11
    correlation_s: float = 3.0
    shared_fraction: float = 0.9


@dataclass(frozen=True)
class SafetyConfig:
    """Agent safety: data older than stale_s → HOLD; yaw mismatch flag threshold.

    own_wait_s: once own position samples have been handled more than this after they
    were sent (they waited in a backlog, behind a starved thread) for this long, the
    agent holds (a run of late samples ends with one back under half of it; one late
    sample is jitter and tracks). Tighter than stale_s because a healthy agent handles
    its own sample within milliseconds, and every 0.1 s of loop dead time costs the
    barrier margin (README "Limitations"), so a starved agent must stop steering long
    before its inputs count as stale.

    hold_with_watchers: an agent also holds while an agent that senses it (an in-neighbour,
    i → me) holds, is idle or is silent: a held follower cannot follow, so the agent it
    keeps in view must not fly away from it. Holds so travel along the links to the leader.
    """

    stale_s: float = 0.5
    own_wait_s: float = 0.15
    yaw_tolerance_rad: float = math.radians(10.0)
    hold_with_watchers: bool = True


@dataclass(frozen=True)
class Origin:
    """Geodetic origin of the scenario's ENU frame (WGS-84)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class Attraction:
    """Optional attraction u_i += k (x_j − x_i) (the authors' 1–2 term; off by default)."""

    source: int
    target: int
    k: float


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Agent indices are 0-based in ``agents`` order.

    ``edges[k] = (i, j)``: agent i senses agent j (j must stay in one of i's sectors).
    """

    name: str
    swarm: str
    agents: tuple[AgentConfig, ...]
    edges: tuple[tuple[int, int], ...]
    fov: FovConfig
    collision: CollisionConfig
    limits: LimitsConfig
    reference: ReferenceConfig
    vehicle: VehicleConfig
    noise: NoiseConfig
    wind: WindConfig
    filter_tau_s: float
    safety: SafetyConfig
    origin: Origin
    duration_s: float
    control_rate_hz: float
    seed: int
    altitude_m: float
    attraction: tuple[Attraction, ...] = ()
    source_text: str = field(default="", repr=False, compare=False)
    path: str = ""

    # -- convenience views used by the core and the processes -------------------------

    @property
    def n(self) -> int:
        return len(self.agents)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.agents)

    @property
    def leader_indices(self) -> tuple[int, ...]:
        return tuple(i for i, a in enumerate(self.agents) if a.role == "leader")

    def agent_index(self, agent_id: str) -> int:
        """0-based index of ``agent_id``; KeyError naming the known ids otherwise."""
        for i, a in enumerate(self.agents):
            if a.id == agent_id:
                return i
        known = ", ".join(self.ids)
        raise KeyError(f"no agent {agent_id!r} in scenario {self.name!r} (agents: {known})")

    def start_positions_m(self) -> np.ndarray:
        """(n, 2) float64, ENU, m."""
        return np.array([a.start_pos_m for a in self.agents], dtype=np.float64)

    def yaws_rad(self) -> np.ndarray:
        """(n,) float64, rad."""
        return np.array([a.yaw_rad for a in self.agents], dtype=np.float64)

    def out_neighbours(self, i: int) -> tuple[int, ...]:
        """Agents that agent i senses (its out-neighbours), in edge order."""
        return tuple(j for (a, j) in self.edges if a == i)

    def edges_array(self) -> np.ndarray:
        """(E, 2) int64 edge list, 0-based (i senses j)."""
        return np.array(self.edges, dtype=np.int64).reshape(-1, 2)

    def sector_geoms(self) -> list[list[fov.SectorGeom]]:
        """Per agent, its sectors as ``swarm.fov.SectorGeom`` (virtual points built)."""
        out: list[list[fov.SectorGeom]] = []
        for a in self.agents:
            out.append(
                [
                    fov.SectorGeom(
                        mount_rad=s.mount_rad,
                        vp=fov.virtual_points(
                            s.beta_rad,
                            s.radius_m,
                            kappa=self.fov.kappa,
                            construction=self.fov.construction,
                        ),
                    )
                    for s in a.sectors
                ]
            )
        return out

    def edge_sectors(self) -> np.ndarray:
        """(E,) sector index per edge, assigned at t₀ from start positions (MATH.md §2)."""
        return fov.assign_sectors(
            self.start_positions_m(), self.yaws_rad(), self.sector_geoms(), self.edges_array()
        )

    def control_params(self) -> control.ControlParams:
        """The ``swarm.control.ControlParams`` of this scenario."""
        return control.ControlParams(
            k_fov=self.fov.k_fov,
            eps_frac=self.fov.eps_frac,
            predict_s=self.fov.predict_s,
            collision=self.collision.enabled,
            k_c=self.collision.k_c,
            r_c_m=self.collision.r_c_m,
            r_h_m=self.collision.r_h_m,
            v_max_mps=self.limits.v_max_mps,
            a_max_mps2=self.limits.a_max_mps2,
        )

    def with_changes(self, **changes: Any) -> Scenario:
        """A copy with top-level fields replaced (not re-validated: for tests and tools)."""
        import dataclasses

        return dataclasses.replace(self, **changes)


# ------------------------------------------------------------------- the parser

_Check = Callable[[Any], str | None]


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def _non_negative(v: float) -> str | None:
    return None if v >= 0 else "must be ≥ 0"


def _within(low: float, high: float, *, low_open: bool = False) -> _Check:
    """A check that ``v`` lies in [low, high] (or (low, high] with ``low_open``)."""
    bracket = "(" if low_open else "["

    def check(v: float) -> str | None:
        ok = (low < v if low_open else low <= v) and v <= high
        return None if ok else f"must be in {bracket}{low:g}, {high:g}]"

    return check


def _probability(v: float) -> str | None:
    return None if 0.0 <= v < 1.0 else "must be a probability in [0, 1)"


class _Table:
    """Reads one TOML table, tracking which keys were used so unknown ones are refused."""

    def __init__(self, source: str, prefix: str, data: Any) -> None:
        self.source = source
        self.prefix = prefix
        if not isinstance(data, Mapping):
            raise ConfigError(source, prefix, f"must be a table, got {type(data).__name__}")
        self.data = data
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def err(self, name: str, reason: str) -> ConfigError:
        return ConfigError(self.source, self.key(name), reason)

    def _get(self, name: str, default: Any) -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _REQUIRED:
            raise self.err(name, "missing (required)")
        return default

    def number(self, name: str, default: Any = None, check: _Check | None = None) -> float:
        v = self._get(name, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(name, f"expected a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(name, f"must be finite, got {v}")
        if check is not None and (why := check(v)) is not None:
            raise self.err(name, f"{why}, got {v:g}")
        return v

    def optional_number(self, name: str, check: _Check | None = None) -> float | None:
        """A number if the key is given, else None (TOML has no null)."""
        if name not in self.data:
            self.used.add(name)
            return None
        return self.number(name, _REQUIRED, check)

    def integer(self, name: str, default: Any = None) -> int:
        v = self._get(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(name, f"expected an integer, got {type(v).__name__} {v!r}")
        return int(v)

    def boolean(self, name: str, default: Any = None) -> bool:
        v = self._get(name, default)
        if not isinstance(v, bool):
            raise self.err(name, f"expected true or false, got {type(v).__name__} {v!r}")
        return v

    def string(self, name: str, default: Any = None, choices: Sequence[str] | None = None) -> str:
        v = self._get(name, default)
        if not isinstance(v, str):
            raise self.err(name, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self.err(name, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def vector(self, name: str, default: Any = None, length: int = 2) -> tuple[float, ...]:
        v = self._get(name, default)
        if not isinstance(v, list | tuple) or len(v) != length:
            raise self.err(name, f"expected a list of {length} numbers, got {v!r}")
        out = []
        for k, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise self.err(f"{name}[{k}]", f"expected a finite number, got {x!r}")
            out.append(float(x))
        return tuple(out)

    def table(self, name: str) -> _Table:
        v = self._get(name, {})
        return _Table(self.source, self.key(name), v)

    def finish(self) -> None:
        """Refuse keys that were never read, suggesting the nearest known one."""
        for k in self.data:
            if k not in self.used:
                near = difflib.get_close_matches(k, sorted(self.used), n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                known = ", ".join(sorted(self.used))
                raise self.err(k, f"unknown key{hint}; known keys here: {known}")


_REQUIRED = object()


def _sector_set(t: _Table) -> tuple[SectorConfig, ...]:
    mounts = t._get("mount_deg", _REQUIRED)
    if not isinstance(mounts, list) or not mounts:
        raise t.err("mount_deg", f"expected a non-empty list of angles in degrees, got {mounts!r}")
    beta = t.number("beta_deg", _REQUIRED, _within(0, 180, low_open=True))
    radius = t.number("radius_m", _REQUIRED, _positive)
    out = []
    for k, m in enumerate(mounts):
        if isinstance(m, bool) or not isinstance(m, int | float) or not math.isfinite(m):
            raise t.err(f"mount_deg[{k}]", f"expected a finite angle in degrees, got {m!r}")
        out.append(SectorConfig(math.radians(float(m)), math.radians(beta), radius))
    t.finish()
    return tuple(out)


def _vehicle(vt: _Table) -> VehicleConfig:
    """``[vehicle]``: the model and its keys; a key of the other model is refused."""
    default = VehicleConfig()
    legacy = "model" not in vt.data and any(k in vt.data for k in VEHICLE_MODEL_KEYS["first-order"])
    model = vt.string("model", "first-order" if legacy else default.model,
                      tuple(VEHICLE_MODEL_KEYS))
    for other, keys in VEHICLE_MODEL_KEYS.items():
        if other == model:
            continue
        for k in keys:
            if k in vt.data and k not in VEHICLE_MODEL_KEYS[model]:
                raise vt.err(k, f"is a key of model {other!r}, not of model {model!r} "
                                f"(its keys: {', '.join(VEHICLE_MODEL_KEYS[model])})")
    values: dict[str, float] = {}
    # the model's own defaults (the dead time differs: ArduCopter's 0.05 s, PX4's 0.2 s)
    model_default: Any = Px4SihProfile() if model == "px4-sih" else default
    for k in VEHICLE_MODEL_KEYS[model]:
        if model == "arducopter" or k == "delay_s":
            lo, hi = ARDUCOPTER_RANGES["delay_s" if model != "arducopter" else k]
            check = _within(lo, hi)
        else:
            check = _positive
        values[k] = vt.number(k, getattr(model_default, k), check)
    if model == "arducopter" and values["lag_s"] * values["pos_p"] > ARDUCOPTER_MAX_LAG_POS_P:
        raise vt.err("lag_s", f"lag_s × pos_p must be ≤ {ARDUCOPTER_MAX_LAG_POS_P:g} (the "
                              "tracking loop is unstable from 1), got "
                              f"{values['lag_s']:g} × {values['pos_p']:g}")
    vt.finish()
    return VehicleConfig(model=model, **values)


def parse_scenario(text: str, *, source: str = "<string>", force: bool = False) -> Scenario:
    """Parse and validate scenario TOML ``text``; ``source`` names it in errors.

    ``force`` accepts an unstable graph and edges whose target is not inside s̃ at t₀
    (both are otherwise refused, since the stability proof would not apply).
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "", f"malformed TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(source, "", "malformed TOML: nested too deeply") from None
    root = _Table(source, "", raw)
    head = _scenario_table(root.table("scenario"))
    origin = _origin(root.table("origin"))
    fovc = _fov(root.table("fov"))
    coll = _collision(root.table("collision"))
    limits = _limits(root.table("limits"))
    ref = _reference(root.table("reference"))
    vehicle = _vehicle(root.table("vehicle"))
    noise = _noise(root.table("noise"))
    wind = _wind(root.table("wind"))
    flt = root.table("filter")
    filter_tau_s = flt.number("tau_s", 0.2, _non_negative)
    flt.finish()
    safety = _safety(root.table("safety"))
    agents, index = _agents(root, _sector_sets(root.table("sector_sets")))
    edges, attractions = _graph(root.table("graph"), index)
    root.finish()
    _check_leaders(agents, edges, source)

    scenario = Scenario(
        name=head.name,
        swarm=head.swarm,
        agents=tuple(agents),
        edges=tuple(edges),
        fov=fovc,
        collision=coll,
        limits=limits,
        reference=ref,
        vehicle=vehicle,
        noise=noise,
        wind=wind,
        filter_tau_s=filter_tau_s,
        safety=safety,
        origin=origin,
        duration_s=head.duration_s,
        control_rate_hz=head.control_rate_hz,
        seed=head.seed,
        altitude_m=head.altitude_m,
        attraction=tuple(attractions),
        source_text=text,
        path=source,
    )
    if not force:
        _check_graph(scenario, source)
    return scenario


@dataclass(frozen=True)
class _Head:
    """The ``[scenario]`` table."""

    name: str
    swarm: str
    duration_s: float
    seed: int
    control_rate_hz: float
    altitude_m: float


def _scenario_table(sc: _Table) -> _Head:
    name = sc.string("name", _REQUIRED)
    swarm = sc.string("swarm", name)
    try:
        validate_id(swarm)
    except ValueError as exc:
        raise sc.err("swarm", str(exc)) from None
    duration_s = sc.number("duration_s", 90.0, _positive)
    seed = sc.integer("seed", 0)
    if not 0 <= seed < 2**63:
        raise sc.err("seed", f"must be in [0, 2^63), got {seed}")
    control_rate_hz = sc.number("control_rate_hz", 50.0, _within(0.1, 10_000))
    altitude_m = sc.number("altitude_m", 5.0, _positive)
    sc.finish()
    return _Head(name, swarm, duration_s, seed, control_rate_hz, altitude_m)


def _origin(og: _Table) -> Origin:
    origin = Origin(
        lat_deg=og.number("lat_deg", 0.0, _within(-90, 90)),
        lon_deg=og.number("lon_deg", 0.0, _within(-180, 180)),
        alt_m=og.number("alt_m", 0.0),
    )
    og.finish()
    return origin


def _fov(ft: _Table) -> FovConfig:
    fovc = FovConfig(
        construction=ft.string("construction", "chord", ("chord", "lens")),
        kappa=ft.number("kappa", 1.0, lambda v: None if v >= 0.5 else "must be ≥ 0.5"),
        k_fov=ft.number("k_fov", 3.0, _positive),
        eps_frac=ft.number("eps_frac", 0.02, lambda v: None if 0 < v < 1 else "must be in (0, 1)"),
        predict_s=ft.number("predict_s", 0.6,
                            lambda v: None if 0 <= v <= 5 else "must be in [0, 5] s"),
    )
    ft.finish()
    return fovc


def _collision(ct: _Table) -> CollisionConfig:
    coll = CollisionConfig(
        enabled=ct.boolean("enabled", True),
        k_c=ct.number("k_c", 0.05, _non_negative),
        r_c_m=ct.number("r_c_m", 2.0, _positive),
        r_h_m=ct.number("r_h_m", 0.6, _positive),
    )
    if coll.r_h_m >= coll.r_c_m:
        raise ct.err("r_h_m", f"must be smaller than r_c_m ({coll.r_c_m:g}), got {coll.r_h_m:g}")
    ct.finish()
    return coll


def _limits(lt: _Table) -> LimitsConfig:
    limits = LimitsConfig(
        v_max_mps=lt.number("v_max_mps", 3.0, _positive),
        a_max_mps2=lt.number("a_max_mps2", 3.0, _positive),
        leader_v_max_mps=lt.optional_number("leader_v_max_mps", _positive),
    )
    lt.finish()
    return limits


def _reference(rt: _Table) -> ReferenceConfig:
    kind = rt.string("kind", "cosine", ("cosine", "constant", "waypoints"))
    axis = rt.vector("axis", [0.0, 1.0])
    if not 1e-9 < math.hypot(*axis) < 1e150:
        raise rt.err("axis", f"must be a direction of finite, non-zero length, got {list(axis)}")
    wps_raw = rt._get("waypoints_m", [])
    if not isinstance(wps_raw, list):
        raise rt.err("waypoints_m", f"expected a list of [x, y] points, got {wps_raw!r}")
    wps = []
    for k, p in enumerate(wps_raw):
        if (
            not isinstance(p, list)
            or len(p) != 2
            or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in p
            )
        ):
            raise rt.err(f"waypoints_m[{k}]", f"expected finite [x_m, y_m], got {p!r}")
        wps.append((float(p[0]), float(p[1])))
    if kind == "waypoints" and not wps:
        raise rt.err("waypoints_m", "kind = 'waypoints' needs at least one waypoint")
    ref = ReferenceConfig(
        kind=kind,
        amplitude_mps=rt.number("amplitude_mps", 1.0, _non_negative),
        period_s=rt.number("period_s", 30.0, _positive),
        axis=(axis[0], axis[1]),
        vel_mps=tuple(rt.vector("vel_mps", [0.0, 0.0])),  # type: ignore[arg-type]
        waypoints_m=tuple(wps),
        speed_mps=rt.number("speed_mps", 1.0, _positive),
    )
    rt.finish()
    return ref


def _noise(nt: _Table) -> NoiseConfig:
    noise = NoiseConfig(
        rate_hz=nt.number("rate_hz", 50.0, _positive),
        sigma_m=nt.number("sigma_m", 0.0, _non_negative),
        dropout=nt.number("dropout", 0.0, _probability),
        nlos_prob=nt.number("nlos_prob", 0.0, _probability),
        nlos_bias_m=nt.number("nlos_bias_m", 0.0, _non_negative),
    )
    nt.finish()
    return noise


def _wind(wt: _Table) -> WindConfig:
    mean = wt.vector("mean_mps", [0.0, 0.0])
    wind = WindConfig(
        gust_max_mps=wt.number("gust_max_mps", 0.0, _non_negative),
        mean_mps=(mean[0], mean[1]),
        rejection=wt.number("rejection", 0.11, _within(0, 1)),
        correlation_s=wt.number("correlation_s", 3.0, _positive),
        shared_fraction=wt.number("shared_fraction", 0.9, _within(0, 1)),
    )
    wt.finish()
    mean_speed = math.hypot(*wind.mean_mps)
    if mean_speed > wind.gust_max_mps:
        # the simulator clips the wind speed at gust_max_mps (and has no wind at all when
        # it is 0), while SITL would fly the mean: one wind for both needs peak >= mean
        raise wt.err("gust_max_mps",
                     f"is the peak wind speed, mean included: must be >= |mean_mps| = "
                     f"{mean_speed:g} m/s, got {wind.gust_max_mps:g}")
    return wind


def _safety(st: _Table) -> SafetyConfig:
    safety = SafetyConfig(
        stale_s=st.number("stale_s", 0.5, _positive),
        own_wait_s=st.number("own_wait_s", 0.15, _positive),
        yaw_tolerance_rad=math.radians(st.number("yaw_tolerance_deg", 10.0, _positive)),
        hold_with_watchers=st.boolean("hold_with_watchers", True),
    )
    if safety.own_wait_s > safety.stale_s:
        raise st.err("own_wait_s", f"must be <= stale_s = {safety.stale_s:g} s (an own sample "
                                   f"that old is stale), got {safety.own_wait_s:g}")
    st.finish()
    return safety


def _sector_sets(sets_t: _Table) -> dict[str, tuple[SectorConfig, ...]]:
    sector_sets: dict[str, tuple[SectorConfig, ...]] = {}
    for set_name in list(sets_t.data):
        sector_sets[set_name] = _sector_set(sets_t.table(set_name))
    sets_t.finish()
    return sector_sets


def _agents(
    root: _Table, sector_sets: Mapping[str, tuple[SectorConfig, ...]]
) -> tuple[list[AgentConfig], dict[str, int]]:
    """The ``[[agents]]`` and each id's index."""
    source = root.source
    agents_raw = root._get("agents", _REQUIRED)
    if not isinstance(agents_raw, list) or not agents_raw:
        raise ConfigError(source, "agents", "expected at least one [[agents]] table")
    agents: list[AgentConfig] = []
    seen: dict[str, int] = {}
    for k, a_raw in enumerate(agents_raw):
        at = _Table(source, f"agents[{k}]", a_raw)
        aid = at.string("id", _REQUIRED)
        try:
            validate_id(aid)
        except ValueError as exc:
            raise at.err("id", str(exc)) from None
        if aid in seen:
            raise at.err("id", f"duplicate agent id {aid!r} (also agents[{seen[aid]}])")
        seen[aid] = k
        role = at.string("role", "follower", ("leader", "follower"))
        start = at.vector("start_m", _REQUIRED)
        yaw = math.radians(at.number("yaw_deg", 0.0))
        sectors_val = at._get("sectors", _REQUIRED)
        if isinstance(sectors_val, str):
            if sectors_val not in sector_sets:
                known = ", ".join(sector_sets) or "none defined"
                raise at.err("sectors", f"unknown sector set {sectors_val!r} (known: {known})")
            sectors = sector_sets[sectors_val]
        elif isinstance(sectors_val, Mapping):
            sectors = _sector_set(_Table(source, at.key("sectors"), sectors_val))
        else:
            raise at.err(
                "sectors", "expected the name of a [sector_sets.NAME] table or an inline table"
            )
        at.finish()
        agents.append(AgentConfig(aid, role, (start[0], start[1]), yaw, sectors))
    return agents, seen


def _graph(
    gt: _Table, seen: Mapping[str, int]
) -> tuple[list[tuple[int, int]], list[Attraction]]:
    """``[graph]``: the sensing edges and the attraction terms, as agent indices."""
    edges_raw = gt._get("edges", [])
    if not isinstance(edges_raw, list):
        raise gt.err("edges", f"expected a list of 'i>j' strings, got {edges_raw!r}")
    edges: list[tuple[int, int]] = []
    for k, e in enumerate(edges_raw):
        if not isinstance(e, str) or e.count(">") != 1:
            raise gt.err(f"edges[{k}]", f"expected 'SENSER>TARGET' (agent ids), got {e!r}")
        a_id, b_id = (s.strip() for s in e.split(">"))
        for side in (a_id, b_id):
            if side not in seen:
                raise gt.err(f"edges[{k}]", f"unknown agent {side!r} in {e!r}")
        if a_id == b_id:
            raise gt.err(f"edges[{k}]", f"an agent cannot sense itself: {e!r}")
        pair = (seen[a_id], seen[b_id])
        if pair in edges:
            raise gt.err(f"edges[{k}]", f"duplicate edge {e!r}")
        edges.append(pair)

    attractions: list[Attraction] = []
    attr_raw = gt._get("attraction", [])
    if not isinstance(attr_raw, list):
        raise gt.err("attraction", "expected a list of {from, to, k} tables")
    for k, a_raw in enumerate(attr_raw):
        att = _Table(gt.source, f"graph.attraction[{k}]", a_raw)
        src = att.string("from", _REQUIRED)
        dst = att.string("to", _REQUIRED)
        for side, nm in ((src, "from"), (dst, "to")):
            if side not in seen:
                raise att.err(nm, f"unknown agent {side!r}")
        attractions.append(Attraction(seen[src], seen[dst], att.number("k", _REQUIRED, _positive)))
        att.finish()
    gt.finish()
    return edges, attractions


def _check_leaders(
    agents: Sequence[AgentConfig], edges: Sequence[tuple[int, int]], source: str
) -> None:
    """A leader follows its reference: it must not sense anyone."""
    for i, j in edges:
        if agents[i].role == "leader":
            raise ConfigError(
                source,
                "graph.edges",
                f"{agents[i].id}>{agents[j].id}: the leader {agents[i].id!r} follows its "
                "reference and must not sense anyone",
            )


def _check_graph(scenario: Scenario, source: str) -> None:
    """Refuse an unstable graph and edges whose target starts outside s̃."""
    from swarm import topology

    if scenario.edges:
        report = topology.stability_report(scenario.n, scenario.edges_array())
        if not report.stable:
            raise ConfigError(
                source,
                "graph.edges",
                f"the sensing graph is not stable: {report.failed} "
                "(use --force to load it anyway)",
            )
    try:
        scenario.edge_sectors()
    except fov.SectorAssignmentError as exc:
        i, j = exc.edge
        a, b = scenario.agents[i], scenario.agents[j]
        raise ConfigError(
            source,
            f"graph.edges[{exc.index}]",
            f"{a.id}>{b.id}: {b.id} at {b.start_pos_m} m is inside none of {a.id}'s sectors "
            f"(s̃) at the start positions, from {a.id} at {a.start_pos_m} m "
            "(use --force to load it anyway)",
        ) from None


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped as package data."""
    folder = resources.files("swarm.scenarios")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path, *, force: bool = False) -> Scenario:
    """Load a built-in scenario by name (``paper``, ``paper-noisy``) or a TOML file by path.

    Raises :class:`ConfigError` naming file, key and reason.
    """
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix == ".toml" or path.exists() or "/" in text_name:
        if not path.is_file():
            raise ConfigError(text_name, "", "no such scenario file")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(text_name, "", f"cannot read: {exc}") from None
        return parse_scenario(text, source=text_name, force=force)
    resource = resources.files("swarm.scenarios").joinpath(f"{text_name}.toml")
    if not resource.is_file():
        known = ", ".join(builtin_scenarios())
        raise ConfigError(text_name, "", f"no built-in scenario of that name (known: {known})")
    text = resource.read_text(encoding="utf-8")
    return parse_scenario(text, source=f"{text_name}.toml", force=force)


def _fmt(v: float) -> str:
    return repr(float(round(v, 9)))


def dump_scenario(
    *,
    name: str,
    agents: Sequence[AgentConfig],
    edges: Sequence[tuple[int, int]],
    base: Scenario | None = None,
) -> str:
    """Write scenario TOML for ``agents`` and ``edges``, other sections from ``base``.

    Every agent uses its own inline sector table, so mixed cameras round-trip.
    """
    base = base or load_scenario("paper")
    lines = [
        "# Written by `swarm scenario new`.",
        "[scenario]",
        f'name = "{name}"',
        f'swarm = "{name}"',
        f"duration_s = {_fmt(base.duration_s)}",
        f"seed = {base.seed}",
        f"control_rate_hz = {_fmt(base.control_rate_hz)}",
        f"altitude_m = {_fmt(base.altitude_m)}",
        "",
        "[origin]",
        f"lat_deg = {_fmt(base.origin.lat_deg)}",
        f"lon_deg = {_fmt(base.origin.lon_deg)}",
        f"alt_m = {_fmt(base.origin.alt_m)}",
        "",
        "[fov]",
        f'construction = "{base.fov.construction}"',
        f"kappa = {_fmt(base.fov.kappa)}",
        f"k_fov = {_fmt(base.fov.k_fov)}",
        f"eps_frac = {_fmt(base.fov.eps_frac)}",
        f"predict_s = {_fmt(base.fov.predict_s)}",
        "",
        "[collision]",
        f"enabled = {'true' if base.collision.enabled else 'false'}",
        f"k_c = {_fmt(base.collision.k_c)}",
        f"r_c_m = {_fmt(base.collision.r_c_m)}",
        f"r_h_m = {_fmt(base.collision.r_h_m)}",
        "",
        "[limits]",
        f"v_max_mps = {_fmt(base.limits.v_max_mps)}",
        f"a_max_mps2 = {_fmt(base.limits.a_max_mps2)}",
        "",
        "[reference]",
        f'kind = "{base.reference.kind}"',
        f"amplitude_mps = {_fmt(base.reference.amplitude_mps)}",
        f"period_s = {_fmt(base.reference.period_s)}",
        f"axis = [{_fmt(base.reference.axis[0])}, {_fmt(base.reference.axis[1])}]",
        "",
        "[vehicle]",
        f'model = "{base.vehicle.model}"',
        *(
            f"{k} = {_fmt(getattr(base.vehicle, k))}"
            for k in VEHICLE_MODEL_KEYS[base.vehicle.model]
        ),
        "",
        "[noise]",
        f"rate_hz = {_fmt(base.noise.rate_hz)}",
        f"sigma_m = {_fmt(base.noise.sigma_m)}",
        f"dropout = {_fmt(base.noise.dropout)}",
        f"nlos_prob = {_fmt(base.noise.nlos_prob)}",
        f"nlos_bias_m = {_fmt(base.noise.nlos_bias_m)}",
        "",
        "[wind]",
        f"gust_max_mps = {_fmt(base.wind.gust_max_mps)}",
        f"rejection = {_fmt(base.wind.rejection)}",
        f"correlation_s = {_fmt(base.wind.correlation_s)}",
        f"shared_fraction = {_fmt(base.wind.shared_fraction)}",
        "",
        "[filter]",
        f"tau_s = {_fmt(base.filter_tau_s)}",
        "",
        "[safety]",
        f"stale_s = {_fmt(base.safety.stale_s)}",
        f"own_wait_s = {_fmt(base.safety.own_wait_s)}",
        f"yaw_tolerance_deg = {_fmt(math.degrees(base.safety.yaw_tolerance_rad))}",
        f"hold_with_watchers = {'true' if base.safety.hold_with_watchers else 'false'}",
    ]
    for a in agents:
        betas = {s.beta_rad for s in a.sectors}
        radii = {s.radius_m for s in a.sectors}
        if len(betas) != 1 or len(radii) != 1:
            raise ValueError(f"agent {a.id}: dump_scenario needs one beta and radius per agent")
        mounts = ", ".join(_fmt(math.degrees(s.mount_rad)) for s in a.sectors)
        lines += [
            "",
            "[[agents]]",
            f'id = "{a.id}"',
            f'role = "{a.role}"',
            f"start_m = [{_fmt(a.start_pos_m[0])}, {_fmt(a.start_pos_m[1])}]",
            f"yaw_deg = {_fmt(math.degrees(a.yaw_rad))}",
            f"sectors = {{ mount_deg = [{mounts}], beta_deg = {_fmt(math.degrees(betas.pop()))}, "
            f"radius_m = {_fmt(radii.pop())} }}",
        ]
    ids = [a.id for a in agents]
    edge_strs = ", ".join(f'"{ids[i]}>{ids[j]}"' for i, j in edges)
    lines += ["", "[graph]", f"edges = [{edge_strs}]", ""]
    return "\n".join(lines)
