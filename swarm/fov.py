"""Limited field-of-view geometry: sectors, the virtual points of s̃, membership and margins.

Planar (d = 2) only, MATH.md §1–2. Everything here is pure numpy: arrays in, arrays out.

Frames
------
*World* frame: local ENU, metres. *Sector* frame: apex (the sensing agent i) at the origin,
sector axis along +x. A sector mounted at ``mount_rad`` on a UAV with yaw ``yaw_rad`` has the
world orientation ``theta_rad = yaw_rad + mount_rad``; a sector-frame vector ``o`` becomes the
world vector ``R(theta_rad) @ o``.

The true sector (eq. 1 of MATH.md)::

    x ∈ s(x_i, θ, β, ρ_s)  ⇔  ‖x − x_i‖ ≤ ρ_s  and  (x − x_i)·h ≥ ‖x − x_i‖ cos(β/2),
    h = (cos θ, sin θ)

Its approximation s̃ (eq. fov:1) by four virtual points q = 1..4 rigidly attached to i::

    s̃ = {‖x − x_i^1‖ ≤ ρ_1} ∩ ⋂_{α=2,3,4} {‖x − x_i^α‖ ≥ ρ_α},   x_i^q = x_i + R(θ) o_q

``construction="chord"`` (default): with γ = β/2, r_s = κ ρ_s, δ = arcsin(1/(2κ)),
φ_s = γ + π/2 − δ::

    o_1 = (0, 0),             ρ_1 = ρ_s
    o_2 = r_s (cos φ_s,  sin φ_s),  ρ_2 = r_s      (left disk)
    o_3 = (−r_b, 0),          ρ_3 = r_b            (rear disk)
    o_4 = r_s (cos φ_s, −sin φ_s),  ρ_4 = r_s      (right disk)
    g = 2δ − γ,  r_b = (1 + 1e-3) · (ρ_s / (2 cos g) if g > 0 else ρ_s / 2)

Each side disk passes through the apex and through a corner of the rim, so s̃ ⊆ s for
β ≤ 180° (the safety contract: x_j ∈ s̃ ⇒ i really sees j). The rear disk closes the gap of
half-width g around the rear axis that the side disks leave; a disk through the apex can do
that only for g < 90°, so :func:`virtual_points` refuses (κ, β) with g ≥ 90° (κ close to 1/2).

``construction="lens"``: the authors' code, offsets ρ_s·(0, 1), ρ_s·(−1, 0), ρ_s·(0, −1)
with all radii ρ_s; s̃ is then a 60° lens whatever β is, so it is a subset only for β ≥ 60°
and is refused below that.

3-D is not supported: any point array with 3 coordinates raises ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from swarm.errors import SwarmError

__all__ = [
    "CONSTRUCTIONS",
    "FovError",
    "SectorAssignmentError",
    "SectorGeom",
    "SectorTable",
    "VirtualPoints",
    "assign_sectors",
    "in_approx",
    "in_sector",
    "in_sector_xy",
    "iou_closed_form",
    "iou_monte_carlo",
    "kappa_min",
    "margins_m",
    "rotation",
    "sector_table",
    "virtual_points",
    "world_offsets",
]

CONSTRUCTIONS = ("chord", "lens")
#: Relative enlargement of the chord construction's rear disk (MATH.md §2): keeps the rear
#: gap strictly covered where the side disks' reach ends exactly on the rim.
REAR_MARGIN = 1e-3
#: The chord construction's rear gap half-width g must stay this far below 90°: beyond it a
#: rear disk through the apex cannot cover the gap (and r_b = ρ_s / (2 cos g) explodes).
_G_GUARD_RAD = 1e-6
_LENS_MIN_BETA_RAD = math.pi / 3


class FovError(SwarmError, ValueError):
    """Bad input to the FOV geometry (shape, range, unsupported dimension)."""


class SectorAssignmentError(FovError):
    """An edge's target lies in no s̃ of the sensing agent's sectors.

    ``edge`` is the 0-based ``(i, j)`` pair (i senses j) and ``index`` its row in ``edges``.
    """

    def __init__(self, message: str, *, edge: tuple[int, int], index: int) -> None:
        super().__init__(message)
        self.edge = edge
        self.index = index


# ----------------------------------------------------------------------------- validation


def _check_beta(beta_rad: float, name: str = "beta_rad") -> float:
    beta = float(beta_rad)
    if not math.isfinite(beta) or not (0.0 < beta <= math.pi + 1e-12):
        raise FovError(f"{name} must be in (0, π] rad (a sector of at most 180°), got {beta_rad!r}")
    return min(beta, math.pi)


def _check_radius(radius_m: float, name: str = "radius_m") -> float:
    radius = float(radius_m)
    if not math.isfinite(radius) or radius <= 0.0:
        raise FovError(f"{name} must be a finite length > 0 m, got {radius_m!r}")
    return radius


def _check_kappa(kappa: float) -> float:
    k = float(kappa)
    if not math.isfinite(k) or k < 0.5:
        raise FovError(f"kappa must be a finite size factor >= 1/2, got {kappa!r}")
    return k


def _points(points_m: object, name: str = "points_m") -> np.ndarray:
    """``points_m`` as a float array of shape (..., 2); 3-D and other shapes are refused."""
    arr = np.asarray(points_m, dtype=float)
    if arr.ndim == 0:
        raise FovError(f"{name} must have shape (..., 2), got a scalar")
    if arr.shape[-1] == 3:
        raise FovError(
            f"3-D FOV is not supported: {name} has shape {arr.shape}; the planar method "
            "(MATH.md §1–2) needs (..., 2) points at a fixed altitude"
        )
    if arr.shape[-1] != 2:
        raise FovError(f"{name} must have shape (..., 2) (x, y in metres), got {arr.shape}")
    return arr


def _angle(theta_rad: object, name: str = "theta_rad") -> np.ndarray:
    arr = np.asarray(theta_rad, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise FovError(f"{name} must be finite, got {theta_rad!r}")
    return arr


# ----------------------------------------------------------------------------- virtual points


@dataclass(frozen=True, eq=False)
class VirtualPoints:
    """The four virtual points of one sector's s̃, in the SECTOR frame.

    ``offsets_m``: (4, 2) float64, m, sector frame; row 0 = q1 (the apex, (0, 0)), row 1 = q2
    (left disk), row 2 = q3 (rear disk), row 3 = q4 (right disk).
    ``radii_m``: (4,) float64, m: ρ_1 (keep inside) and ρ_2..ρ_4 (keep outside).
    The arrays are stored read-only.
    """

    offsets_m: np.ndarray
    radii_m: np.ndarray
    beta_rad: float
    radius_m: float
    kappa: float
    construction: str

    def __post_init__(self) -> None:
        off = np.array(self.offsets_m, dtype=float)
        rad = np.array(self.radii_m, dtype=float)
        if off.shape != (4, 2):
            raise FovError(f"VirtualPoints.offsets_m must have shape (4, 2), got {off.shape}")
        if rad.shape != (4,):
            raise FovError(f"VirtualPoints.radii_m must have shape (4,), got {rad.shape}")
        if not (np.all(np.isfinite(off)) and np.all(np.isfinite(rad)) and np.all(rad > 0)):
            raise FovError("VirtualPoints offsets must be finite and radii finite and > 0 m")
        if self.construction not in CONSTRUCTIONS and self.construction != "custom":
            raise FovError(
                f"VirtualPoints.construction must be one of {CONSTRUCTIONS} or 'custom', "
                f"got {self.construction!r}"
            )
        off.setflags(write=False)
        rad.setflags(write=False)
        object.__setattr__(self, "offsets_m", off)
        object.__setattr__(self, "radii_m", rad)
        object.__setattr__(self, "beta_rad", float(self.beta_rad))
        object.__setattr__(self, "radius_m", float(self.radius_m))
        object.__setattr__(self, "kappa", float(self.kappa))

    def __repr__(self) -> str:
        return (
            f"VirtualPoints(construction={self.construction!r}, beta_rad={self.beta_rad:.6g}, "
            f"radius_m={self.radius_m:.6g}, kappa={self.kappa:.6g}, "
            f"offsets_m={self.offsets_m.tolist()}, radii_m={self.radii_m.tolist()})"
        )


def kappa_min(beta_rad: float) -> float:
    """Smallest κ (exclusive) for which the chord construction is a subset of the sector.

    The rear gap half-width g = 2δ − γ must be < 90°, i.e. δ < π/4 + γ/2, i.e.
    κ > 1 / (2 sin(π/4 + β/4)). Equals 1/2 at β = 180°, ≈ 0.65 at β = 20°.
    """
    beta = _check_beta(beta_rad)
    return 0.5 / math.sin(math.pi / 4 + beta / 4)


def virtual_points(
    beta_rad: float, radius_m: float, *, kappa: float = 1.0, construction: str = "chord"
) -> VirtualPoints:
    """Virtual points (sector frame) of s̃ for a sector of central angle ``beta_rad`` (rad,
    in (0, π]) and radius ``radius_m`` (m, > 0); see the module docstring for the formulas.

    ``kappa`` (≥ 1/2, chord only) scales the side disks: r_s = κ ρ_s. Raises
    :class:`FovError` (a ``ValueError``) naming the bad argument, and for combinations that
    would not give s̃ ⊆ s (chord: κ too close to 1/2 for this β; lens: β < 60°).
    """
    beta = _check_beta(beta_rad)
    rho = _check_radius(radius_m)
    k = _check_kappa(kappa)
    if construction == "chord":
        gamma = beta / 2.0
        delta = math.asin(1.0 / (2.0 * k))
        g = 2.0 * delta - gamma
        if g >= math.pi / 2 - _G_GUARD_RAD:
            raise FovError(
                f"kappa={k!r} is too small for beta_rad={beta!r} in the chord construction: "
                f"the side disks leave a rear gap of ±{math.degrees(g):.2f}° that no rear disk "
                f"through the apex can cover, so s̃ would not lie inside the sector; "
                f"use kappa > {kappa_min(beta):.4f}"
            )
        phi = gamma + math.pi / 2 - delta
        r_s = k * rho
        r_b = (rho / (2.0 * math.cos(g)) if g > 0 else rho / 2.0) * (1.0 + REAR_MARGIN)
        offsets = [
            (0.0, 0.0),
            (r_s * math.cos(phi), r_s * math.sin(phi)),
            (-r_b, 0.0),
            (r_s * math.cos(phi), -r_s * math.sin(phi)),
        ]
        radii = [rho, r_s, r_b, r_s]
    elif construction == "lens":
        if beta < _LENS_MIN_BETA_RAD - 1e-12:
            raise FovError(
                f"construction='lens' is a 60° lens and does not fit inside a sector of "
                f"beta_rad={beta!r} (< π/3); use construction='chord'"
            )
        offsets = [(0.0, 0.0), (0.0, rho), (-rho, 0.0), (0.0, -rho)]
        radii = [rho, rho, rho, rho]
    else:
        raise FovError(f"construction must be one of {CONSTRUCTIONS}, got {construction!r}")
    return VirtualPoints(
        offsets_m=np.array(offsets),
        radii_m=np.array(radii),
        beta_rad=beta,
        radius_m=rho,
        kappa=k,
        construction=construction,
    )


def rotation(theta_rad: float) -> np.ndarray:
    """(2, 2) rotation matrix R(θ) taking sector-frame vectors to the world frame."""
    th = float(theta_rad)
    if not math.isfinite(th):
        raise FovError(f"theta_rad must be finite, got {theta_rad!r}")
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s], [s, c]])


def world_offsets(vp: VirtualPoints, theta_rad: float) -> np.ndarray:
    """(4, 2) offsets R(θ) o_q of the virtual points from the apex, world (ENU) frame, m."""
    return vp.offsets_m @ rotation(theta_rad).T


# ----------------------------------------------------------------------------- membership


def _to_sector_frame(points_m: np.ndarray, apex_m: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Points (..., 2) expressed in the sector frame: Rᵀ(θ) (x − apex)."""
    d = points_m - apex_m
    c, s = np.cos(theta), np.sin(theta)
    px = c * d[..., 0] + s * d[..., 1]
    py = c * d[..., 1] - s * d[..., 0]
    return np.stack(np.broadcast_arrays(px, py), axis=-1)


