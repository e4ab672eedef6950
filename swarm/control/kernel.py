"""The per-agent fast path of the law: plain Python floats, one agent, its k edges.

The same floating-point expressions as the vectorised reference in
:mod:`swarm.control.law`, in the same order, so the two agree bit for bit per term (a
test checks it on random configurations). On arrays of 4 points plain floats are several
times faster than numpy: this runs in the agent's uwb -> cmd path.

Each edge's four virtual points come as one flat list *points* (12,) of
``(ox, oy, rho)`` triples, q = 1..4 in order: (ox, oy) the world offset R(θ)o_q (m) and
rho = ρ_q (m); the clamp is ε = eps_frac·ρ_q². The first point keeps j inside its disk
(s ≤ −ε), the other three keep j outside theirs (s ≥ ε). :func:`edge_points_xy` builds
them (the controller once per yaw, :func:`agent_command` per call). Flat, not four
tuples: building the tuples cost ~0.5 us per edge, more than the loop over the points.

Pure: numpy and the standard library only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from swarm.control.params import MAX_LIMITER_DT_S, ControlParams, checked_array

__all__ = [
    "Points",
    "agent_command",
    "collision_xy",
    "edge_points_xy",
    "edge_terms_xy",
    "margins_xy",
    "saturate_xy",
]

#: The four virtual points of an edge, flat: (ox, oy, ρ) × 4; see the module docstring.
Points = list[float]

_OUTER = (3, 6, 9)  # where the points q = 2..4 start in a flat Points


def edge_points_xy(wo: Sequence[float], rad: Sequence[float]) -> Points:
    """The four points of one edge from its world offsets ``wo`` (8,) flattened (m) and
    radii ``rad`` (4,) (m)."""
    return [wo[0], wo[1], rad[0], wo[2], wo[3], rad[1],
            wo[4], wo[5], rad[2], wo[6], wo[7], rad[3]]


def edge_terms_xy(  # noqa: PLR0917 - the fast path
    px: float, py: float, tx: float, ty: float, points: Sequence[float], eps_frac: float
) -> tuple[float, float, float, bool, list[float]]:
    """One edge i→j: (Σ_q coef·diff_x, Σ_q coef·diff_y, energy Σ_q V^q, clamped, d²[4]).

    (px, py) the sensing agent, (tx, ty) the target (ENU m); coef = 4/s³ with the clamped
    s, so ∇V = −(gx, gy) (see :func:`swarm.control.law.fov_gradient`); d² (m²) the squared
    distances ‖x_i^q − x_j‖² (for the margins).
    """
    rho = points[2]  # q = 1 keeps j inside: s ≤ −ε
    dx = (px + points[0]) - tx
    dy = (py + points[1]) - ty
    d2 = dx * dx + dy * dy
    r2 = rho * rho
    s = d2 - r2
    eps = eps_frac * r2
    clamped = s > -eps
    if clamped:
        s = -eps
    ss = s * s
    c = 4.0 / (ss * s)
    gx = c * dx
    gy = c * dy
    energy = 1.0 / ss
    d2s = [d2]
    for q in _OUTER:  # q = 2..4 keep j outside: s ≥ ε
        rho = points[q + 2]
        dx = (px + points[q]) - tx
        dy = (py + points[q + 1]) - ty
        d2 = dx * dx + dy * dy
        r2 = rho * rho
        s = d2 - r2
        eps = eps_frac * r2
        if s < eps:
            s = eps
            clamped = True
        ss = s * s
        c = 4.0 / (ss * s)
        gx += c * dx
        gy += c * dy
        energy += 1.0 / ss
        d2s.append(d2)
    return gx, gy, energy, clamped, d2s


def margins_xy(d2s: Sequence[float], rad: Sequence[float]) -> list[float]:
    """Margins (m, > 0 on the safe side) from an edge's d²[4] and radii ρ[4]:
    ρ_1 − d_1 and d_q − ρ_q (q = 2..4), as :func:`swarm.fov.margins_m` defines them."""
    return [
        rad[0] - math.sqrt(d2s[0]),
        math.sqrt(d2s[1]) - rad[1],
        math.sqrt(d2s[2]) - rad[2],
        math.sqrt(d2s[3]) - rad[3],
    ]


def collision_xy(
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


def saturate_xy(  # noqa: PLR0917 - the fast path
    ux: float, uy: float, upx: float, upy: float, dt_s: float, params: ControlParams
) -> tuple[float, float, bool]:
    """Plain-float :func:`swarm.control.law.saturate_flags` for one agent: (ux, uy, limited)."""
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
    """Raw command (2,) m/s of one agent, before saturation (MATH.md §3), on this fast path.

    pos_m (2,) own position; nbr_pos_m (k,2) its out-neighbours (the targets of its k
    edges, in edge order); offsets_world_m (k,4,2) the virtual-point offsets of the
    assigned sectors rotated into ENU; radii_m (k,4); others_pos_m (c,2) every other
    agent considered for collision avoidance (only those within R_c act; ignored when
    params.collision is False); u_ref_mps (2,) added as is (leader reference);
    attraction: (target position (2,), gain k) pairs adding k·(x_j − x_i).
    All ENU metres.
    """
    p = checked_array("pos_m", pos_m, (2,))
    nb = checked_array("nbr_pos_m", nbr_pos_m, (None, 2))
    k = nb.shape[0]
    off = checked_array("offsets_world_m", offsets_world_m, (k, 4, 2)).reshape(k, 8).tolist()
    rad = checked_array("radii_m", radii_m, (k, 4)).tolist()
    oth = checked_array("others_pos_m", others_pos_m, (None, 2)).tolist()
    px, py = float(p[0]), float(p[1])
    eps_frac = params.eps_frac
    ux = 0.0
    uy = 0.0
    kf = params.k_fov
    for e, (tx, ty) in enumerate(nb.tolist()):
        points = edge_points_xy(off[e], rad[e])
        gx, gy, _, _, _ = edge_terms_xy(px, py, tx, ty, points, eps_frac)
        ux = ux + kf * gx
        uy = uy + kf * gy
    if params.collision and oth:
        cx, cy, _ = collision_xy(px, py, oth, params)
        ux = ux + cx
        uy = uy + cy
    if attraction:
        ax = 0.0
        ay = 0.0
        for tgt, gain in attraction:
            t = checked_array("attraction target", tgt, (2,))
            ax = ax + float(gain) * (float(t[0]) - px)
            ay = ay + float(gain) * (float(t[1]) - py)
        ux = ux + ax
        uy = uy + ay
    if u_ref_mps is not None:
        r = checked_array("u_ref_mps", u_ref_mps, (2,))
        ux = ux + float(r[0])
        uy = uy + float(r[1])
    return np.array([ux, uy])

