"""Unit tests of swarm/sim.py: vehicle, wind and UWB models; determinism; the paper
scenarios hold; a leader faster than the followers is reported as broken links."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from swarm import fov, sim
from swarm.config import load_scenario


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="module")
def paper_noisy():
    return load_scenario("paper-noisy")


# -------------------------------------------------------------------- models


def test_vehicle_first_order_response_and_accel_limit():
    tau, dt = 0.3, 0.01
    pos = np.zeros((1, 2))
    vel = np.zeros((1, 2))
    cmd = np.array([[0.5, 0.0]])
    for _ in range(30):
        pos, vel = sim.vehicle_step(
            pos, vel, cmd, np.zeros((1, 2)), dt, tau_s=tau, a_max_mps2=100.0
        )
    assert vel[0, 0] == pytest.approx(0.5 * (1 - math.exp(-0.3 / tau)), rel=1e-12)
    # trapezoidal position integral of the exact exponential (to O(dt²))
    exact = 0.5 * (0.3 - tau * (1 - math.exp(-0.3 / tau)))
    assert pos[0, 0] == pytest.approx(exact, rel=1e-3)
    # accel-limited: Δv ≤ a_max·dt per step, and wind adds to the target
    vel = np.zeros((1, 2))
    for _ in range(10):
        old = vel.copy()
        pos, vel = sim.vehicle_step(
            pos, vel, np.array([[3.0, 0.0]]), np.array([[0.0, 0.4]]), dt, tau_s=0.05, a_max_mps2=2.0
        )
        assert np.linalg.norm(vel - old) <= 2.0 * dt * (1 + 1e-12)
    with pytest.raises(ValueError, match="tau_s"):
        sim.vehicle_step(pos, vel, cmd, cmd, dt, tau_s=0.0, a_max_mps2=1.0)


def _fly(model, cmd_of_t, *, n: int = 1, dim: int = 2, dt: float = 0.02, t_end: float = 4.0):
    """(t (K,), vel (K, n, dim), path accel (K, n, dim)) of model under cmd_of_t(t)."""
    pos, vel = np.zeros((n, dim)), np.zeros((n, dim))
    ts, vs, acc = [], [], []
    t = 0.0
    while t < t_end - 1e-9:
        pos, vel = model.step(pos, vel, cmd_of_t(t), np.zeros((n, dim)), t_s=t, dt_s=dt)
        t += dt
        ts.append(t)
        vs.append(vel.copy())
        acc.append(model.path_acc_mps2.copy())
    return np.array(ts), np.array(vs), np.array(acc)


def test_arducopter_model_dead_time_limits_and_settling():
    p = sim.ArduCopterParams(delay_s=0.1, accel_max_mps2=2.5, jerk_max_mps3=5.0, lag_s=0.1)
    veh = sim.ArduCopterVehicle(p, 1, 2)
    t, v, a = _fly(veh, lambda t: np.array([[3.0, 0.0]]), t_end=6.0)
    assert np.all(v[t <= 0.1 + 1e-9] == 0.0)  # nothing moves within the dead time
    assert v[t > 0.2, 0, 0].min() > 0  # then it does
    # the kinematic path: |a| ≤ A, |da/dt| ≤ J (ArduPilot's shaping)
    assert np.abs(a).max() <= 2.5 + 1e-9
    assert np.abs(np.diff(a[:, 0, 0])).max() <= 5.0 * 0.02 + 1e-9
    assert v[-1, 0, 0] == pytest.approx(3.0, abs=0.02)  # settles on the setpoint
    assert v[:, 0, 1] == pytest.approx(0.0)  # and only along the step


def test_arducopter_model_is_vectorised_and_resets():
    p = sim.ArduCopterParams()
    cmds = np.array([[1.0, 0.0], [0.0, -2.0], [0.5, 0.5]])
    together = _fly(sim.ArduCopterVehicle(p, 3, 2), lambda t: cmds, n=3)[1]
    for i in range(3):
        alone = _fly(sim.ArduCopterVehicle(p, 1, 2), lambda t, i=i: cmds[i : i + 1])[1]
        np.testing.assert_allclose(together[:, i], alone[:, 0], atol=1e-12)
    # 3-D: the vertical axis has its own (A_z, J_z) and does not couple into xy
    veh = sim.ArduCopterVehicle(p, 1, 3)
    _, v, a = _fly(veh, lambda t: np.array([[0.0, 0.0, 2.0]]), dim=3, t_end=5.0)
    assert np.abs(a[:, 0, 2]).max() <= p.accel_z_max_mps2 + 1e-9
    assert np.all(v[:, 0, :2] == 0.0) and v[-1, 0, 2] == pytest.approx(2.0, abs=0.05)
    # reset: the path restarts at the given velocity (a vehicle put back on the ground)
    veh.reset(np.array([True]), np.zeros((1, 3)))
    assert np.all(veh.path_vel_mps == 0) and np.all(veh.path_acc_mps2 == 0)
    with pytest.raises(ValueError, match="backwards"):
        veh.step(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), t_s=1.0,
                 dt_s=0.02)
    with pytest.raises(ValueError, match="shape"):
        veh.step(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((2, 3)), np.zeros((1, 3)), t_s=9.0,
                 dt_s=0.02)
    with pytest.raises(ValueError, match="jerk_max_mps3"):
        sim.ArduCopterParams(jerk_max_mps3=0.0)
    with pytest.raises(ValueError, match=r"vel_p must be in \[0, 20\]"):
        sim.ArduCopterParams(vel_p=math.inf)


def test_arducopter_model_stays_finite_at_the_ends_of_its_ranges():
    import itertools

    keys = list(sim.ARDUCOPTER_RANGES)
    rng = np.random.default_rng(3)
    corners = [dict(zip(keys, c, strict=True)) for c in itertools.product(
        *[sim.ARDUCOPTER_RANGES[k] for k in keys])]
    for values in [corners[i] for i in rng.choice(len(corners), 64, replace=False)]:
        if values["lag_s"] * values["pos_p"] > sim.ARDUCOPTER_MAX_LAG_POS_P:
            with pytest.raises(ValueError, match="unstable"):
                sim.ArduCopterParams(**values)
            continue
        veh = sim.ArduCopterVehicle(sim.ArduCopterParams(**values), 1, 3)
        _, v, _ = _fly(veh, lambda t: np.array([[3.0, -3.0, 2.0]]), dim=3, t_end=20.0)
        assert np.all(np.isfinite(v)), values
        assert np.abs(v).max() < 50.0, values
    # the stability edge itself: inside it a step settles, beyond it the loop would diverge
    veh = sim.ArduCopterVehicle(sim.ArduCopterParams(lag_s=0.5, pos_p=1.0, vel_p=20.0), 1, 2)
    _, v, _ = _fly(veh, lambda t: np.array([[1.0, 0.0]]), t_end=40.0)
    assert v[-1, 0, 0] == pytest.approx(1.0, abs=0.02)


def test_arducopter_model_brakes_before_turning():
    # flying east at 2 m/s, commanded north: ArduPilot's corner limit keeps |a| ≤ A, with
    # braking of the along-track speed first (limit_accel_corner_xy)
    p = sim.ArduCopterParams(delay_s=0.0)
    veh = sim.ArduCopterVehicle(p, 1, 2)
    _fly(veh, lambda t: np.array([[2.0, 0.0]]), t_end=5.0)
    pos, vel = np.zeros((1, 2)), veh.track_vel_mps.copy()
    east = []
    for k in range(250):
        pos, vel = veh.step(pos, vel, np.array([[0.0, 2.0]]), np.zeros((1, 2)),
                            t_s=5.0 + k * 0.02, dt_s=0.02)
        assert np.linalg.norm(veh.path_acc_mps2) <= p.accel_max_mps2 + 1e-9
        east.append(veh.path_vel_mps[0, 0])
    # the path brakes east to a stop while it gains speed north (no swing past zero)
    assert min(east) > -0.05 and abs(east[-1]) < 1e-3
    np.testing.assert_allclose(vel[0], [0.0, 2.0], atol=0.05)


def test_vehicle_model_from_config():
    from swarm.config import VehicleConfig

    assert isinstance(sim.vehicle_model(VehicleConfig(), 2, 2), sim.ArduCopterVehicle)
    fo = sim.vehicle_model(VehicleConfig(model="first-order", tau_s=0.2), 2, 2)
    assert isinstance(fo, sim.FirstOrderVehicle) and fo.tau_s == 0.2
    with pytest.raises(ValueError, match="not one of"):
        sim.vehicle_model(VehicleConfig(model="px4"), 2, 2)


def test_wind_peak_after_rejection_and_gustiness():
    cfg = sim.WindParams(gust_max_mps=4.5, mean_mps=(1.0, 0.0), rejection=0.11, correlation_s=3.0)
    w = sim.WindModel(cfg, np.random.default_rng(2))
    series = np.stack([w.disturbance_mps(k * 0.05, 4) for k in range(6000)])  # 300 s
    mag = np.linalg.norm(series, axis=-1)
    assert mag.max() <= 4.5 * 0.11 * (1 + 1e-12)
    assert mag.max() >= 0.8 * 4.5 * 0.11  # gusts do reach close to the peak
    assert series[..., 0].std() > 0.05  # and vary
    # correlated over ~T, not white: lag-1 autocorrelation at 0.05 s is high
    x = series[:, 0, 1] - series[:, 0, 1].mean()
    assert (x[1:] @ x[:-1]) / (x @ x) > 0.9
    calm = sim.WindModel(sim.WindParams(), np.random.default_rng(0))
    assert np.all(calm.disturbance_mps(0.0, 3) == 0)
    with pytest.raises(ValueError, match="backwards"):
        w.disturbance_mps(1.0, 4)


def test_uwb_noise_sigma_dropout_and_nlos():
    rng = np.random.default_rng(4)
    u = sim.UwbNoise(sim.NoiseParams(50.0, 0.1, 0.05), rng)
    true = np.tile([[1.0, 2.0, 5.0]], (20000, 1))
    z, valid = u.sample(true)
    assert abs(1 - valid.mean() - 0.05) < 0.01
    assert np.all(np.isnan(z[~valid]))
    err = z[valid] - true[valid]
    np.testing.assert_allclose(err.std(axis=0), 0.1, rtol=0.05)
    nl = sim.UwbNoise(sim.NoiseParams(50.0, 0.0, 0.0, nlos_prob=0.2, nlos_bias_m=0.5), rng)
    z, valid = nl.sample(true)
    off = np.linalg.norm(z[:, :2] - true[:, :2], axis=1)
    assert valid.all() and abs((off > 0.49).mean() - 0.2) < 0.02
    assert set(np.round(off, 9)) <= {0.0, 0.5}


# --------------------------------------------------------------- simulation


def test_simulation_is_deterministic_for_a_seed(paper_noisy):
    a = sim.simulate(paper_noisy, duration_s=8.0)
    b = sim.simulate(paper_noisy, duration_s=8.0)
    c = sim.simulate(paper_noisy, duration_s=8.0, seed=99)
    assert a.pos_m.tobytes() == b.pos_m.tobytes()
    assert a.cmd_mps.tobytes() == b.cmd_mps.tobytes()
    assert a.events == b.events
    assert a.pos_m.tobytes() != c.pos_m.tobytes()


def test_paper_holds_all_links_for_90_s(paper):
    r = sim.simulate(paper)
    assert r.t_s[-1] == pytest.approx(90.0)
    assert r.links_held.tolist() == [True, True, True]
    assert r.sectors_held.all()
    assert r.finite and r.min_margin_m > 0.1
    assert r.clamp_steps == 0 and r.max_energy < 1.0  # no barrier blow-up
    assert r.max_speed_mps <= paper.limits.v_max_mps + 1e-9
    assert not r.events_of("link_broken") and not r.events_of("collision")
    # the leader really moved: the cosine (A/ω ≈ 4.8 m swing in y)
    lead = paper.leader_indices[0]
    assert np.ptp(r.pos_m[:, lead, 1]) > 8.0


def test_paper_noisy_holds_with_the_filter(paper_noisy):
    r = sim.simulate(paper_noisy)
    assert paper_noisy.noise.sigma_m == pytest.approx(0.1) and paper_noisy.filter_tau_s > 0
    assert r.links_held.all() and r.finite and r.min_margin_m > 0
    assert not r.events_of("collision")
    # the noise and the wind were really there
    err = np.linalg.norm(r.est_pos_m - r.pos_m, axis=-1)
    assert err.mean() > 0.01
    assert r.max_ground_speed_mps > 0


def test_fast_leader_is_reported_as_broken_link(paper):
    fast = paper.with_changes(reference=dataclasses.replace(paper.reference, amplitude_mps=5.0))
    r = sim.simulate(fast, duration_s=30.0, leader_v_max_mps=6.0)
    assert r.finite and np.all(np.isfinite(r.margins_m))
    assert not r.links_held.all()
    broken = r.events_of("link_broken")
    assert broken and "uav3>uav4" in broken[0].detail
    assert r.summary()["all_links_held"] is False
    # events are coalesced: far fewer than the broken steps
    assert len(broken) < np.count_nonzero(~r.inside_approx) / 20
    lead = paper.leader_indices[0]
    speeds = np.linalg.norm(r.cmd_mps, axis=-1)
    assert speeds[:, lead].max() > 4.5  # the leader flew faster than the followers may
    assert np.delete(speeds, lead, axis=1).max() <= paper.limits.v_max_mps + 1e-9


def test_truth_geometry_matches_fov(paper):
    r = sim.simulate(paper, duration_s=3.0)
    geoms = paper.sector_geoms()
    ks = paper.edge_sectors()
    for e, (i, j) in enumerate(paper.edges):
        sg = geoms[i][ks[e]]
        th = paper.agents[i].yaw_rad + sg.mount_rad
        for t in (0, 70, 150):
            pi, pj = r.pos_m[t, i], r.pos_m[t, j]
            np.testing.assert_allclose(
                r.margins_m[t, e], fov.margins_m(pj, pi, th, sg.vp), atol=1e-9
            )
            assert r.inside_sector[t, e] == fov.in_sector(
                pj, pi, th, sg.vp.beta_rad, sg.vp.radius_m
            )


def test_synthetic_swarm_with_collision_avoidance():
    setup = sim.sim_swarm(30, duration_s=3.0, seed=3)
    r = sim.simulate_setup(setup)
    assert r.pos_m.shape == (151, 30, 2) and r.margins_m.shape == (151, 29, 4)
    assert r.finite and r.links_held.all()
    assert r.events_of("collision_radius")  # rows 1.9 m apart: avoidance acts
    assert r.min_distance_m > setup.params.r_h_m
    # the grid-based minimum of a large swarm agrees with the exact one below R_c
    big = sim.simulate_setup(sim.sim_swarm(300, duration_s=0.2))
    assert big.min_distance_m == pytest.approx(1.9, abs=0.2)
    with pytest.raises(ValueError, match="n >= 2"):
        sim.sim_swarm(1)


def test_bench_core_reports_every_figure(capsys):
    from swarm import bench

    ctl = bench.bench_control([1], quick=True)
    assert ctl[0]["k"] == 1 and ctl[0]["controller_step_us"] > 0 and ctl[0]["agent_command_us"] > 0
    rows = bench.bench_sim([4], quick=True)
    assert rows[0]["n"] == 4 and rows[0]["agent_steps_per_s"] > 0
    clock = bench.bench_clock([0.5], quick=True)
    assert clock[0]["rate"] == 0.5 and clock[0]["samples"] > 0
    assert clock[0]["observe_ns"] > 0 and clock[0]["observe_cpu_ns"] > 0
    bench._print_table({"control": ctl, "sim": rows, "sim_cost_growth_100_to_1000": None,
                        "clock": clock})
    out = capsys.readouterr().out
    assert "agent-steps/s" in out and "SenderClocks.observe" in out


def test_paper_min_margin_is_pinned_bit_for_bit(paper):
    """The batch simulator's result for the paper scenario, to the last bit: a restructure
    of the law, the plan or the simulator must not change it (`swarm simulate paper
    --json` prints the same number). The calibrated ArduCopter vehicle model and
    a_max 1.0 m/s² (commit f561946) made it 0.4137670068674115 m."""
    assert sim.simulate(paper).min_margin_m == 0.4137670068674115
