"""``swarm up``'s process plan: the argv it gives each child, built without starting any."""

from __future__ import annotations

from agents.launch.plan import VEHICLE_TICK_MAX_HZ, vehicle_tick_hz


def _bridge_argvs(scenario: str, tmp_path, **cfg):
    import io

    from agents.launch import UpConfig
    from agents.launch.run import Launch

    launch = Launch(UpConfig(scenario=scenario, out_dir=tmp_path / "run", **cfg), out=io.StringIO())
    launch.plan("tcp/127.0.0.1:7447")
    return {p.child.name: p.child.argv for p in launch.procs if p.group == "bridge"}


def _flag(argv, name):
    return float(argv[argv.index(name) + 1]) if name in argv else None


def test_large_swarms_get_telemetry_at_the_state_rate(tmp_path) -> None:
    from swarm.tools import scenario_new_main

    assert scenario_new_main(["--agents", "16", "--out", str(tmp_path / "s16.toml")]) == 0
    for argv in _bridge_argvs(str(tmp_path / "s16.toml"), tmp_path, speed=2.0).values():
        # simulated-time telemetry at the 5 Hz state rate; the state rate is wall Hz
        assert (_flag(argv, "--telemetry-hz"), _flag(argv, "--state-hz")) == (5.0, 10.0)
    for argv in _bridge_argvs("paper", tmp_path).values():
        assert (_flag(argv, "--telemetry-hz"), _flag(argv, "--state-hz")) == (None, 10.0)


def test_vehicle_tick_keeps_10_ms_of_simulated_time_up_to_the_cap() -> None:
    assert vehicle_tick_hz(1.0) == 100.0
    assert vehicle_tick_hz(4.0) == 400.0
    assert vehicle_tick_hz(0.5) == 50.0
    assert vehicle_tick_hz(20.0) == VEHICLE_TICK_MAX_HZ
