"""Scenario loading: the shipped scenarios, and every refusal by its message."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from swarm.config import ConfigError, builtin_scenarios, load_scenario, parse_scenario

PAPER = load_scenario("paper").source_text


def _edit(old: str, new: str, text: str = PAPER) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def test_builtin_scenarios_listed() -> None:
    assert {"paper", "paper-noisy"} <= set(builtin_scenarios())


def test_paper_matches_math_md() -> None:
    sc = load_scenario("paper")
    assert sc.ids == ("uav1", "uav2", "uav3", "uav4")
    assert sc.leader_indices == (3,)
    assert sc.edges == ((0, 1), (1, 2), (2, 3))
    assert sc.start_positions_m().tolist() == [[0, 0], [4.5, 1], [9, -0.5], [13.5, 0]]
    assert [math.degrees(s.mount_rad) for s in sc.agents[0].sectors] == [0, 90, 180, 270]
    assert sc.agents[0].sectors[0].beta_rad == pytest.approx(math.pi / 2)
    assert sc.agents[0].sectors[0].radius_m == 8.0
    assert (sc.fov.k_fov, sc.fov.kappa, sc.limits.v_max_mps) == (3.0, 1.0, 3.0)
    assert sc.duration_s == 90.0 and sc.altitude_m == 5.0
    assert (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m) == (37.2296, -80.4139, 600.0)
    assert (sc.collision.r_c_m, sc.collision.r_h_m, sc.collision.k_c) == (2.0, 0.6, 0.05)
    assert sc.reference.kind == "cosine" and sc.reference.amplitude_mps == 1.0
    assert sc.safety.stale_s == 0.5
    # the forward sector (index 0, mount 0°) holds every edge of the chain at t0
    assert sc.edge_sectors().tolist() == [0, 0, 0]


def test_paper_noisy_models() -> None:
    sc = load_scenario("paper-noisy")
    assert sc.noise.sigma_m == 0.1 and sc.noise.dropout == 0.05
    assert sc.wind.gust_max_mps == 4.5
    # the velocity loop leaves about 0.5 m/s of the 4.5 m/s gusts
    assert sc.wind.gust_max_mps * sc.wind.rejection == pytest.approx(0.5, abs=0.01)
    assert sc.edges == load_scenario("paper").edges


def test_load_by_path(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text(_edit('name = "paper"', 'name = "mine"'))
    sc = load_scenario(f)
    assert sc.name == "mine" and sc.path == str(f)


def _refused(text: str, *parts: str, force: bool = False) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_scenario(text, source="s.toml", force=force)
    msg = str(info.value)
    assert msg.startswith("s.toml"), msg
    for part in parts:
        assert re.search(part, msg), (part, msg)
    return info.value


def test_malformed_toml() -> None:
    _refused(PAPER + "\n[[agents]\n", "malformed TOML")


def test_unknown_key_with_suggestion() -> None:
    err = _refused(_edit("v_max_mps = 3.0", "v_max = 3.0"), r"limits\.v_max", "unknown key",
                   "did you mean 'v_max_mps'")
    assert err.key == "limits.v_max"


def test_unknown_section() -> None:
    _refused(PAPER + "\n[gains]\nk = 1\n", "gains", "unknown key")


def test_wrong_type() -> None:
    _refused(_edit("v_max_mps = 3.0", 'v_max_mps = "3 m/s"'), r"limits\.v_max_mps",
             "expected a number")
    _refused(_edit("enabled = true", "enabled = 1"), r"collision\.enabled", "true or false")
    _refused(_edit("start_m = [4.5, 1.0]", "start_m = [4.5]"), r"agents\[1\]\.start_m",
             "list of 2")


def test_wrong_unit_key() -> None:
    # a unit-less key is refused, pointing at the key with its unit
    _refused(_edit('yaw_deg = 0.0\nsectors = "quad"', 'yaw = 0.0\nsectors = "quad"'),
             r"agents\[0\]\.yaw", "did you mean 'yaw_deg'")


def test_out_of_range() -> None:
    _refused(_edit("beta_deg = 90.0", "beta_deg = 270.0"), r"sector_sets\.quad\.beta_deg",
             r"\(0, 180\]")
    _refused(_edit("radius_m = 8.0", "radius_m = -8.0"), "radius_m", "> 0")
    _refused(_edit("dropout = 0.0", "dropout = 1.5"), r"noise\.dropout", "probability")
    _refused(_edit("kappa = 1.0", "kappa = 0.3"), r"fov\.kappa", "0.5")
    _refused(_edit("r_h_m = 0.6", "r_h_m = 2.5"), r"collision\.r_h_m", "smaller than r_c_m")


def test_bad_ids_and_edges() -> None:
    _refused(_edit('id = "uav1"', 'id = "uav 1"'), r"agents\[0\]\.id")
    _refused(_edit('id = "uav2"', 'id = "uav1"'), r"agents\[1\]\.id", "duplicate")
    _refused(_edit('"uav1>uav2"', '"uav1>uav9"'), r"graph\.edges\[0\]", "unknown agent 'uav9'")
    _refused(_edit('"uav1>uav2"', '"uav1-uav2"'), r"graph\.edges\[0\]", "SENSER>TARGET")
    _refused(_edit('"uav3>uav4"', '"uav3>uav4", "uav4>uav1"'), "leader 'uav4'")
    _refused(_edit('sectors = "quad"', 'sectors = "hex"'), "unknown sector set 'hex'")


def test_unstable_graph_refused_unless_forced() -> None:
    # adding 2>1 makes an antiparallel pair: L_E singular, not a forest
    text = _edit('"uav1>uav2", ', '"uav1>uav2", "uav2>uav1", ')
    _refused(text, r"graph\.edges", "not stable", "--force")
    sc = parse_scenario(text, source="s.toml", force=True)
    assert (1, 0) in sc.edges


def test_target_outside_approx_refused_unless_forced() -> None:
    # uav2 9 m away: outside the 8 m sectors of uav1
    text = _edit("start_m = [4.5, 1.0]", "start_m = [-3.0, 8.5]")
    _refused(text, r"graph\.edges", "uav1", "--force")
    assert parse_scenario(text, source="s.toml", force=True).n == 4


def test_missing_required() -> None:
    _refused(_edit('id = "uav3"\n', ""), r"agents\[2\]\.id", "missing")


def test_no_such_file_or_name(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match=r"no built-in scenario.*paper"):
        load_scenario("papr")


# ------------------------------------------------------------------ [vehicle]

_VEHICLE = re.search(r"\[vehicle\]\n(?:[^\[\n][^\n]*\n)*", PAPER)


def _with_vehicle(body: str) -> str:
    assert _VEHICLE is not None
    return PAPER.replace(_VEHICLE.group(0), f"[vehicle]\n{body}\n", 1)


def test_vehicle_model_default_is_arducopter() -> None:
    from swarm.config import VehicleConfig

    for name in builtin_scenarios():  # the calibrated model, tests/unit/test_vehicle_model.py
        assert load_scenario(name).vehicle == VehicleConfig(), name
    sc = parse_scenario(_with_vehicle(""), source="s.toml")
    assert sc.vehicle.model == "arducopter"
    assert sc.vehicle.delay_s > 0 and sc.vehicle.jerk_max_mps3 > 0


def test_vehicle_first_order_kept_for_old_scenarios() -> None:
    # a [vehicle] with only the first-order keys (every scenario before the ArduCopter
    # model) keeps its meaning
    sc = parse_scenario(_with_vehicle("tau_s = 0.25\na_max_mps2 = 3.5"), source="s.toml")
    assert (sc.vehicle.model, sc.vehicle.tau_s, sc.vehicle.a_max_mps2) == ("first-order", 0.25, 3.5)
    sc = parse_scenario(_with_vehicle('model = "first-order"'), source="s.toml")
    assert (sc.vehicle.tau_s, sc.vehicle.a_max_mps2) == (0.3, 4.0)


def test_vehicle_arducopter_keys() -> None:
    sc = parse_scenario(_with_vehicle(
        'model = "arducopter"\ndelay_s = 0.2\naccel_max_mps2 = 2.0\njerk_max_mps3 = 8.0\n'
        "lag_s = 0.1\npos_p = 0.5\nvel_p = 3.0\naccel_z_max_mps2 = 1.5\njerk_z_max_mps3 = 4.0"),
        source="s.toml")
    v = sc.vehicle
    assert (v.delay_s, v.accel_max_mps2, v.jerk_max_mps3, v.lag_s, v.pos_p, v.vel_p,
            v.accel_z_max_mps2, v.jerk_z_max_mps3) == (0.2, 2.0, 8.0, 0.1, 0.5, 3.0, 1.5, 4.0)


def test_vehicle_refusals() -> None:
    _refused(_with_vehicle('model = "px4"'), r"vehicle\.model",
             "one of 'first-order', 'arducopter'")
    _refused(_with_vehicle('model = "arducopter"\ntau_s = 0.3'), r"vehicle\.tau_s",
             "key of model 'first-order', not of model 'arducopter'", "delay_s")
    _refused(_with_vehicle('model = "first-order"\njerk_max_mps3 = 5.0'),
             r"vehicle\.jerk_max_mps3", "not of model 'first-order'")
    _refused(_with_vehicle("delay_s = -0.1"), r"vehicle\.delay_s", r"\[0, 2\]")
    _refused(_with_vehicle("delay_s = 3.0"), r"vehicle\.delay_s", r"\[0, 2\]")
    _refused(_with_vehicle("accel_max_mps2 = 0.0"), r"vehicle\.accel_max_mps2", r"\[0.05, 20\]")
    # a gain J/A that underflows, a loop gain that would go unstable at the 20 ms step
    _refused(_with_vehicle("jerk_max_mps3 = 1e-300"), r"vehicle\.jerk_max_mps3", r"\[0.1, 100\]")
    _refused(_with_vehicle("vel_p = 1e300"), r"vehicle\.vel_p", r"\[0, 20\]")
    _refused(_with_vehicle("lag_s = 0.6\npos_p = 1.0"), r"vehicle\.lag_s", r"lag_s × pos_p",
             "unstable")
    _refused(_with_vehicle('model = "first-order"\ntau_s = 0.0'), r"vehicle\.tau_s", "> 0")
    _refused(_with_vehicle('jerk_max_mps3 = "5"'), r"vehicle\.jerk_max_mps3", "expected a number")
    _refused(_with_vehicle("jerk_mps3 = 5.0"), r"vehicle\.jerk_mps3", "unknown key",
             "did you mean 'jerk_max_mps3'")


def test_vehicle_dump_round_trip() -> None:
    from swarm.config import dump_scenario

    for body in ("", "tau_s = 0.2\na_max_mps2 = 3.0"):
        base = parse_scenario(_with_vehicle(body), source="s.toml")
        text = dump_scenario(name="rt", agents=base.agents, edges=base.edges, base=base)
        assert parse_scenario(text, source="rt.toml").vehicle == base.vehicle
