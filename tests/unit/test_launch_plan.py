"""``swarm up``'s process plan: the argv it gives each child, built without starting any."""

from __future__ import annotations

import pytest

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


def _agent_procs(scenario: str, tmp_path, **cfg):
    import io

    from agents.launch import UpConfig
    from agents.launch.run import Launch

    launch = Launch(UpConfig(scenario=scenario, out_dir=tmp_path / "run", **cfg), out=io.StringIO())
    launch.plan("tcp/127.0.0.1:7447")
    return [p for p in launch.procs if p.group == "agent"]


def _agent_argv_tail(tmp_path, ids_flag: list[str]) -> list[str]:
    return ["agent", *ids_flag, "--scenario", "paper", "--position-source", "uwb",
            "--own-clock-rate", "1.0", "--state-dir", str(tmp_path / "run" / "state"),
            "--connect", "tcp/127.0.0.1:7447", "--no-multicast"]


def test_pack_1_is_one_agent_process_per_uav_as_before(tmp_path) -> None:
    procs = _agent_procs("paper", tmp_path)
    assert [p.child.name for p in procs] == ["agent-uav1", "agent-uav2", "agent-uav3", "agent-uav4"]
    for p, agent in zip(procs, ["uav1", "uav2", "uav3", "uav4"], strict=True):
        assert p.child.argv[-len(_agent_argv_tail(tmp_path, [])) - 2:] == \
            _agent_argv_tail(tmp_path, ["--id", agent])
        assert (p.token, p.tokens, p.members) == (f"swarm/paper/{agent}/alive", (), ())


def test_pack_2_puts_two_agents_in_each_host_process(tmp_path) -> None:
    procs = _agent_procs("paper", tmp_path, pack=2)
    assert [p.child.name for p in procs] == ["agents-uav1", "agents-uav3"]
    for p, (a, b) in zip(procs, [("uav1", "uav2"), ("uav3", "uav4")], strict=True):
        n = len(_agent_argv_tail(tmp_path, [])) + 2
        assert p.child.argv[-n:] == _agent_argv_tail(tmp_path, ["--ids", f"{a},{b}"])
        assert p.all_tokens() == [f"swarm/paper/{a}/alive", f"swarm/paper/{b}/alive"]
        assert p.members == (f"agent-{a}", f"agent-{b}")
    # a remainder makes a smaller last host
    assert [p.child.name for p in _agent_procs("paper", tmp_path, pack=3)] == \
        ["agents-uav1", "agents-uav4"]


def test_pack_auto_rule_and_flag() -> None:
    from agents.launch.cli import _pack_arg
    from agents.launch.plan import auto_pack

    assert [auto_pack(n, 2) for n in (1, 4, 8, 9, 16, 32, 64)] == [1, 1, 1, 3, 4, 8, 16]
    assert auto_pack(64, 8) == 4 and auto_pack(16, None) == 8
    # faster than real time a swarm loads the machine like n * speed UAVs: the paper's 4
    # at speed 4 (the soak) are one host of 4; at speed 2 (load 8) one agent per process
    assert auto_pack(4, 2, 4.0) == 4 and auto_pack(4, 2, 3.0) == 4
    assert auto_pack(4, 2, 2.0) == 1 and auto_pack(4, 2, 0.5) == 1
    assert auto_pack(8, 2, 4.0) == 4 and auto_pack(16, 2, 4.0) == 4 and auto_pack(64, 2, 2.0) == 16
    assert _pack_arg("2", 4) == 2 and _pack_arg("auto", 4) == 1
    assert _pack_arg("auto", 4, 4.0) == 4 and _pack_arg("3", 4, 4.0) == 3
    for bad in ("0", "-1", "two", "1.5"):
        with pytest.raises(ValueError, match="--pack"):
            _pack_arg(bad, 4)


