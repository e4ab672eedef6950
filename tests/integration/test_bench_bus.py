"""swarm bench bus: a real router and two real zenoh clients, every sample of the window
delivered and decoded, figures printed (shape and sanity only: the bench asserts no
timing, and neither does this test)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from _procs import live_processes, wait_none_left


def _bench(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "swarm.cli", "bench", "bus", *args],
                          capture_output=True, text=True, timeout=timeout_s, check=False)


def _bench_procs() -> set[tuple[int, str]]:
    """The bench's children (publisher, subscriber) and every ``swarm router``."""
    return {(p.pid, p.cmdline) for p in live_processes()
            if "agents.bench.bus" in p.cmdline or ("swarm.cli" in p.argv and "router" in p.argv)}


def test_bench_bus_delivers_every_sample_and_prints_one_object_per_case() -> None:
    before = _bench_procs()
    run = _bench("--bursts", "1,8", "--express", "off", "--subscribe", "exact", "--rate",
                 "400", "--keys", "4", "--duration", "0.5", "--json")
    assert run.returncode == 0, run.stderr[-2000:]
    cases = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    assert [(c["burst"], c["express"], c["subscribe"]) for c in cases] == [
        (1, "off", "exact"), (8, "off", "exact")]
    for c in cases:
        # the window is 0.5 s at 400/s: 200 samples put with t_ns in it, +-1 burst at
        # its edges; all of them arrived, valid
        assert abs(c["delivered"] - 200) <= c["burst"], c
        assert c["invalid"] == 0
        for role in ("publisher", "router", "subscriber"):
            us = c["cpu_us_per_sample"][role]
            assert math.isfinite(us) and us >= 0.0, (role, c)
        lat = c["latency_ms"]
        assert 0.0 < lat["p50"] <= lat["p99"] <= lat["max"], lat
    wait_none_left(lambda: sorted(_bench_procs() - before), "swarm bench bus processes",
                   timeout_s=10.0)


def test_bench_bus_local_consumer_gets_every_sample_in_the_publishers_session() -> None:
    """``--consumer local``: the publisher's own session consumes the samples too, and
    both consumers (there and in the subscriber process) get every one of the window."""
    before = _bench_procs()
    run = _bench("--bursts", "1", "--express", "on", "--subscribe", "exact", "--consumer",
                 "remote,local", "--rate", "400", "--keys", "4", "--duration", "0.5", "--json")
    assert run.returncode == 0, run.stderr[-2000:]
    cases = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    assert [c["consumer"] for c in cases] == ["remote", "local"]
    remote, local = cases
    assert remote["delivered_local"] is None
    for c in cases:
        assert abs(c["delivered"] - 200) <= 1, c
    assert abs(local["delivered_local"] - 200) <= 1, local
    wait_none_left(lambda: sorted(_bench_procs() - before), "swarm bench bus processes",
                   timeout_s=10.0)


def test_bench_bus_refuses_a_bad_list_naming_the_flag() -> None:
    run = _bench("--express", "maybe", timeout_s=30.0)
    assert run.returncode == 2
    assert "--express" in run.stderr and "'maybe'" in run.stderr
    run = _bench("--bursts", "0", timeout_s=30.0)
    assert run.returncode == 2 and "--bursts" in run.stderr
    run = _bench("--consumer", "inside", timeout_s=30.0)
    assert run.returncode == 2 and "--consumer" in run.stderr and "'inside'" in run.stderr
