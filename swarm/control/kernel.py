"""The per-agent fast path of the law: plain Python floats, one agent, its k edges.

The same floating-point expressions as the vectorised reference in
:mod:`swarm.control.law`, in the same order, so the two agree bit for bit per term (a
test checks it on random configurations). On arrays of 4 points plain floats are several
times faster than numpy: this runs in the agent's uwb -> cmd path.

An edge's four virtual points come as their world offsets ``wo`` (8,), R(θ)o_q flattened
(m), and radii ``rad`` (4,), ρ_q (m), q = 1..4 in order; the clamp is ε = eps_frac·ρ_q².
The first point keeps j inside its disk (s ≤ −ε), the other three keep j outside theirs
(s ≥ ε). The point term is written once (``_POINT_TERM``) and unrolled over the four
points when this module is imported.

Pure: numpy and the standard library only.
"""

from __future__ import annotations

import linecache
import math
from collections.abc import Callable, Sequence

import numpy as np

from swarm.control.params import MAX_LIMITER_DT_S, ControlParams, checked_array

__all__ = [
    "agent_command",
    "clip_speed",
    "collision_xy",
    "edge_terms_xy",
    "margins_xy",
    "saturate_xy",
]

# The law's term of one virtual point q of edge i→j, written once. The fast path runs it
# unrolled over q = 1..4 (a loop over the points costs ~10 % of an agent's step at k ≥ 10,
# in loop overhead and index arithmetic); :func:`_unrolled` writes that unrolled function
# from this expression, in the same order as law.py's (q1 keeps j inside its disk, s ≤ −ε;
# q2..q4 keep it outside, s ≥ ε).
_POINT_TERM = """
    dx{q} = (px + wo[{ix}]) - tx
    dy{q} = (py + wo[{iy}]) - ty
    d2{q} = dx{q} * dx{q} + dy{q} * dy{q}
    r2 = rad[{i}] * rad[{i}]
    s{q} = d2{q} - r2
    e = eps_frac * r2
    if s{q} {beyond} {bound}:
        s{q} = {bound}
        clamped = True
    ss{q} = s{q} * s{q}
    c{q} = 4.0 / (ss{q} * s{q})"""

_EDGE_TERMS_DOC = """One edge i→j: (Σ_q coef·diff_x, Σ_q coef·diff_y, Σ_q V^q, clamped, d²[4]).

    (px, py) the sensing agent, (tx, ty) the target (ENU m); wo (8,) the four points'
    world offsets R(θ)o_q flattened (m), rad (4,) their radii ρ_q (m), the clamp
    ε = eps_frac·ρ_q². coef = 4/s³ with the clamped s, so ∇V = −(gx, gy) (see
    :func:`swarm.control.law.fov_gradient`); d² (m²) the squared distances
    ‖x_i^q − x_j‖² (for the margins). Written by :func:`_unrolled` from ``_POINT_TERM``.
    """


def _unrolled() -> Callable[..., tuple[float, float, float, bool, tuple[float, ...]]]:
    """:func:`edge_terms_xy`, the point term unrolled over q = 1..4 and compiled once.

    Its source is registered with :mod:`linecache`, so tracebacks and debuggers show it.
    """
    terms = "".join(
        _POINT_TERM.format(q=q, ix=2 * (q - 1), iy=2 * q - 1, i=q - 1,
                           beyond=">" if q == 1 else "<", bound="-e" if q == 1 else "e")
        for q in (1, 2, 3, 4)
    )
    source = (
        "def edge_terms_xy(px, py, tx, ty, wo, rad, eps_frac):\n"
        "    clamped = False"
        + terms
        + "\n    gx = ((c1 * dx1 + c2 * dx2) + c3 * dx3) + c4 * dx4"
        "\n    gy = ((c1 * dy1 + c2 * dy2) + c3 * dy3) + c4 * dy4"
        "\n    energy = ((1.0 / ss1 + 1.0 / ss2) + 1.0 / ss3) + 1.0 / ss4"
        "\n    return gx, gy, energy, clamped, (d21, d22, d23, d24)\n"
    )
    filename = f"<{__name__}: edge_terms_xy, generated>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    namespace: dict[str, object] = {}
    exec(compile(source, filename, "exec"), namespace)  # our own template, no input
    fn = namespace["edge_terms_xy"]
    fn.__module__ = __name__  # type: ignore[attr-defined]
    fn.__qualname__ = "edge_terms_xy"  # type: ignore[attr-defined]
    fn.__doc__ = _EDGE_TERMS_DOC
    return fn  # type: ignore[return-value]


edge_terms_xy = _unrolled()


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


def clip_speed(ux: float, uy: float, v_max_mps: float) -> tuple[float, float, bool]:
    """A planar velocity (m/s, any frame) clipped to speed v_max_mps: (ux, uy, limited).

    A non-finite component gives zero (limited): a NaN must never reach a vehicle.
    """
    if not (math.isfinite(ux) and math.isfinite(uy)):
        return 0.0, 0.0, True
    nrm = math.sqrt(ux * ux + uy * uy)
    if nrm > v_max_mps:
        f = v_max_mps / nrm
        return ux * f, uy * f, True
    return ux, uy, False


def saturate_xy(  # noqa: PLR0917 - the fast path
    ux: float, uy: float, upx: float, upy: float, dt_s: float, params: ControlParams
) -> tuple[float, float, bool]:
    """Plain-float :func:`swarm.control.law.saturate_flags` for one agent: (ux, uy, limited)."""
    ux, uy, limited = clip_speed(ux, uy, params.v_max_mps)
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
        gx, gy, _, _, _ = edge_terms_xy(px, py, tx, ty, off[e], rad[e], eps_frac)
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