def in_sector(
    points_m: object, apex_m: object, theta_rad: object, beta_rad: float, radius_m: float
) -> np.ndarray:
    """Membership of points in the true sector s(apex, θ, β, ρ_s) (closed set).

    ``points_m``: (..., 2) m, world; ``apex_m``: (2,) m (or broadcastable (..., 2));
    ``theta_rad``: sector orientation (scalar, or broadcastable with ``points_m[..., 0]``).
    Returns a bool array of the broadcast shape ``(...)``.
    """
    pts = _points(points_m)
    apex = _points(apex_m, "apex_m")
    theta = _angle(theta_rad)
    beta = _check_beta(beta_rad)
    rho = _check_radius(radius_m)
    d = pts - apex
    r = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    along = d[..., 0] * np.cos(theta) + d[..., 1] * np.sin(theta)
    return (r <= rho) & (along >= r * math.cos(beta / 2.0))


def in_sector_xy(  # noqa: PLR0917 - the per-step fast path, positional for speed
    dx_m: float, dy_m: float, cos_theta: float, sin_theta: float, cos_half_beta: float,
    radius_m: float,
) -> bool:
    """:func:`in_sector` for one point in plain floats (the agent's per-step path).

    (dx_m, dy_m) = x − apex, world frame, m; (cos_theta, sin_theta) the sector axis h;
    cos_half_beta = cos(β/2); radius_m = ρ_s. The same expressions as :func:`in_sector`.
    """
    r = math.sqrt(dx_m * dx_m + dy_m * dy_m)
    return r <= radius_m and (dx_m * cos_theta + dy_m * sin_theta) >= r * cos_half_beta


