"""``swarm bench bus``: what one sample costs in zenoh, by how the samples travel.

Three processes on this host, as ``swarm up`` runs a large swarm: a ``swarm router`` and
two clients of it, a publisher and a subscriber (both :class:`swarm.bus.Bus`). The
publisher puts valid ``Uwb`` samples on ``--keys`` keys (``swarm/bench/<id>/uwb``) at
``--rate`` samples/s in all, ``burst`` at a time back to back (a burst every
``burst / rate`` s); the subscriber decodes each one, as an agent does. Each case is one
(burst, express, subscription) combination:

- ``burst``: 1 is a stream of single samples (as staggered UWB tags and the agents'
  commands travel); 16 or 64 is what a host process sends when it handles many agents
  at once.
- ``express``: the publishers' zenoh express flag (on: each sample sent at once; off:
  zenoh may put the samples that wait in its queue into one batch).
- ``subscribe``: ``exact`` is one subscription per key (as agents subscribe), ``glob``
  one on ``swarm/bench/*/uwb`` (as the recorder subscribes).
- ``consumer``: ``remote`` (default) is the subscriber process alone; ``local`` adds a
  second consumer in the publisher's own session, subscribed and decoding the same way
  (as an agent host's agent takes the pose of a neighbour in the same host). The
  publisher's extra CPU per sample is what a consumer in the same session costs, against
  the subscriber's (and its share of the router's) for one in another process; the local
  consumer's deliveries are ``delivered_local`` (None with ``remote``).

Per case it prints the CPU time per delivered sample of each process (µs of CPU per
sample, from ``/proc/<pid>/stat`` over the measuring window), the share delivered, and
the one-way latency (put to callback, one clock: same host). The figures explain the
scale bench's ceiling: on a 2-core VM in December 2026 a single sample cost about 100 µs
of CPU in each of the three processes and a sample in a burst of 64 under 10 µs, i.e. the
cost is per zenoh batch (a socket write and a thread wake-up each side), not per sample.
Printed, never asserted.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from typing import Any

from agents.bench.latency import ChildProc, free_tcp_port, percentiles
from swarm.process import cpu_seconds

__all__ = ["main", "run_case"]

SWARM = "bench"
#: subscriber's wait for the last samples after the window, s
_DRAIN_S = 1.0
_WARMUP_S = 1.5
#: the subscriber's and the publisher's start-up, before the warm-up, s
_START_S = 6.0


def _ids(n_keys: int) -> list[str]:
    return [f"k{i}" for i in range(n_keys)]


def _subscribe(bus: Any, subscribe: str, n_keys: int, on_uwb: Any) -> None:
    """``glob``: one subscription on every key; ``exact``: one per key."""
    from swarm import keys
    from swarm.messages import Uwb

    if subscribe == "glob":
        bus.subscribe(keys.kind_glob(SWARM, "uwb"), Uwb, on_uwb)
    else:
        for a in _ids(n_keys):
            bus.subscribe(keys.agent_key(SWARM, a, "uwb"), Uwb, on_uwb)


class _Tally:
    """What a consumer received, and the latencies of those put in [from_ns, to_ns]."""

    def __init__(self, from_ns: int, to_ns: int) -> None:
        self.from_ns, self.to_ns = from_ns, to_ns
        self.received = 0
        self.lat_ms: list[float] = []

    def on_uwb(self, _key: str, msg: Any) -> None:
        now = time.time_ns()
        self.received += 1
        if self.from_ns <= msg.t_ns <= self.to_ns:
            self.lat_ms.append((now - msg.t_ns) / 1e6)


def _pub_main(ns: argparse.Namespace) -> int:
    """The publisher: bursts of ``burst`` samples on an absolute schedule (no drift) from
    now until ``to_ns`` (epoch ns), each Uwb's ``t_ns`` its put time. With ``--consumer
    local`` it also consumes them on its own session and, after a drain, prints one JSON
    line with what that consumer got in the window."""
    from swarm import keys
    from swarm.bus import Bus, BusOptions
    from swarm.messages import Uwb

    ids = _ids(ns.keys)
    local = _Tally(ns.from_ns, ns.to_ns)
    with Bus.open(BusOptions(mode="client", connect=(ns.connect,))) as bus:
        if ns.consumer == "local":
            _subscribe(bus, ns.subscribe, ns.keys, local.on_uwb)
        pubs = [bus.publisher(keys.agent_key(SWARM, a, "uwb"), express=ns.express == "on")
                for a in ids]
        if not pubs[0].wait_for_subscribers(10.0):
            print("swarm bench bus: the subscriber did not appear", file=sys.stderr)
            return 1
        print("ready pub", flush=True)
        period_ns = round(ns.burst * 1e9 / ns.rate)
        due = time.monotonic_ns()
        seq = 0
        k = itertools.cycle(range(len(ids)))
        while time.time_ns() < ns.to_ns:
            for _ in range(ns.burst):
                i = next(k)
                seq += 1
                pubs[i].put(Uwb(agent=ids[i], t_ns=time.time_ns(), seq=seq,
                                pos_m=(1.25, -3.5, 2.0), err_m=0.1))
            due += period_ns
            delay = (due - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:  # fell behind: resynchronise, do not burst
                due = time.monotonic_ns()
        if ns.consumer == "local":
            time.sleep(_DRAIN_S)
    if ns.consumer == "local":
        print(json.dumps({"in_window": len(local.lat_ms), "received": local.received}),
              flush=True)
    return 0


def _sub_main(ns: argparse.Namespace) -> int:
    """The subscriber: decodes every sample; after ``to_ns`` + a drain, prints one JSON
    line with what arrived that was put in [from_ns, to_ns] and its latencies."""
    from swarm.bus import Bus, BusOptions

    tally = _Tally(ns.from_ns, ns.to_ns)
    with Bus.open(BusOptions(mode="client", connect=(ns.connect,))) as bus:
        _subscribe(bus, ns.subscribe, ns.keys, tally.on_uwb)
        print("ready sub", flush=True)
        end = ns.to_ns + round(_DRAIN_S * 1e9)
        while time.time_ns() < end:
            time.sleep(0.05)
        invalid = sum(bus.invalid_counts().values())
    lat = percentiles(tally.lat_ms)
    print(json.dumps({"in_window": len(tally.lat_ms), "received": tally.received,
                      "invalid": invalid, "latency_ms": {
                          "p50": lat["p50_ms"], "p99": lat["p99_ms"], "max": lat["max_ms"]}}),
          flush=True)
    return 0


def run_case(*, burst: int, express: str, subscribe: str, rate: float, n_keys: int,
             duration_s: float, consumer: str = "remote") -> dict[str, Any]:
    """One case: router, subscriber and publisher started, CPU of each over the window
    (``duration_s`` after a warm-up), everything stopped again. Raises RuntimeError when
    a process does not come up."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    me = [sys.executable, "-m", "agents.bench.bus"]
    router = ChildProc([sys.executable, "-m", "swarm.cli", "router", "--listen", endpoint,
                        "--no-multicast"])
    procs = [router]
    try:
        router.wait_ready(20.0)
        start_ns = time.time_ns() + round(_START_S * 1e9)  # the clients' start-up
        from_ns = start_ns + round(_WARMUP_S * 1e9)
        to_ns = from_ns + round(duration_s * 1e9)
        common = ["--connect", endpoint, "--keys", str(n_keys), "--from-ns", str(from_ns),
                  "--to-ns", str(to_ns)]
        sub = ChildProc([*me, "--_sub", "--subscribe", subscribe, *common])
        procs.append(sub)
        sub.wait_ready(20.0)
        pub = ChildProc([*me, "--_pub", "--burst", str(burst), "--rate", repr(rate),
                         "--express", express, "--subscribe", subscribe, "--consumer",
                         consumer, *common])
        procs.append(pub)
        pub.wait_ready(20.0)
        if time.time_ns() > from_ns:
            raise RuntimeError(f"the clients took more than {_START_S + _WARMUP_S:g} s to "
                               "start; the window would miss samples")
        roles = {"publisher": pub, "router": router, "subscriber": sub}
        _sleep_until(from_ns)
        cpu0 = {r: cpu_seconds(p.p.pid) for r, p in roles.items()}
        t0 = time.monotonic()
        _sleep_until(to_ns)
        cpu1 = {r: cpu_seconds(p.p.pid) for r, p in roles.items()}
        window_s = time.monotonic() - t0
        lines = sub.output(_DRAIN_S + 10.0)
        pub_lines = pub.output(_DRAIN_S + 10.0) if consumer == "local" else []
    finally:
        for p in reversed(procs):
            p.stop()
    result = json.loads(lines[-1])
    local = json.loads(pub_lines[-1])["in_window"] if pub_lines else None
    expected = rate * duration_s
    n = max(1, result["in_window"])
    cpu_pct = {r: 100.0 * (cpu1[r] - cpu0[r]) / window_s for r in roles}
    return {
        "burst": burst, "express": express, "subscribe": subscribe, "consumer": consumer,
        "rate_hz": rate, "keys": n_keys, "window_s": window_s,
        "delivered": result["in_window"], "delivered_local": local,
        "delivered_share": result["in_window"] / expected if expected else math.nan,
        "invalid": result["invalid"], "cpu_pct": cpu_pct,
        "cpu_us_per_sample": {r: (cpu1[r] - cpu0[r]) * 1e6 / n for r in roles},
        "latency_ms": result["latency_ms"],
    }


