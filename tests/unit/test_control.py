"""Unit tests of the swarm/control/ package: barrier gradients, clamp, collision term, the two
command entry points, saturation, filter, references, grid pair finder, AgentController."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from swarm import control as C
from swarm import fov
from swarm.control.kernel import saturate_xy

PARAMS = C.ControlParams()
finite = st.floats(allow_nan=False, allow_infinity=False)


def _num_grad(f, x: np.ndarray, h: float) -> np.ndarray:
    g = np.zeros(2)
    for a in range(2):
        e = np.zeros(2)
        e[a] = h
        g[a] = (f(x + e) - f(x - e)) / (2 * h)
    return g


# --------------------------------------------------------------- FOV barriers


@settings(max_examples=150, deadline=None)
@given(
    beta_deg=st.floats(30.0, 180.0),
    rho=st.floats(2.0, 10.0),
    theta=st.floats(-math.pi, math.pi),
    u=st.floats(0.05, 0.95),
    w=st.floats(-0.95, 0.95),
    q=st.integers(0, 3),
)
def test_fov_gradient_matches_finite_differences(beta_deg, rho, theta, u, w, q):  # noqa: PLR0917
    vp = fov.virtual_points(math.radians(beta_deg), rho)
    # a target in polar coordinates inside the sector
    ang = theta + w * math.radians(beta_deg) / 2
    pj = np.array([[u * rho * math.cos(ang), u * rho * math.sin(ang)]])
    off = fov.world_offsets(vp, theta)[None]
    rad = vp.radii_m[None]
    pi = np.zeros(2)
    g = C.fov_gradient(pi, pj, off, rad, PARAMS.eps_frac)
    # only on the safe side, away from the clamp (the potential is smooth there)
    s = g.s_m2[0, q]
    eps = PARAMS.eps_frac * vp.radii_m[q] ** 2
    assume(s < -3 * eps if q == 0 else s > 3 * eps)
    energy = g.energy[0, q]
    assume(energy < 1e6)

    def f(x):
        return C.fov_potential(x, pj, off, rad, PARAMS.eps_frac)[0, q]

    h = 1e-6 * max(1.0, rho)
    num = _num_grad(f, pi, h)
    np.testing.assert_allclose(g.grad_m[0, q], num, rtol=1e-4, atol=1e-9 * max(1.0, abs(energy)))
    # and the closed form V = 1/s²
    assert energy == pytest.approx(1.0 / s**2, rel=1e-12)


def test_fov_gradient_closed_form_example():
    # β = 90°, ρ = 8, θ = 0; target at (4, 0): d_1 = 4 → s_1 = 16 − 64 = −48.
    vp = fov.virtual_points(math.pi / 2, 8.0)
    g = C.fov_gradient(np.zeros(2), [[4.0, 0.0]], vp.offsets_m[None], vp.radii_m[None])
    # ∇V^1 = −4 (x_i − x_j)/s³ = −4·(−4, 0)/(−48)³
    np.testing.assert_allclose(g.grad_m[0, 0], [16.0 / (-48.0) ** 3, 0.0], rtol=1e-14)
    assert not g.clamped.any()


def _u_fov(pi, pj, off, rad, q=None):
    """−k ∇V (the FOV part of the command) for one edge, optionally a single point q."""
    g = C.fov_gradient(pi, pj, off, rad, PARAMS.eps_frac).grad_m[0]
    return -PARAMS.k_fov * (g.sum(axis=0) if q is None else g[q])


def test_clamp_restores_when_target_crossed_the_rim():
    vp = fov.virtual_points(math.pi / 2, 8.0)
    off, rad = vp.offsets_m[None], vp.radii_m[None]
    pi = np.zeros(2)
    pj = np.array([[8.05, 0.0]])  # just beyond ρ_1: s_1 > 0
    g = C.fov_gradient(pi, pj, off, rad, PARAMS.eps_frac)
    assert g.s_m2[0, 0] > 0 and g.clamped[0, 0]
    u1 = _u_fov(pi, pj, off, rad, q=0)
    assert u1 @ (pj[0] - pi) > 0, "clamped q1 gradient must pull i toward j"
    # without the clamp the raw formula pushes i away: the test can tell them apart
    s = g.s_m2[0, 0]
    raw = -PARAMS.k_fov * (-4 * (pi - pj[0]) / s**3)
    assert raw @ (pj[0] - pi) < 0


@pytest.mark.parametrize("q", [1, 2, 3])
def test_clamp_restores_when_target_entered_an_exclusion_disk(q):
    vp = fov.virtual_points(math.pi / 2, 8.0)
    off, rad = vp.offsets_m[None], vp.radii_m[None]
    pi = np.array([1.0, -2.0])
    centre = pi + vp.offsets_m[q]
    # a target just inside disk q, on the side of the disk facing the sector
    to_axis = np.array([4.0, 0.0]) + pi - centre
    pj = (centre + to_axis / np.linalg.norm(to_axis) * (vp.radii_m[q] - 0.05))[None]
    g = C.fov_gradient(pi, pj, off, rad, PARAMS.eps_frac)
    assert g.s_m2[0, q] < 0 and g.clamped[0, q]
    u = _u_fov(pi, pj, off, rad, q=q)
    # moving i along u moves the disk centre away from j: restores s_q > 0
    assert u @ (centre - pj[0]) > 0
    s = g.s_m2[0, q]
    raw = -PARAMS.k_fov * (-4 * (centre - pj[0]) / s**3)
    assert raw @ (centre - pj[0]) < 0


# --------------------------------------------------------------- collision


def _vc(d2, p: C.ControlParams):
    rc2, rh2 = p.r_c_m**2, p.r_h_m**2
    return p.k_c * (rc2 - d2) ** 2 / (d2 - rh2)


@settings(max_examples=150, deadline=None)
@given(d=st.floats(0.7, 1.98), ang=st.floats(-math.pi, math.pi))
def test_collision_gradient_matches_finite_differences(d, ang):
    xj = np.array([0.3, -0.2])
    xi = xj + d * np.array([math.cos(ang), math.sin(ang)])
    grad, energy, clamped = C.collision_terms((xi - xj)[None], PARAMS)
    assert not clamped[0]
    assert energy[0] == pytest.approx(_vc(d * d, PARAMS), rel=1e-12)

    def f(x):
        dd = x - xj
        return _vc(dd @ dd, PARAMS)

    num = _num_grad(f, xi, 1e-7)
    np.testing.assert_allclose(grad[0], num, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(grad[0]).max()))
    # repulsive: −∇V points from j to i
    assert -grad[0] @ (xi - xj) > 0


def test_collision_zero_beyond_rc_and_guarded_inside_rh():
    diff = np.array([[2.0, 0.0], [2.5, 0.0], [0.3, 0.0], [0.0, 0.0]])
    grad, energy, clamped = C.collision_terms(diff, PARAMS)
    assert np.all(grad[:2] == 0) and np.all(energy[:2] == 0)
    assert clamped[2] and clamped[3]
    assert -grad[2] @ diff[2] > 0  # still pushes apart inside r_h
    assert np.all(grad[3] == 0)  # coincident: no direction, no NaN
    assert np.all(np.isfinite(grad))


# ------------------------------------------------------ agent vs swarm command


def _random_config(rng: np.random.Generator, n: int, box_m: float):
    pos = rng.uniform(-box_m, box_m, size=(n, 2))
    edges = []
    for i in range(n):
        for j in rng.choice(n, size=rng.integers(0, 4), replace=False):
            if j != i and (i, j) not in edges:
                edges.append((i, int(j)))
    edges = np.array(edges, dtype=np.int64).reshape(-1, 2)
    E = edges.shape[0]
    off = np.zeros((E, 4, 2))
    rad = np.zeros((E, 4))
    for e in range(E):
        vp = fov.virtual_points(
            math.radians(rng.uniform(40, 180)), rng.uniform(3, 10), kappa=rng.uniform(0.9, 2)
        )
        off[e] = fov.world_offsets(vp, rng.uniform(-math.pi, math.pi))
        rad[e] = vp.radii_m
    u_ref = np.zeros((n, 2))
    u_ref[0] = rng.normal(size=2)
    att = np.array([[1, 2], [2, 1]], dtype=np.int64)
    gain = np.array([0.8, 0.3])
    return pos, edges, off, rad, u_ref, att, gain


@pytest.mark.parametrize("seed", range(12))
def test_agent_command_equals_swarm_command(seed):
    rng = np.random.default_rng(seed)
    n = 40
    pos, edges, off, rad, u_ref, att, gain = _random_config(rng, n, box_m=5.0)
    terms = C.swarm_command_detail(
        pos, edges, off, rad, PARAMS, u_ref_mps=u_ref, attraction_edges=att, attraction_gain=gain
    )
    assert terms.pairs.shape[0] > 10, "the layout must exercise collision avoidance"
    u_all = C.swarm_command(
        pos, edges, off, rad, PARAMS, u_ref_mps=u_ref, attraction_edges=att, attraction_gain=gain
    )
    np.testing.assert_array_equal(u_all, terms.u_mps)
    for i in range(n):
        mine = np.flatnonzero(edges[:, 0] == i)
        others = np.delete(pos, i, axis=0)
        attraction = [(pos[b], g) for (a, b), g in zip(att, gain, strict=True) if a == i]
        u_i = C.agent_command(
            pos[i],
            pos[edges[mine, 1]].reshape(-1, 2),
            off[mine],
            rad[mine],
            others,
            PARAMS,
            u_ref_mps=u_ref[i],
            attraction=attraction,
        )
        scale = max(1.0, float(np.abs(u_i).max()))
        assert np.abs(u_i - u_all[i]).max() <= 1e-12 * scale, (i, u_i, u_all[i])


def test_swarm_command_without_collision_ignores_close_pairs():
    p = C.ControlParams(collision=False)
    pos = np.array([[0.0, 0.0], [0.5, 0.0]])
    u = C.swarm_command(
        pos, np.zeros((0, 2), dtype=np.int64), np.zeros((0, 4, 2)), np.zeros((0, 4)), p
    )
    assert np.all(u == 0)
    u_on = C.swarm_command(
        pos, np.zeros((0, 2), dtype=np.int64), np.zeros((0, 4, 2)), np.zeros((0, 4)), PARAMS
    )
    assert u_on[0, 0] < 0 < u_on[1, 0]


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="offsets_world_m"):
        C.agent_command(
            np.zeros(2), np.zeros((2, 2)), np.zeros((1, 4, 2)), np.ones((2, 4)), [], PARAMS
        )
    with pytest.raises(ValueError, match="3-D"):
        C.agent_command(
            np.zeros(3), np.zeros((0, 2)), np.zeros((0, 4, 2)), np.ones((0, 4)), [], PARAMS
        )
    with pytest.raises(ValueError, match="nbr_pos_m: contains non-finite"):
        C.agent_command(
            np.zeros(2), [[np.nan, 0]], np.zeros((1, 4, 2)), np.ones((1, 4)), [], PARAMS
        )
    with pytest.raises(ValueError, match="r_h_m"):
        C.ControlParams(r_h_m=3.0)


# ------------------------------------------------------------- grid pairs


def _brute_pairs(pos, r):
    out = []
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            if np.sum((pos[i] - pos[j]) ** 2) < r * r:
                out.append((i, j))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


@pytest.mark.parametrize("seed", range(8))
def test_grid_pairs_equal_brute_force(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 300))
    layout = seed % 3
    if layout == 0:
        pos = rng.uniform(-30, 30, size=(n, 2))
    elif layout == 1:  # clusters, including exact duplicates and negative coordinates
        centres = rng.uniform(-500, -400, size=(5, 2))
        pos = centres[rng.integers(0, 5, n)] + rng.normal(scale=1.0, size=(n, 2))
        pos[: n // 10] = pos[0]
    else:  # on cell boundaries
        pos = np.round(rng.uniform(-10, 10, size=(n, 2)) / 2.0) * 2.0
    pairs, dist = C.grid_pairs(pos, 2.0)
    np.testing.assert_array_equal(pairs, _brute_pairs(pos, 2.0))
    np.testing.assert_allclose(dist, np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1))


def test_grid_pairs_small_inputs():
    assert C.grid_pairs(np.zeros((0, 2)), 1.0)[0].shape == (0, 2)
    assert C.grid_pairs(np.zeros((1, 2)), 1.0)[0].shape == (0, 2)
    pairs, _ = C.grid_pairs(np.zeros((3, 2)), 1.0)
    assert pairs.tolist() == [[0, 1], [0, 2], [1, 2]]


# ------------------------------------------------------------- saturation


def test_saturation_speed_and_accel():
    p = C.ControlParams(v_max_mps=3.0, a_max_mps2=3.0)
    u, sp, ac = C.saturate_flags([[10.0, 0.0]], [[2.95, 0.0]], 0.02, p)
    np.testing.assert_allclose(u, [[3.0, 0.0]])  # speed cap; 3.0 is within a_max·dt = 0.06 of 2.95
    assert sp[0] and not ac[0]
    u, sp, ac = C.saturate_flags([[0.0, 3.0]], [[0.0, 0.0]], 0.02, p)
    np.testing.assert_allclose(u, [[0.0, 0.06]])
    assert ac[0] and not sp[0]
    u, sp, ac = C.saturate_flags([[1.0, 1.0]], [[1.0, 0.99]], 0.02, p)
    np.testing.assert_allclose(u, [[1.0, 1.0]])
    assert not sp[0] and not ac[0]
    # NaN raw command → treated as zero, flagged
    u, sp, _ = C.saturate_flags([[np.nan, 1.0]], [[0.0, 0.0]], 0.02, p)
    assert np.all(u == 0) and sp[0]


@settings(max_examples=200, deadline=None)
@given(
    ux=st.floats(-1e6, 1e6), uy=st.floats(-1e6, 1e6), px=st.floats(-2, 2), py=st.floats(-2, 2),
    dt=st.floats(0, 1),
)  # fmt: skip
def test_saturation_invariants(ux, uy, px, py, dt):
    p = PARAMS
    prev = np.array([px, py])
    assume(np.linalg.norm(prev) <= p.v_max_mps)
    out = C.saturate([ux, uy], prev, dt, p)
    assert np.linalg.norm(out) <= p.v_max_mps * (1 + 1e-12)
    step = p.a_max_mps2 * min(dt, C.MAX_LIMITER_DT_S)
    assert np.linalg.norm(out - prev) <= step * (1 + 1e-12) + 1e-15
    # the plain-float path gives the same numbers
    fx, fy, _ = saturate_xy(ux, uy, px, py, dt, p)
    assert (fx, fy) == (out[0], out[1])


# ---------------------------------------------------------------- filter


def test_ema_step_response_irregular_sampling():
    tau = 0.2
    f = C.EmaFilter(tau)
    f.update([0.0, 0.0], 0)
    rng = np.random.default_rng(3)
    t = 0
    for _ in range(60):
        t += int(rng.integers(5, 40)) * 1_000_000
        x = f.update([1.0, -2.0], t)
        expect = 1.0 - math.exp(-t * 1e-9 / tau)  # independent of the sampling pattern
        np.testing.assert_allclose(x, [expect, -2.0 * expect], rtol=1e-9)
    # repeated/out-of-order time: ignored
    before = f.update([5.0, 5.0], t)
    np.testing.assert_array_equal(before, x)


def test_ema_masks_dropouts_and_estimates_velocity():
    f = C.EmaFilter(0.1)
    dt_ns = 20_000_000
    for k in range(200):
        z = np.array([[0.5 * k * 0.02, 0.0], [1.0, 1.0]])
        valid = np.array([True, k % 2 == 0])
        out = f.update(z, k * dt_ns, valid)
    assert f.vel_mps is not None
    # a ramp at 0.5 m/s: the velocity estimate converges to it, the lag to v·τ (in α terms)
    assert f.vel_mps[0, 0] == pytest.approx(0.5, rel=1e-3)
    np.testing.assert_allclose(out[1], [1.0, 1.0])
    assert f.t_ns is not None and f.t_ns[1] == 198 * dt_ns  # the last valid sample


def test_controller_filter_matches_ema_filter():
    vp = fov.virtual_points(math.pi / 2, 8.0)
    ctl = C.AgentController(
        agent_id="a",
        out_edges=[C.OutEdge("b", vp.offsets_m, vp.radii_m, 0.0)],
        params=PARAMS,
        filter_tau_s=0.2,
    )
    f = C.EmaFilter(0.2)
    rng = np.random.default_rng(5)
    t = 0
    for _ in range(50):
        t += int(rng.integers(10, 30)) * 1_000_000
        z = rng.normal(size=2)
        r = ctl.step(t_ns=t, own_pos_m=z, neighbours_m={"b": (4.0, 0.0)}, yaw_rad=0.0)
        x = f.update(z, t)
        np.testing.assert_array_equal(r.filtered_pos_m, x)
        np.testing.assert_array_equal(r.vel_est_mps, f.vel_mps.reshape(2))


# ------------------------------------------------------------- references


def test_references():
    ref = C.Reference.cosine()
    assert ref.velocity_mps(0.0, (0, 0)).tolist() == [0.0, 1.0]
    np.testing.assert_allclose(ref.velocity_mps(7.5, (0, 0)), [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ref.velocity_mps(15.0, (0, 0)), [0.0, -1.0])
    np.testing.assert_allclose(C.cosine_velocity(15.0), [0.0, -1.0])
    c = C.Reference.constant((0.5, -0.25))
    assert c.velocity_mps(99.0, (3, 4)).tolist() == [0.5, -0.25]
    w = C.Reference.waypoints([(0, 0), (10, 0), (10, 10)], speed_mps=2.0, gain_per_s=0.5)
    np.testing.assert_allclose(w.velocity_mps(1.0, (2.0, 0.0)), [2.0, 0.0])  # on the path
    np.testing.assert_allclose(w.velocity_mps(1.0, (2.0, 1.0)), [2.0, -0.5])  # feedback
    np.testing.assert_allclose(w.velocity_mps(6.0, (10.0, 2.0)), [0.0, 2.0])  # second leg
    np.testing.assert_allclose(w.velocity_mps(100.0, (10.0, 9.0)), [0.0, 0.5])  # hover at end
    with pytest.raises(ValueError, match="kind"):
        C.Reference(kind="spiral")
    with pytest.raises(ValueError, match="waypoints_m"):
        C.Reference(kind="waypoints")


# --------------------------------------------------------- AgentController


def _controller(k=2, **kw):
    vp = fov.virtual_points(math.pi / 2, 8.0)
    mounts = [0.0, math.pi / 2, math.pi, -math.pi / 2]
    edges = [
        C.OutEdge(f"t{e}", vp.offsets_m, vp.radii_m, mounts[e % 4], beta_rad=vp.beta_rad)
        for e in range(k)
    ]
    return C.AgentController(agent_id="me", out_edges=edges, params=PARAMS, **kw), vp, mounts


def test_controller_matches_agent_command_and_fov_diagnostics():
    ctl, vp, mounts = _controller(k=2, filter_tau_s=0.0, attraction={"t1": 0.8})
    yaw = 0.3
    own = np.array([0.2, -0.1])
    nbrs = {"t0": np.array([4.0, 1.8]), "t1": np.array([-1.5, 5.0]), "x": np.array([1.0, 0.3])}
    r = ctl.step(t_ns=10, own_pos_m=own, neighbours_m=nbrs, yaw_rad=yaw)
    off = np.stack([fov.world_offsets(vp, yaw + mounts[e]) for e in range(2)])
    raw = C.agent_command(
        own,
        np.stack([nbrs["t0"], nbrs["t1"]]),
        off,
        np.stack([vp.radii_m] * 2),
        np.stack(list(nbrs.values())),
        PARAMS,
        attraction=[(nbrs["t1"], 0.8)],
    )
    # the first step has dt = 0: the accel limiter holds it at zero
    assert r.mode == "track" and np.all(r.cmd_mps == 0) and r.saturated
    r2 = ctl.step(t_ns=10 + 2_000_000_000, own_pos_m=own, neighbours_m=nbrs, yaw_rad=yaw)
    np.testing.assert_allclose(r2.cmd_mps, C.saturate(raw, np.zeros(2), 2.0, PARAMS), rtol=1e-13)
    for e, t in enumerate(("t0", "t1")):
        th = yaw + mounts[e]
        np.testing.assert_allclose(r.margins_m[e], fov.margins_m(nbrs[t], own, th, vp), atol=1e-12)
        assert r.inside_sector[e] == fov.in_sector(nbrs[t], own, th, vp.beta_rad, vp.radius_m)
        assert r.inside_s_tilde[e] == fov.in_approx(nbrs[t], own, th, vp)
    assert r.in_collision.tolist() == [False, False]


def test_outedge_infers_beta_from_chord_geometry():
    for beta_deg in (40, 90, 135, 180):
        for kappa in (0.75, 1.0, 2.0):
            vp = fov.virtual_points(math.radians(beta_deg), 6.0, kappa=kappa)
            e = C.OutEdge("b", vp.offsets_m, vp.radii_m, 0.0)
            assert e.sector_beta_rad() == pytest.approx(math.radians(beta_deg), abs=1e-12)


def test_controller_hold_idle_and_missing_neighbour():
    ctl, _, _ = _controller(k=2, reference=C.Reference.constant((1.0, 0.0)), role="leader")
    nbrs = {"t0": (4.0, 0.0), "t1": (0.0, 4.0)}
    t = 0
    for _ in range(50):  # ramp up
        t += 20_000_000
        r = ctl.step(t_ns=t, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, yaw_rad=0.0, t_ref_s=t * 1e-9)
    assert r.mode == "track" and np.linalg.norm(r.cmd_mps) > 0.5
    t += 20_000_000
    r = ctl.step(t_ns=t, own_pos_m=(0.0, 0.0), neighbours_m={"t0": (4.0, 0.0)}, yaw_rad=0.0)
    assert r.mode == "hold" and "t1" in r.reason and np.all(r.cmd_mps == 0)
    assert math.isnan(r.energy[1]) and not r.inside_sector[1]
    # after hold the accel limiter restarts from zero
    t += 20_000_000
    r = ctl.step(t_ns=t, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, yaw_rad=0.0)
    assert r.mode == "track" and np.linalg.norm(r.cmd_mps) <= PARAMS.a_max_mps2 * 0.02 + 1e-12
    t += 20_000_000
    r = ctl.step(t_ns=t, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, yaw_rad=0.0, started=False)
    assert r.mode == "idle" and np.all(r.cmd_mps == 0)
    t += 20_000_000
    r = ctl.step(
        t_ns=t, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, yaw_rad=0.0, hold_reason="operator"
    )
    assert (r.mode, r.reason) == ("hold", "operator")
    t += 20_000_000
    r = ctl.step(t_ns=t, own_pos_m=(0.0, 0.0), neighbours_m={"t0": (4.0, 0.0), "t1": (np.nan, 1)})
    assert r.mode == "hold" and "non-finite" in r.reason and "t1" in r.reason
    r = ctl.step(t_ns=t + 1, own_pos_m=(np.inf, 0.0), neighbours_m=nbrs)
    assert r.mode == "hold" and "own position" in r.reason


def test_after_a_short_hold_the_command_ramps_from_the_vehicles_velocity():
    # a leader flying at 1 m/s (its positions advance so): one held step (a late sample)
    # must not send it back to a ramp from zero, which left followers behind after each
    ctl, _, _ = _controller(k=2, reference=C.Reference.constant((1.0, 0.0)), role="leader",
                            filter_tau_s=0.0)
    nbrs = {"t0": (4.0, 0.0), "t1": (0.0, 4.0)}
    dt_ns, t, x = 20_000_000, 0, 0.0
    for _ in range(150):
        t += dt_ns
        x += 1.0 * dt_ns * 1e-9
        live = {k: (v[0] + x, v[1]) for k, v in nbrs.items()}
        r = ctl.step(t_ns=t, own_pos_m=(x, 0.0), neighbours_m=live, yaw_rad=0.0, t_ref_s=t * 1e-9)
    assert r.mode == "track" and r.vel_est_mps[0] == pytest.approx(1.0, abs=1e-6)
    t += dt_ns
    x += 1.0 * dt_ns * 1e-9
    live = {k: (v[0] + x, v[1]) for k, v in nbrs.items()}
    held = ctl.step(t_ns=t, own_pos_m=(x, 0.0), neighbours_m=live, yaw_rad=0.0,
                    hold_reason="own position 0.20 s old (waited)")
    assert held.mode == "hold" and np.all(held.cmd_mps == 0)
    t += dt_ns
    x += 0.99 * dt_ns * 1e-9  # the vehicle barely slowed in one step
    live = {k: (v[0] + x, v[1]) for k, v in nbrs.items()}
    r = ctl.step(t_ns=t, own_pos_m=(x, 0.0), neighbours_m=live, yaw_rad=0.0, t_ref_s=t * 1e-9)
    assert r.mode == "track"
    # within one limiter step of the velocity the vehicle has (0.99 m/s), not of zero
    assert abs(r.cmd_mps[0] - r.vel_est_mps[0]) <= PARAMS.a_max_mps2 * 0.02 + 1e-9
    assert r.cmd_mps[0] > 0.9


def test_controller_deterministic():
    rng = np.random.default_rng(11)
    inputs = []
    t = 0
    for _ in range(200):
        t += int(rng.integers(15, 25)) * 1_000_000
        inputs.append(
            (
                t,
                rng.normal(scale=0.1, size=2),
                {"t0": rng.normal([4, 0], 0.1), "t1": rng.normal([0, 4], 0.1)},
            )
        )
    outs = []
    for _ in range(2):
        ctl, _, _ = _controller(k=2)
        outs.append(
            [ctl.step(t_ns=a, own_pos_m=b, neighbours_m=c, yaw_rad=0.0) for a, b, c in inputs]
        )
    for r1, r2 in zip(*outs, strict=True):
        assert r1.cmd_mps.tobytes() == r2.cmd_mps.tobytes()
        assert r1.margins_m.tobytes() == r2.margins_m.tobytes()


def test_look_ahead_evaluates_the_law_on_the_predicted_configuration():
    """predict_s = T_p: the commanded terms are those of x + T_p·v (own velocity from the
    filter, the neighbours' as given); margins stay those of the measured positions."""
    import dataclasses

    tp = 0.6
    params = dataclasses.replace(PARAMS, predict_s=tp, a_max_mps2=100.0)
    vp = fov.virtual_points(math.pi / 2, 8.0)
    edges = [C.OutEdge("t0", vp.offsets_m, vp.radii_m, 0.0, beta_rad=vp.beta_rad)]
    ctl = C.AgentController(agent_id="me", out_edges=edges, params=params, filter_tau_s=0.0,
                            attraction={"t0": 0.2})
    nbrs = {"t0": np.array([4.0, 1.8]), "x": np.array([1.0, 0.3])}
    vels = {"t0": (0.5, -0.2), "x": (0.0, 1.0)}
    ctl.step(t_ns=0, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, neighbour_vel_mps=vels)
    r = ctl.step(t_ns=1_000_000_000, own_pos_m=(0.3, -0.1), neighbours_m=nbrs,
                 neighbour_vel_mps=vels)  # own velocity estimate (0.3, -0.1) m/s (tau 0)
    own_ahead = np.array([0.3, -0.1]) * (1 + tp)
    ahead = {j: nbrs[j] + tp * np.asarray(vels[j]) for j in nbrs}
    raw = C.agent_command(own_ahead, ahead["t0"][None], fov.world_offsets(vp, 0.0)[None],
                          vp.radii_m[None], np.stack(list(ahead.values())), params,
                          attraction=[(ahead["t0"], 0.2)])
    np.testing.assert_allclose(r.cmd_mps, C.saturate(raw, np.zeros(2), 1.0, params), rtol=1e-12)
    np.testing.assert_allclose(r.margins_m[0], fov.margins_m(nbrs["t0"], (0.3, -0.1), 0.0, vp),
                               atol=1e-12)
    assert ctl.edge_margins_m((0.3, -0.1), nbrs)[0] == pytest.approx(r.margins_m[0].tolist())
    # T_p = 0 is the paper's law whatever the velocities
    c0 = C.AgentController(agent_id="me", out_edges=edges, params=PARAMS, filter_tau_s=0.0)
    c1 = C.AgentController(agent_id="me", out_edges=edges, params=PARAMS, filter_tau_s=0.0)
    for c, v in ((c0, None), (c1, vels)):
        c.step(t_ns=0, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, neighbour_vel_mps=v)
    a = c0.step(t_ns=10**9, own_pos_m=(0.3, -0.1), neighbours_m=nbrs)
    b = c1.step(t_ns=10**9, own_pos_m=(0.3, -0.1), neighbours_m=nbrs, neighbour_vel_mps=vels)
    assert a.cmd_mps.tolist() == b.cmd_mps.tolist()


def test_look_ahead_with_a_measured_own_velocity():
    """own_vel_mps (the autopilot's velocity with its position): the look-ahead uses it
    for the own term and reports it as vel_est; the filter advances as without it (a
    later step without it is the filter's); a non-finite one falls back to the filter's."""
    import dataclasses

    tp = 0.6
    params = dataclasses.replace(PARAMS, predict_s=tp, a_max_mps2=100.0)
    vp = fov.virtual_points(math.pi / 2, 8.0)
    edges = [C.OutEdge("t0", vp.offsets_m, vp.radii_m, 0.0, beta_rad=vp.beta_rad)]
    nbrs = {"t0": np.array([4.0, 1.8])}
    vels = {"t0": (0.5, -0.2)}

    def ctl():
        c = C.AgentController(agent_id="me", out_edges=edges, params=params, filter_tau_s=0.0)
        c.step(t_ns=0, own_pos_m=(0.0, 0.0), neighbours_m=nbrs, neighbour_vel_mps=vels)
        return c

    a, b, c = ctl(), ctl(), ctl()
    r = a.step(t_ns=10**9, own_pos_m=(0.3, -0.1), neighbours_m=nbrs, neighbour_vel_mps=vels,
               own_vel_mps=(-0.2, 0.4))
    assert r.vel_est_mps.tolist() == [-0.2, 0.4]
    own_ahead = np.array([0.3, -0.1]) + tp * np.array([-0.2, 0.4])
    ahead = nbrs["t0"] + tp * np.asarray(vels["t0"])
    raw = C.agent_command(own_ahead, ahead[None], fov.world_offsets(vp, 0.0)[None],
                          vp.radii_m[None], ahead[None], params)
    np.testing.assert_allclose(r.cmd_mps, C.saturate(raw, np.zeros(2), 1.0, params), rtol=1e-12)
    f = b.step(t_ns=10**9, own_pos_m=(0.3, -0.1), neighbours_m=nbrs, neighbour_vel_mps=vels)
    assert f.vel_est_mps.tolist() == pytest.approx([0.3, -0.1])
    assert f.cmd_mps.tolist() != r.cmd_mps.tolist()
    nan = c.step(t_ns=10**9, own_pos_m=(0.3, -0.1), neighbours_m=nbrs, neighbour_vel_mps=vels,
                 own_vel_mps=(math.nan, 0.0))
    assert nan.cmd_mps.tolist() == f.cmd_mps.tolist()
    # the filter advanced under the measured velocity: the next steps agree
    for k in (2, 3):
        x = a.step(t_ns=k * 10**9, own_pos_m=(0.3 * k, -0.1), neighbours_m=nbrs,
                   neighbour_vel_mps=vels)
        y = b.step(t_ns=k * 10**9, own_pos_m=(0.3 * k, -0.1), neighbours_m=nbrs,
                   neighbour_vel_mps=vels)
        assert x.vel_est_mps.tolist() == y.vel_est_mps.tolist()
        assert x.filtered_pos_m.tolist() == y.filtered_pos_m.tolist()


@pytest.mark.parametrize("bad", [-0.1, 5.5, math.nan])
def test_look_ahead_out_of_range_is_refused(bad):
    import dataclasses

    with pytest.raises(C.ControlError, match="predict_s"):
        dataclasses.replace(PARAMS, predict_s=bad)


@pytest.mark.parametrize("seed", range(4))
def test_kernel_equals_law_bit_for_bit(seed):
    """The scalar kernel (the agent's path) evaluates the vectorised law's expressions in
    the same order: per edge its gradient sum, energy, clamp flag and margins equal those of
    fov_gradient and swarm_command_detail exactly, on random configurations (clamped ones
    included: targets anywhere within 1.5 ρ_s)."""
    from swarm.control import kernel

    rng = np.random.default_rng(seed)
    clamped_seen = 0
    for _ in range(300):
        vp = fov.virtual_points(rng.uniform(0.4, math.pi), rng.uniform(1.0, 10.0),
                                kappa=rng.uniform(0.9, 2.0))
        eps = float(rng.uniform(0.001, 0.2))
        params = C.ControlParams(k_fov=float(rng.uniform(0.5, 5.0)), eps_frac=eps,
                                 collision=False)
        wo = fov.world_offsets(vp, rng.uniform(-math.pi, math.pi))
        pi = rng.normal(0.0, 5.0, 2)
        pj = pi + rng.uniform(-1.5, 1.5, 2) * vp.radius_m
        ref = C.fov_gradient(pi, pj[None], wo[None], vp.radii_m[None], eps)
        law = C.swarm_command_detail(np.stack([pi, pj]), np.array([[0, 1]]), wo[None],
                                     vp.radii_m[None], params)
        gx, gy, energy, clamped, d2s = kernel.edge_terms_xy(*pi.tolist(), *pj.tolist(),
                                                            wo.reshape(8).tolist(),
                                                            vp.radii_m.tolist(),
                                                            eps)
        g = ref.grad_m[0]
        assert gx == -(((g[0, 0] + g[1, 0]) + g[2, 0]) + g[3, 0])
        assert gy == -(((g[0, 1] + g[1, 1]) + g[2, 1]) + g[3, 1])
        assert energy == law.energy[0]
        assert clamped == bool(ref.clamped[0].any()) == bool(law.clamped[0])
        assert [d - r * r for d, r in zip(d2s, vp.radii_m.tolist(), strict=True)] \
            == ref.s_m2[0].tolist()
        assert kernel.margins_xy(d2s, vp.radii_m.tolist()) == law.margins_m[0].tolist()
        assert (params.k_fov * gx, params.k_fov * gy) == tuple(law.u_mps[0].tolist())
        clamped_seen += clamped
    assert 0 < clamped_seen < 300