def _margins_sector_frame(p: np.ndarray, offsets: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Margins (..., 4) of sector-frame points p (..., 2); offsets (..., 4, 2), radii (..., 4)."""
    if offsets.shape == (4, 2):
        # One sector for all points: four flat passes, no (..., 4, 2) temporary.
        px, py = p[..., 0], p[..., 1]
        out = np.empty((*p.shape[:-1], 4))
        for q in range(4):
            dx = px - offsets[q, 0]
            dy = py - offsets[q, 1]
            out[..., q] = np.sqrt(dx * dx + dy * dy) - radii[q]
    else:
        diff = p[..., None, :] - offsets
        out = np.sqrt(np.einsum("...k,...k->...", diff, diff)) - radii
    out[..., 0] = -out[..., 0]
    return out


def margins_m(points_m: object, apex_m: object, theta_rad: object, vp: VirtualPoints) -> np.ndarray:
    """Per-constraint margins (..., 4), m, positive on the safe side::

        m_1 = ρ_1 − d_1,   m_q = d_q − ρ_q  (q = 2, 3, 4),   d_q = ‖x − x_i^q‖

    ``points_m`` (..., 2) m world; ``apex_m`` (2,) (or broadcastable); ``theta_rad`` the
    sector's world orientation (scalar or broadcastable). x ∈ s̃ ⇔ all four margins ≥ 0.
    """
    if not isinstance(vp, VirtualPoints):
        raise FovError(f"vp must be a VirtualPoints, got {type(vp).__name__}")
    pts = _points(points_m)
    apex = _points(apex_m, "apex_m")
    theta = _angle(theta_rad)
    p = _to_sector_frame(pts, apex, theta)
    return _margins_sector_frame(p, vp.offsets_m, vp.radii_m)


def in_approx(points_m: object, apex_m: object, theta_rad: object, vp: VirtualPoints) -> np.ndarray:
    """Membership (...) bool of points (..., 2) in s̃: all four :func:`margins_m` ≥ 0."""
    return np.all(margins_m(points_m, apex_m, theta_rad, vp) >= 0.0, axis=-1)


# ----------------------------------------------------------------------------- sectors of a swarm


@dataclass(frozen=True, eq=False)
class SectorGeom:
    """One FOV sector of a UAV: mount angle in the body frame (rad) and its virtual points."""

    mount_rad: float
    vp: VirtualPoints

    def __post_init__(self) -> None:
        mount = float(self.mount_rad)
        if not math.isfinite(mount):
            raise FovError(f"SectorGeom.mount_rad must be finite, got {self.mount_rad!r}")
        if not isinstance(self.vp, VirtualPoints):
            raise FovError(f"SectorGeom.vp must be a VirtualPoints, got {type(self.vp).__name__}")
        object.__setattr__(self, "mount_rad", mount)


@dataclass(frozen=True, eq=False)
class SectorTable:
    """Every sector of the sensing agent, evaluated for P (sensing, target) pairs.

    ``pairs``: (P, 2) int, 0-based (i, j), i senses j. ``K`` is the largest sector count.
    ``present``: (P, K) bool, agent i has a sector in that slot.
    ``margins_m``: (P, K, 4) m, see :func:`margins_m` (NaN where not present).
    ``inside``: (P, K) bool, x_j ∈ s̃ of that sector (False where not present).
    ``axis_error_rad``: (P, K) |angle between x_j − x_i and the sector axis| in [0, π]
    (inf where not present).
    """

    pairs: np.ndarray
    present: np.ndarray
    margins_m: np.ndarray
    inside: np.ndarray
    axis_error_rad: np.ndarray

    def choice(self) -> np.ndarray:
        """(P,) int: the sector assigned at t₀, the containing sector with the nearest axis
        (lowest slot index on exact ties); −1 where x_j is in no s̃ of agent i."""
        if self.inside.shape[1] == 0:
            return np.full(self.inside.shape[0], -1, dtype=int)
        err = np.where(self.inside, self.axis_error_rad, np.inf)
        best = np.argmin(err, axis=1)
        return np.where(np.any(self.inside, axis=1), best, -1).astype(int)

    def chosen_margins_m(self) -> np.ndarray:
        """(P, 4) margins in the chosen sector (NaN rows where none)."""
        k = self.choice()
        out = np.full((k.shape[0], 4), np.nan)
        ok = k >= 0
        out[ok] = self.margins_m[np.nonzero(ok)[0], k[ok]]
        return out


def _check_swarm(
    pos_m: object, yaw_rad: object, sectors: Sequence[Sequence[SectorGeom]]
) -> tuple[np.ndarray, np.ndarray]:
    pos = _points(pos_m, "pos_m")
    if pos.ndim != 2:
        raise FovError(f"pos_m must have shape (n, 2), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise FovError("pos_m must be finite")
    n = pos.shape[0]
    yaw = np.asarray(yaw_rad, dtype=float)
    if yaw.shape != (n,):
        raise FovError(f"yaw_rad must have shape (n,) = ({n},), got {yaw.shape}")
    if not np.all(np.isfinite(yaw)):
        raise FovError("yaw_rad must be finite")
    if len(sectors) != n:
        raise FovError(
            f"sectors must hold one sequence of SectorGeom per agent ({n}), got {len(sectors)}"
        )
    for i, secs in enumerate(sectors):
        for k, sg in enumerate(secs):
            if not isinstance(sg, SectorGeom):
                raise FovError(f"sectors[{i}][{k}] must be a SectorGeom, got {type(sg).__name__}")
    return pos, yaw


def _check_pairs(pairs: object, n: int, name: str = "edges") -> np.ndarray:
    arr = np.asarray(pairs)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=int)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise FovError(f"{name} must have shape (E, 2) of 0-based agent indices, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.equal(np.mod(arr, 1), 0)):
            raise FovError(f"{name} must hold integer agent indices")
        arr = arr.astype(int)
    arr = arr.astype(int)
    bad = np.nonzero((arr < 0) | (arr >= n))[0]
    if bad.size:
        e = int(bad[0])
        raise FovError(f"{name}[{e}] = {tuple(arr[e].tolist())} names an agent outside 0..{n - 1}")
    loops = np.nonzero(arr[:, 0] == arr[:, 1])[0]
    if loops.size:
        e = int(loops[0])
        raise FovError(
            f"{name}[{e}] = {tuple(arr[e].tolist())} is a self-loop (an agent cannot sense itself)"
        )
    return arr


def sector_table(
    pos_m: object, yaw_rad: object, sectors: Sequence[Sequence[SectorGeom]], pairs: object
) -> SectorTable:
    """Evaluate every sector of i for each pair (i, j), vectorised over pairs.

    ``pos_m`` (n, 2) m world; ``yaw_rad`` (n,); ``sectors[i]`` the SectorGeom list of agent i
    (world orientation yaw_i + mount); ``pairs`` (P, 2) int 0-based (i senses j).
    """
    pos, yaw = _check_swarm(pos_m, yaw_rad, sectors)
    n = pos.shape[0]
    pr = _check_pairs(pairs, n, "pairs")
    p_count = pr.shape[0]
    k_max = max((len(s) for s in sectors), default=0)
    present = np.zeros((p_count, k_max), dtype=bool)
    margins = np.full((p_count, k_max, 4), np.nan)
    axis_err = np.full((p_count, k_max), np.inf)
    if p_count == 0 or k_max == 0:
        return SectorTable(pr, present, margins, present.copy(), axis_err)
    # Pad the per-agent sector lists into arrays so that each slot is one vectorised pass.
    mount = np.zeros((n, k_max))
    has = np.zeros((n, k_max), dtype=bool)
    offs = np.zeros((n, k_max, 4, 2))
    radii = np.ones((n, k_max, 4))
    for i, secs in enumerate(sectors):
        for k, sg in enumerate(secs):
            mount[i, k] = sg.mount_rad
            has[i, k] = True
            offs[i, k] = sg.vp.offsets_m
            radii[i, k] = sg.vp.radii_m
    tails, heads = pr[:, 0], pr[:, 1]
    d = pos[heads] - pos[tails]
    bearing = np.arctan2(d[:, 1], d[:, 0])
    for k in range(k_max):
        rows = np.nonzero(has[tails, k])[0]
        if rows.size == 0:
            continue
        ti = tails[rows]
        theta = yaw[ti] + mount[ti, k]
        p = _to_sector_frame(pos[heads[rows]], pos[ti], theta)
        margins[rows, k] = _margins_sector_frame(p, offs[ti, k], radii[ti, k])
        present[rows, k] = True
        axis_err[rows, k] = np.abs(np.angle(np.exp(1j * (bearing[rows] - theta))))
    inside = present & np.all(np.nan_to_num(margins, nan=-1.0) >= 0.0, axis=-1)
    return SectorTable(pr, present, margins, inside, axis_err)


def assign_sectors(
    pos_m: object, yaw_rad: object, sectors: Sequence[Sequence[SectorGeom]], edges: object
) -> np.ndarray:
    """Sector index per edge at t₀ (MATH.md §2): the sector of i whose s̃ holds x_j, the
    nearest axis winning where several do.

    ``pos_m`` (n, 2) m world; ``yaw_rad`` (n,); ``sectors`` one SectorGeom sequence per agent;
    ``edges`` (E, 2) int 0-based (i senses j). Returns (E,) int indices into ``sectors[i]``.
    Raises :class:`SectorAssignmentError` naming the first edge whose target is in no s̃.
    """
    table = sector_table(pos_m, yaw_rad, sectors, edges)
    k = table.choice()
    missing = np.nonzero(k < 0)[0]
    if missing.size:
        e = int(missing[0])
        i, j = (int(v) for v in table.pairs[e])
        pres = table.present[e]
        if not np.any(pres):
            why = f"agent {i} has no sectors"
        else:
            worst = np.nanmin(table.margins_m[e][pres], axis=-1)
            why = f"best sector's smallest margin is {float(np.max(worst)):.3f} m"
        raise SectorAssignmentError(
            f"edge {e} ({i}, {j}) (0-based, {i} senses {j}): target {j} is in no s̃ of agent "
            f"{i}'s sectors ({why})",
            edge=(i, j),
            index=e,
        )
    return k


# ----------------------------------------------------------------------------- IoU


def iou_closed_form(beta_rad: float, kappa: float = 1.0) -> float:
    """IoU(s̃, s) = 1 − κ² (2δ − sin 2δ) / γ of the chord construction, δ = arcsin(1/(2κ)).

    s̃ is the sector minus two circular segments of the side disks (central angle 2δ, radius
    κ ρ_s); the formula holds while they do not overlap, δ ≤ γ = β/2 — otherwise
    :class:`FovError`. Independent of ρ_s.
    """
    beta = _check_beta(beta_rad)
    k = _check_kappa(kappa)
    gamma = beta / 2.0
    delta = math.asin(1.0 / (2.0 * k))
    if delta > gamma + 1e-15:
        raise FovError(
            f"the closed-form IoU needs arcsin(1/(2 kappa)) <= beta/2; kappa={k!r}, "
            f"beta_rad={beta!r} give δ = {math.degrees(delta):.2f}° > γ = "
            f"{math.degrees(gamma):.2f}° (side disks overlap): use iou_monte_carlo"
        )
    return 1.0 - k * k * (2.0 * delta - math.sin(2.0 * delta)) / gamma


def iou_monte_carlo(vp: VirtualPoints, n: int, rng: np.random.Generator) -> float:
    """Monte-Carlo IoU |s̃ ∩ s| / |s̃ ∪ s| from ``n`` uniform samples of the disk of radius
    max(ρ_s, ρ_1) about the apex (which holds both sets). Standard error ≈ sqrt(p(1−p)/n')."""
    if not isinstance(vp, VirtualPoints):
        raise FovError(f"vp must be a VirtualPoints, got {type(vp).__name__}")
    n = int(n)
    if n <= 0:
        raise FovError(f"n must be a positive sample count, got {n}")
    r_max = max(vp.radius_m, float(vp.radii_m[0]))
    r = r_max * np.sqrt(rng.random(n))
    phi = rng.uniform(-math.pi, math.pi, n)
    pts = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)
    s = in_sector(pts, (0.0, 0.0), 0.0, vp.beta_rad, vp.radius_m)
    a = in_approx(pts, (0.0, 0.0), 0.0, vp)
    union = int(np.count_nonzero(s | a))
    if union == 0:
        return 0.0
    return int(np.count_nonzero(s & a)) / union