def test_pack_defaults_to_auto_and_secure_keeps_one_per_process(tmp_path) -> None:
    import os

    from agents.launch.cli import build_parser, config_from_args
    from agents.launch.plan import auto_pack
    from swarm.tools import scenario_new_main

    big = tmp_path / "line16.toml"
    assert scenario_new_main(["--agents", "16", "--layout", "line", "--out", str(big)]) == 0
    cfg = config_from_args(build_parser().parse_args([str(big)]))
    assert cfg.pack == auto_pack(16, os.cpu_count()) > 1
    assert config_from_args(build_parser().parse_args(["paper"])).pack == 1
    assert config_from_args(build_parser().parse_args(["paper", "--speed", "4"])).pack == 4
    # --secure: each agent has its own identity, so auto is one agent per process, and an
    # explicit K > 1 is refused
    assert config_from_args(build_parser().parse_args([str(big), "--secure"])).pack == 1
    with pytest.raises(ValueError, match="--pack > 1 and --secure"):
        config_from_args(build_parser().parse_args([str(big), "--secure", "--pack", "2"]))


def test_a_dead_host_reports_its_agents_dead(tmp_path) -> None:
    import sys

    from agents.launch.supervisor import Child, Proc, Supervisor

    sup = Supervisor(tmp_path)
    child = Child("agents-uav1", [sys.executable, "-c", "raise SystemExit(3)"],
                  tmp_path / "agents-uav1.log")
    sup.add([Proc(child, "agent", members=("agent-uav1", "agent-uav2"))])
    child.start()
    child.proc.wait(timeout=10)
    try:
        news = sup.check_children(flying=True)
    finally:
        child.close()
    assert sup.dead_in_flight == {"agents-uav1", "agent-uav1", "agent-uav2"}
    assert len(news) == 1 and "agent-uav1, agent-uav2" in news[0][1] and "code 3" in news[0][1]
    assert sup.check_children(flying=True) == []  # once


#: the end of a PX4 SITL log whose simulated sensors stopped at arming (CI, 2026-12-24)
_PX4_LOG_TAIL = """INFO  [commander] Ready for takeoff!
INFO  [commander] Armed by external command
INFO  [commander] Takeoff detected
WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0
WARN  [health_and_arming_checks] Preflight Fail: No valid data from Compass 0
WARN  [health_and_arming_checks] Preflight Fail: Battery unhealthy
WARN  [failsafe] Failsafe activated
WARN  [mc_pos_control] Failsafe: blind land
WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0
WARN  [health_and_arming_checks] Preflight Fail: Flight termination active
INFO  [commander] Disarmed by lockdown
"""


@pytest.mark.parametrize("packed", [False, True], ids=["alone", "packed"])
def test_a_failed_bridge_quotes_its_autopilots_warnings(tmp_path, packed: bool) -> None:
    """A bridge that exits before the flight (its take-off failed) is reported with the
    last warnings of its SITL instance's log, each once, in order; other lines are not."""
    import sys

    from agents.launch.supervisor import Child, ChildError, Proc, Supervisor

    sup = Supervisor(tmp_path)
    for agent, text in (("uav3", _PX4_LOG_TAIL), ("uav4", "INFO  [commander] armed\n")):
        log = tmp_path / f"sitl-{agent}.log"
        log.write_text(f"$ px4 -i {agent[-1]}\n{text}")
        sup.add([Proc(Child(f"sitl-{agent}", ["px4"], log), "sitl")])
    name = "bridges-uav3" if packed else "bridge-uav3"
    bridge = Child(name, [sys.executable, "-c", "raise SystemExit('take-off not reached')"],
                   tmp_path / f"{name}.log")
    sup.add([Proc(bridge, "bridge", members=("bridge-uav3", "bridge-uav4") if packed else ())])
    bridge.start()
    bridge.proc.wait(timeout=10)
    try:
        with pytest.raises(ChildError) as caught:
            sup.check_children(flying=False)
    finally:
        bridge.close()
    text = str(caught.value)
    assert f"{name} exited unexpectedly (exited with code 1)" in text
    assert "take-off not reached" in text  # the bridge's own last lines, as before
    quoted = text.split(f"last warnings of {tmp_path / 'sitl-uav3.log'}:\n", 1)[1]
    assert [ln.strip() for ln in quoted.splitlines()] == [
        "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Compass 0",
        "WARN  [health_and_arming_checks] Preflight Fail: Battery unhealthy",
        "WARN  [failsafe] Failsafe activated",
        "WARN  [mc_pos_control] Failsafe: blind land",
        "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0",
        "WARN  [health_and_arming_checks] Preflight Fail: Flight termination active",
    ]
    assert "sitl-uav4.log" not in text  # nothing to quote there


