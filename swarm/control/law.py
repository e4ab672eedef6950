"""The vectorised control law: the reference implementation (MATH.md §3).

FOV barriers per edge and virtual point (:func:`fov_gradient`, :func:`fov_potential`),
collision avoidance per pair (:func:`collision_terms`, pairs from :func:`grid_pairs`),
saturation (:func:`saturate_flags`) and the law for every agent at once
(:func:`swarm_command_detail`, used by the batch simulator). Arrays in the world ENU
frame, metres and seconds; shapes in each docstring. The per-agent fast path
(:mod:`swarm.control.kernel`) evaluates the same expressions on plain floats.

Pure: numpy and the standard library only; no clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from swarm.control.params import MAX_LIMITER_DT_S, ControlError, ControlParams, checked_array

__all__ = [
    "FovGradient",
    "SwarmTerms",
    "collision_terms",
    "fov_gradient",
    "fov_potential",
    "grid_pairs",
    "saturate",
    "saturate_flags",
    "swarm_command",
    "swarm_command_detail",
]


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
    pi = checked_array("pos_i_m", pos_i_m, (2,))
    pj = checked_array("pos_j_m", pos_j_m, (None, 2))
    k = pj.shape[0]
    off = checked_array("offsets_world_m", offsets_world_m, (k, 4, 2))
    rad = checked_array("radii_m", radii_m, (k, 4))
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
    d = checked_array("diff_m", diff_m, (None, 2))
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
        p = checked_array("pos_m", pos_m, (None, 2))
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
        off = checked_array("offsets_world_m", offsets_world_m, (E, 4, 2))
        rad = checked_array("radii_m", radii_m, (E, 4))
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
        u += checked_array("u_ref_mps", u_ref_mps, (n, 2)) if check else u_ref_mps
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