def _sleep_until(epoch_ns: int) -> None:
    delay = (epoch_ns - time.time_ns()) / 1e9
    if delay > 0:
        time.sleep(delay)


def _line(r: dict[str, Any]) -> str:
    us, lat = r["cpu_us_per_sample"], r["latency_ms"]
    return (f"burst {r['burst']:3d}  express {r['express']:3s}  {r['subscribe']:5s}  "
            f"{r['consumer']:6s}  "
            f"delivered {100 * r['delivered_share']:5.1f} %  CPU µs/sample: publisher "
            f"{us['publisher']:6.1f}  router {us['router']:6.1f}  subscriber "
            f"{us['subscriber']:6.1f}  latency p50/p99/max {lat['p50']:.2f}/{lat['p99']:.2f}/"
            f"{lat['max']:.2f} ms")


def _csv(text: str, what: str, cast: Any, allowed: Sequence[str] | None = None) -> list[Any]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    try:
        values = [cast(x) for x in items]
    except ValueError:
        values = []
    if not values or (allowed is not None and any(v not in allowed for v in values)):
        choices = f" of {', '.join(allowed)}" if allowed else ""
        raise ValueError(f"{what}: expected a comma-separated list{choices}, got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm bench bus", description=__doc__.split("\n")[0])
    p.add_argument("--bursts", default="1,16,64", help="samples put back to back (list)")
    p.add_argument("--express", default="on,off", help="express flag: on, off or both")
    p.add_argument("--subscribe", default="glob,exact", help="glob, exact or both")
    p.add_argument("--consumer", default="remote",
                   help="remote (the subscriber process only), local (a second consumer in "
                   "the publisher's session too) or both")
    p.add_argument("--rate", type=float, default=3200.0,
                   help="samples/s in all (default 3200: 64 UWB tags at 50 Hz)")
    p.add_argument("--keys", type=int, default=64, help="keys (tags) the samples go round")
    p.add_argument("--duration", type=float, default=5.0, help="measuring window per case, s")
    p.add_argument("--json", action="store_true", help="one JSON object per case only")
    p.add_argument("--_pub", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--_sub", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--burst", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--from-ns", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--to-ns", type=int, default=0, help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns._pub:
        if ns.consumer not in ("remote", "local") or ns.subscribe not in ("glob", "exact"):
            p.error(f"--_pub: one --consumer and one --subscribe, got {ns.consumer!r}, "
                    f"{ns.subscribe!r}")
        return _pub_main(ns)
    if ns._sub:
        return _sub_main(ns)
    try:
        bursts = _csv(ns.bursts, "--bursts", int)
        express = _csv(ns.express, "--express", str, ("on", "off"))
        subscribe = _csv(ns.subscribe, "--subscribe", str, ("glob", "exact"))
        consumers = _csv(ns.consumer, "--consumer", str, ("remote", "local"))
        if any(b < 1 for b in bursts):
            raise ValueError(f"--bursts: every burst must be >= 1, got {ns.bursts!r}")
        if not (ns.rate > 0 and math.isfinite(ns.rate)):
            raise ValueError(f"--rate: must be > 0, got {ns.rate}")
        if ns.keys < 1:
            raise ValueError(f"--keys: must be >= 1, got {ns.keys}")
        if not ns.duration > 0:
            raise ValueError(f"--duration: must be > 0, got {ns.duration}")
    except ValueError as err:
        p.error(str(err))
    for cons, sub, exp, burst in itertools.product(consumers, subscribe, express, bursts):
        try:
            r = run_case(burst=burst, express=exp, subscribe=sub, rate=ns.rate,
                         n_keys=ns.keys, duration_s=ns.duration, consumer=cons)
        except (RuntimeError, ValueError, IndexError) as err:  # a child that did not run
            print(f"swarm bench bus: burst {burst}, express {exp}, {sub}, {cons}: {err}",
                  file=sys.stderr)
            return 1
        if not ns.json:
            print(_line(r), flush=True)
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