def test_a_child_on_one_cpu_runs_all_its_threads_there(tmp_path) -> None:
    """Child(cpus=...) pins the program before it starts: a thread it starts later runs
    on that CPU too; a CPU it may not use leaves it unpinned, saying so in its log. The
    log's first line is still the program's own argv."""
    import os
    import sys

    from agents.launch.supervisor import Child

    probe = ("import os, threading; t = threading.Thread(target=lambda: print("
             "'thread', sorted(os.sched_getaffinity(0)))); t.start(); t.join()")
    cpu = max(os.sched_getaffinity(0))
    for name, cpus, want in (("one", (cpu,), [cpu]),
                             ("refused", (4096,), sorted(os.sched_getaffinity(0)))):
        child = Child(name, [sys.executable, "-c", probe], tmp_path / f"{name}.log",
                      cpus=cpus).start()
        try:
            assert child.proc.wait(timeout=20) == 0
        finally:
            child.close()
        lines = child.log_text().splitlines()
        assert lines[0] == f"$ {sys.executable} -c {probe}"
        assert f"thread {want}" in lines, lines
        assert ("not pinned to CPU 4096" in child.log_text()) == (name == "refused")


_STUCK = """import threading
from swarm.process import stop_event_on_signals
stop = stop_event_on_signals()
def stuck_in_teardown():
    threading.Event().wait()  # a stop that never returns (what a hung teardown looks like)
print("ready", flush=True)
stop.wait()
stuck_in_teardown()
"""


def test_a_child_that_does_not_stop_in_time_leaves_its_stacks_in_its_log(tmp_path) -> None:
    """stop_all: SIGINT, the bound, then the child's threads' stacks into its log (so a
    hang at stop can be read afterwards, as in CI), then SIGKILL. A child that stops in
    time is not asked for its stacks."""
    import sys

    from agents.launch.supervisor import Child, ready_word, stop_all

    stuck = Child("stuck", [sys.executable, "-c", _STUCK], tmp_path / "stuck.log").start()
    fine = Child("fine", [sys.executable, "-c", _STUCK.replace("stuck_in_teardown()\n", "")],
                 tmp_path / "fine.log").start()
    try:
        for child in (stuck, fine):
            child.wait_line(ready_word, 20)
        codes = stop_all([stuck, fine], timeout_s=2.0)
    finally:
        stop_all([stuck, fine], timeout_s=0)
    assert codes == {"stuck": -9, "fine": 0}
    log = stuck.log_text()
    assert "# did not stop within 2 s of SIGINT: its threads' stacks follow, then SIGKILL" in log
    assert "in stuck_in_teardown" in log
    assert "Thread 0x" in log and "(most recent call first)" in log
    assert "stacks" not in fine.log_text() and fine.stuck_at_stop is None
    assert stuck.stuck_at_stop == ("did not stop within 2 s of SIGINT, killed (its threads' "
                                   "stacks are in its log)")


def test_swarm_up_names_a_process_it_had_to_kill_at_stop(tmp_path, monkeypatch) -> None:
    import sys

    from agents.launch import supervisor as sup

    monkeypatch.setattr(sup, "STOP_TIMEOUT_S", 1.0)
    child = sup.Child("agent-uav1", [sys.executable, "-c", _STUCK],
                      tmp_path / "agent-uav1.log").start()
    s = sup.Supervisor(tmp_path)
    s.procs.append(sup.Proc(child, "agent"))
    failures: list[str] = []
    try:
        child.wait_line(sup.ready_word, 20)
        s.stop_everything(failures)
    finally:
        sup.stop_all([child], timeout_s=0)
    assert failures == [f"agent-uav1 did not stop within 1 s of SIGINT, killed (its threads' "
                        f"stacks are in its log) (log {tmp_path / 'agent-uav1.log'})"]


