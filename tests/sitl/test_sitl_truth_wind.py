"""Opt-in: ``swarm sitl-tags``, ``swarm sitl-wind`` and the per-instance wind parameters on
four real ArduCopter SITL instances (skipped unless SWARM_SITL_ARDUCOPTER names the binary).

No flight: SITL streams its ground truth (SIM_STATE) and answers parameter reads from
boot, so this needs no EKF (~20 s in all). The test holds each instance's SERIAL0 as the
bridge would (SITL opens SERIAL1 only then).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import statistics
import time
from pathlib import Path

import pytest

BIN = os.environ.get("SWARM_SITL_ARDUCOPTER", "")
pytestmark = [
    pytest.mark.sitl, pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(900),
    pytest.mark.skipif(not BIN or (not shutil.which(BIN) and not Path(BIN).is_file()),
                       reason="set SWARM_SITL_ARDUCOPTER to an ArduCopter SITL binary"),
]


class _Serial0:
    """A MAVLink client on an instance's SERIAL0 (real TCP, pymavlink's parser)."""

    def __init__(self, port: int) -> None:
        from bridges._mav import mavlink2
        from bridges.sitl import _SockWriter

        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.sock.settimeout(0.5)
        self.mav = mavlink2.MAVLink(_SockWriter(self.sock), 250, 190)
        self.mav.robust_parsing = True

    def param(self, sysid: int, name: str, timeout_s: float = 15.0) -> float:
        deadline = time.monotonic() + timeout_s
        next_ask = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_ask:
                next_ask = time.monotonic() + 1.0
                self.mav.param_request_read_send(sysid, 1, name.encode(), -1)
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() == "PARAM_VALUE" and msg.param_id == name:
                    return float(msg.param_value)
        raise AssertionError(f"no PARAM_VALUE {name} from sysid {sysid} within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


def test_tags_from_ground_truth_and_wind_parameters(tmp_path: Path, zenoh_endpoint: str) -> None:
    from agents.launch.supervisor import Child, stop_all, swarm_argv
    from bridges import sitl
    from swarm.bus import Bus, BusOptions
    from swarm.config import load_scenario
    from swarm.keys import agent_key
    from swarm.messages import Uwb

    sc = load_scenario("paper-outdoor")
    binary = Path(BIN).resolve()
    defaults = sitl.resolve_defaults(binary, os.environ.get("SWARM_SITL_DEFAULTS"))
    children: list[Child] = []
    links: list[_Serial0] = []
    got: dict[str, list[tuple[int, int, tuple[float, ...]]]] = {a: [] for a in sc.ids}
    with sitl.lease_instances(len(sc.ids)) as lease, \
            Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
        try:
            specs = sitl.plan_instances(sc, binary=binary, defaults=defaults,
                                        instances=lease.instances, run_dir=tmp_path)
            for spec in specs:
                spec.write_parm()
                children.append(Child(f"sitl-{spec.agent}", spec.argv(),
                                      tmp_path / f"sitl-{spec.agent}.log",
                                      cwd=spec.workdir).start())
            for child in children:
                child.wait_line(sitl.ready_line, 30.0)
            links = [_Serial0(sitl.serial_port(s.instance, 0)) for s in specs]
            # the scenario's wind, as the per-instance file set it (after copter.parm)
            for spec, link in zip(specs, links, strict=True):
                for name, want in sitl.wind_params(sc.wind).items():
                    assert link.param(spec.sysid, name) == pytest.approx(want, abs=1e-3), name
            for agent in sc.ids:
                bus.subscribe(agent_key(sc.swarm, agent, "uwb"), Uwb,
                              lambda _k, m: got[m.agent].append(
                                  (m.t_ns, time.time_ns(), m.pos_m)))
            tags = Child("sitl-tags", swarm_argv(
                "sitl-tags", "--scenario", "paper-outdoor", "--instances",
                ",".join(str(s.instance) for s in specs), "--connect", zenoh_endpoint,
                "--no-multicast"), tmp_path / "sitl-tags.log")
            children.append(tags.start())
            tags.wait_line(lambda line: line.startswith("ready sitl-tags"), 30.0)
            # >= 100 samples of every tag (3 s at 50 Hz less 5 % dropouts on an idle
            # machine; the bound allows for a loaded one: the rate is not what is tested)
            deadline = time.monotonic() + 60.0
            while min(len(v) for v in got.values()) < 100:
                assert time.monotonic() < deadline, {a: len(v) for a, v in got.items()}
                time.sleep(0.1)
            tags.signal_group(signal.SIGINT)
            assert tags.proc is not None and tags.proc.wait(10) == 0
            # the gusts: sitl-wind on SERIAL2 sets each instance's SIM_WIND_SPD/DIR
            wind = Child("sitl-wind", swarm_argv(
                "sitl-wind", "--scenario", "paper-outdoor", "--instances",
                ",".join(str(s.instance) for s in specs)), tmp_path / "sitl-wind.log")
            children.append(wind.start())
            wind.wait_line(lambda line: line.startswith("ready sitl-wind"), 30.0)
            time.sleep(1.0)
            gusts = []
            for spec, link in zip(specs, links, strict=True):
                speed = link.param(spec.sysid, "SIM_WIND_SPD")
                bearing = link.param(spec.sysid, "SIM_WIND_DIR") % 360.0
                assert 0.0 <= speed <= sc.wind.gust_max_mps + 1e-3
                assert abs(bearing - 270.0) < 90.0  # around the mean: from the west
                gusts.append(speed)
            assert len(set(gusts)) == len(gusts)  # each UAV its own (10 % local) gust
            assert all(abs(g - 4.47) > 1e-3 for g in gusts)  # not the static mean
            wind.signal_group(signal.SIGINT)
            assert wind.proc is not None and wind.proc.wait(10) == 0
        finally:
            for link in links:
                link.close()
            stop_all(children, timeout_s=10.0, sig=signal.SIGTERM)
    stats = json.loads(tags.log_text().strip().splitlines()[-1])["sitl_tags"]
    assert all(lk["rtt_ms_median"] is not None and lk["malformed"] == 0 for lk in stats["links"])
    first_t_ns = {}
    for agent, start in zip(sc.ids, (a.start_pos_m for a in sc.agents), strict=True):
        samples = got[agent]
        assert len(samples) >= 100, (agent, len(samples))
        xs = [p[0] for _, _, p in samples]
        ys = [p[1] for _, _, p in samples]
        zs = [p[2] for _, _, p in samples]
        # on the ground at its home: the start position, plus sigma 0.1 m per axis
        assert abs(statistics.fmean(xs) - start[0]) < 0.05 and abs(
            statistics.fmean(ys) - start[1]) < 0.05, agent
        assert 0.05 < statistics.stdev(xs) < 0.2 and abs(statistics.fmean(zs)) < 0.2
        # stamped at the slot, on the wall clock, before it arrived here (a few ms on an
        # idle machine)
        lags_ms = [(arrival - t_ns) / 1e6 for t_ns, arrival, _ in samples]
        assert 0.0 <= statistics.median(lags_ms) < 1000.0, agent
        first_t_ns[agent] = samples[0][0]
    # TDMA: tag k at k x 5 ms of each 20 ms round (4 tags at 50 Hz)
    base = first_t_ns[sc.ids[0]]
    for k, agent in enumerate(sc.ids):
        phase = (first_t_ns[agent] - base) % 20_000_000
        assert abs(phase - 5_000_000 * k) < 10_000, (agent, phase)