def test_pack_2_puts_two_bridges_in_each_host_with_a_link_per_id(tmp_path) -> None:
    argvs = _bridge_argvs("paper", tmp_path, pack=2)
    one = _bridge_argvs("paper", tmp_path)
    assert list(argvs) == ["bridges-uav1", "bridges-uav3"]
    for host, (a, b) in zip(argvs, [("uav1", "uav2"), ("uav3", "uav4")], strict=True):
        argv = argvs[host]
        assert argv[argv.index("--ids") + 1] == f"{a},{b}"
        urls = [argv[i + 1] for i, w in enumerate(argv) if w == "--mavlink"]
        # the same kind of link per id as alone (the ports are drawn anew per plan)
        assert len(urls) == 2 and all(u.startswith("udpout:127.0.0.1:") for u in urls)
        alone = one[f"bridge-{a}"]
        tail = alone[alone.index("--arm"):]
        assert argv[argv.index("--arm"):] == tail


def _planner_agent_argvs(tmp_path, **cfg):
    from agents.launch import UpConfig
    from agents.launch.plan import Planner, RunPaths
    from swarm.config import load_scenario

    up = UpConfig(scenario="paper", out_dir=tmp_path / "run", **cfg)
    planner = Planner(up, load_scenario("paper"), RunPaths(tmp_path / "run"))
    return planner, [p.child.argv for p in planner._agents("tcp/127.0.0.1:7447")]


def test_px4_sih_agents_on_px4_positions_take_px4_velocity_others_the_filters(tmp_path) -> None:
    """--autopilot px4-sih with mavlink positions: every agent gets --velocity-source
    autopilot (bridges.px4_sih.Px4Sih.velocity_source); with uwb positions, on ArduCopter
    SITL and in simulation the agents' argv is as before (no such flag: the filter's)."""
    cases = [({"autopilot": "px4-sih", "px4_dir": tmp_path, "position_source": "mavlink"},
              "autopilot"),
             ({"autopilot": "px4-sih", "px4_dir": tmp_path, "position_source": "uwb"}, "filter"),
             ({"autopilot": "arducopter-sitl", "sitl_binary": tmp_path / "arducopter",
               "position_source": "mavlink"}, "filter"),
             ({}, "filter")]
    for cfg, want in cases:
        planner, argvs = _planner_agent_argvs(tmp_path, **cfg)
        assert planner.velocity_source == want, cfg
        for argv in argvs:
            if want == "filter":
                assert "--velocity-source" not in argv, (cfg, argv)
            else:
                assert argv[argv.index("--velocity-source") + 1] == want, (cfg, argv)


def test_agents_are_told_their_own_clock_rate_where_the_launch_knows_it(tmp_path) -> None:
    """Simulated vehicles stamp uwb on their clock, --speed s per wall s: the agents get
    --own-clock-rate SPEED; a bridge stamps autopilot positions on the host clock: 1;
    SITL's tags (the simulator's clock, which lags under load) are fitted: no flag. The
    packed hosts get the same flags."""
    sitl = {"autopilot": "arducopter-sitl", "sitl_binary": tmp_path / "arducopter"}
    cases = [({}, "1.0"), ({"speed": 4.0}, "4.0"), ({"speed": 4.0, "pack": 2}, "4.0"),
             ({"speed": 0.5, "position_source": "mavlink"}, "1.0"),
             ({**sitl, "position_source": "mavlink"}, "1.0"),
             ({**sitl, "position_source": "uwb"}, None)]
    for cfg, want in cases:
        _, argvs = _planner_agent_argvs(tmp_path, **cfg)
        assert argvs, cfg
        for argv in argvs:
            if want is None:
                assert "--own-clock-rate" not in argv, (cfg, argv)
            else:
                assert argv[argv.index("--own-clock-rate") + 1] == want, (cfg, argv)


def test_start_gate_names_what_the_agent_says_about_a_link_without_margins() -> None:
    """A link with no margins (no fresh position in the agent's last step) is quoted with
    the agent's own idle reason: at 32 UAVs on 2 cores the gate said only "no margins for
    uav2" for 60 s, where the agents knew their neighbours' poses were stale."""
    import math

    from agents.launch.flight import start_gate_waiting
    from swarm.config import load_scenario
    from swarm.messages import AgentStatus, LinkStatus

    sc = load_scenario("paper")
    ids = sc.ids

    def status(agent: str, links: tuple[LinkStatus, ...], reason: str,
               yaw_off_deg: float = 0.0) -> AgentStatus:
        yaw = sc.agents[sc.agent_index(agent)].yaw_rad + math.radians(yaw_off_deg)
        return AgentStatus(agent=agent, t_ns=1, seq=0, mode="idle", hold_reason=reason,
                           links=links, loop_hz=50.0, invalid={}, yaw_rad=yaw,
                           yaw_mismatch=abs(yaw_off_deg) > 10.0)

    def link(target: str, margin_m: float) -> LinkStatus:
        return LinkStatus(target=target, sector=0, margins_m=(margin_m,) * 4,
                          inside_sector=margin_m >= 0, inside_approx=margin_m >= 0,
                          in_collision=False, energy=0.0)

    statuses = {
        "uav1": status("uav1", (link("uav2", 0.5),), "not started"),
        "uav2": status("uav2", (), "not started; neighbour uav3 stale (0.93 s)"),
        "uav3": status("uav3", (link("uav4", -0.2),), "not started", yaw_off_deg=40.0),
        "uav4": None,
    }
    waiting = start_gate_waiting(sc, ids, statuses)
    assert waiting == {
        "uav2": "no margins for uav3 (uav2 says: neighbour uav3 stale (0.93 s))",
        "uav3": "yaw 40 deg, the scenario's 0 +- 10 deg, uav4 outside s~ (margin -0.20 m)",
        "uav4": "no status",
    }
    statuses["uav2"] = status("uav2", (), "not started")
    assert start_gate_waiting(sc, ids, statuses)["uav2"] == "no margins for uav3"
    ready = {a: status(a, tuple(link(ids[j], 0.3) for i, j in sc.edges if ids[i] == a),
                       "not started") for a in ids}
    assert start_gate_waiting(sc, ids, ready) == {}


def test_scale_bench_counts_loss_on_the_must_not_lose_keys_only() -> None:
    from agents.bench.scale import loss_totals, split_loss

    loss = {"swarm/s/uav1/cmd": {"lost": 2, "received": 9},
            "swarm/s/uav1/pose": {"lost": 0, "received": 9},
            "swarm/s/uav2/uwb": {"lost": 1, "received": 9},
            "swarm/s/uav1/state": {"lost": 7, "received": 9},
            "swarm/s/uav1/status": {"lost": 5, "received": 9}}
    assert loss_totals(loss) == (3, 12)
    assert loss_totals({}) == (0, 0)
    assert split_loss(loss) == ({"swarm/s/uav1/cmd": 2, "swarm/s/uav2/uwb": 1},
                                {"swarm/s/uav1/state": 7, "swarm/s/uav1/status": 5})


def test_free_udp_base_stays_below_the_ephemeral_range(tmp_path) -> None:
    """The vehicles' ports come from below the kernel's ephemeral range, where no
    connecting socket takes one between the check and the bind; every one is free."""
    import socket

    from agents.launch.plan import _ephemeral_low, free_udp_base

    ranges = tmp_path / "ip_local_port_range"
    ranges.write_text("40000\t60999\n")
    assert _ephemeral_low(str(ranges)) == 40000
    ranges.write_text("garbage\n")
    assert _ephemeral_low(str(ranges)) is None
    assert _ephemeral_low(str(tmp_path / "absent")) is None

    low = _ephemeral_low()
    for _ in range(20):
        base = free_udp_base(16)
        ports = [base + 10 * k for k in range(16)]
        if low is not None:
            assert ports[-1] < low, (ports, low)
        for port in ports:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", port))
