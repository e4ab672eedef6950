"""A swarm whose processes a test can kill and restart one by one (fault tests).

It starts the same processes with the same flags as ``swarm up`` (agents/launch/): the
simulated vehicles, one MAVLink bridge and one agent per UAV, recorders, optionally a
zenoh router, each a :class:`agents.launch.supervisor.Child` in its own process group with its log
file, and watches the bus like the launcher does (an :class:`Observer`), but lets the test
address every process by name: ``kill("agent-uav4")``, ``restart("agent-uav4")``.

Two ways to watch and command the swarm:

- in-process (loopback tests): the test's own zenoh session;
- ``observe`` subprocess (network-namespace tests): ``python _swarm.py observe ...`` run in
  the ground station's namespace prints what it sees as JSON lines and takes controls on
  stdin, because the test process itself lives outside the namespaces.

Times: ``Observer`` stamps arrivals with ``time.monotonic_ns()``; CLOCK_MONOTONIC is the
same clock in every process and network namespace of the machine, so it compares with the
vehicles' ``--trace`` setpoint arrival times.

Also here: reading a recording back (per-key seq runs and gaps), ``swarm report --json``,
``swarm log recover``, ``swarm monitor --once --json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
for _path in (ROOT, ROOT / "tests"):  # `python tests/integration/_swarm.py observe` from anywhere
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

from _procs import live_processes, run_endpoints, wait_none_left  # noqa: E402

from agents.launch.flight import AIRBORNE_FRAC, LANDED_M  # noqa: E402
from agents.launch.plan import (  # noqa: E402
    BRIDGE_CMD_TIMEOUT_S,
    BRIDGE_RATE_HZ,
    BRIDGE_RATE_MAX_HZ,
    free_tcp_port,
    free_udp_base,
    vehicle_tick_hz,
)
from agents.launch.supervisor import (  # noqa: E402
    RECORDER_STOP_TIMEOUT_S,
    STOP_TIMEOUT_S,
    Child,
    stop_all,
    swarm_argv,
)
from swarm.process import stop_event_on_signals  # noqa: E402

#: Kinds the bus sends reliably (swarm.bus.RELIABLE_KINDS): their seq must have no gaps.
RELIABLE_KINDS = ("uwb", "pose", "cmd")
#: Bound for one process to come up (token or 'ready' line), s.
UP_TIMEOUT_S = 40.0


# --------------------------------------------------------------------------- observer


class Observer:
    """What the ground sees: decoded messages by key with arrival times, liveliness.

    Thread-safe: feeds come from zenoh's threads (or a reader thread); tests poll with
    :meth:`wait` (bounded)."""

    def __init__(self, swarm: str) -> None:
        self.swarm = swarm
        self.cond = threading.Condition()
        self.latest: dict[str, Any] = {}
        self.history: dict[str, list[tuple[int, Any]]] = {}
        self.alive: dict[str, bool] = {}
        self.alive_log: list[tuple[int, str, bool]] = []
        self._send: Callable[[str, str], None] | None = None

    # ---- feeds
    def on_payload(self, key: str, payload: bytes, mono_ns: int | None = None) -> None:
        from swarm import keys, messages

        mono_ns = time.monotonic_ns() if mono_ns is None else mono_ns
        try:
            msg_type = keys.message_type_for_key(key)
            if msg_type is None:
                return
            msg = messages.decode(msg_type, payload)
        except ValueError:
            return  # invalid samples are the recorder's and the agents' business
        with self.cond:
            self.latest[key] = msg
            self.history.setdefault(key, []).append((mono_ns, msg))
            self.cond.notify_all()

    def on_alive(self, key: str, alive: bool, mono_ns: int | None = None) -> None:
        mono_ns = time.monotonic_ns() if mono_ns is None else mono_ns
        with self.cond:
            self.alive[key] = alive
            self.alive_log.append((mono_ns, key, alive))
            self.cond.notify_all()

    # ---- queries
    def key(self, agent: str, kind: str) -> str:
        from swarm import keys

        return keys.agent_key(self.swarm, agent, kind)

    def last(self, agent: str, kind: str) -> Any:
        with self.cond:
            return self.latest.get(self.key(agent, kind))

    def since(self, agent: str, kind: str, mono_ns: int) -> list[Any]:
        with self.cond:
            return [m for t, m in self.history.get(self.key(agent, kind), ()) if t >= mono_ns]

    def first_since(self, agent: str, kind: str, mono_ns: int,
                    pred: Callable[[Any], bool]) -> tuple[int, Any] | None:
        with self.cond:
            for t, m in self.history.get(self.key(agent, kind), ()):
                if t >= mono_ns and pred(m):
                    return t, m
        return None

    def is_alive(self, key: str) -> bool:
        with self.cond:
            return self.alive.get(key) is True

    def wait(self, what: str, pred: Callable[[], Any], timeout_s: float,
             detail: Callable[[], str] | None = None) -> Any:
        """Wait (bounded) until ``pred()`` is truthy; returns its value."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                value = pred()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    extra = detail() if detail is not None else ""
                    raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for "
                                         f"{what}{': ' + extra if extra else ''}")
                self.cond.wait(min(left, 0.05))

    # ---- commands
    def send(self, action: str, target: str = "*") -> None:
        assert self._send is not None, "observer has no control channel"
        self._send(action, target)


class LocalObserver(Observer):
    """The test process's own zenoh session (loopback tests)."""

    def __init__(self, swarm: str, opts: Any) -> None:
        super().__init__(swarm)
        from swarm import keys
        from swarm.bus import Bus

        self.bus = Bus.open(opts)
        self._seq = 0
        self.bus.subscribe_raw(keys.swarm_glob(swarm), lambda k, p: self.on_payload(k, bytes(p)))
        self.bus.subscribe_liveliness(keys.all_alive_glob(swarm), self.on_alive)
        self.ctl = self.bus.publisher(keys.ctl_key(swarm), reliable=True)
        self._send = self._put_ctl

    def _put_ctl(self, action: str, target: str) -> None:
        from swarm.messages import Control

        self.ctl.put(Control(issuer="test", t_ns=time.time_ns(), seq=self._seq, action=action,
                             target=target))
        self._seq += 1

    def close(self) -> None:
        self.bus.close()


class RemoteObserver(Observer):
    """An ``observe`` subprocess (see :func:`observe_main`) feeding this observer."""

    def __init__(self, swarm: str, child: Child, proc_stdout: Any, proc_stdin: Any) -> None:
        super().__init__(swarm)
        self.child = child
        self._stdin = proc_stdin
        self._ready = threading.Event()
        self._send = self._write_ctl
        threading.Thread(target=self._read, args=(proc_stdout,), name="observer-feed",
                         daemon=True).start()

    def _read(self, stream: Any) -> None:
        for raw in stream:
            try:
                rec = json.loads(raw)
            except ValueError:
                continue
            if "ready" in rec:
                self._ready.set()
            elif "alive" in rec:
                self.on_alive(rec["alive"], bool(rec["v"]), int(rec["t"]))
            elif "k" in rec:
                self.on_payload(rec["k"], rec["p"].encode(), int(rec["t"]))

    def wait_ready(self, timeout_s: float) -> None:
        if not self._ready.wait(timeout_s):
            raise self.child.failure(f"observer not ready within {timeout_s:.0f} s")

    def _write_ctl(self, action: str, target: str) -> None:
        self._stdin.write(f"{action} {target}\n")
        self._stdin.flush()


def observe_main(argv: Sequence[str] | None = None) -> int:
    """``_swarm.py observe --swarm S [bus options]``: JSON lines of every sample and
    liveliness change on stdout (``{"t": mono_ns, "k": key, "p": payload}``,
    ``{"t": .., "alive": key, "v": bool}``); ``ACTION TARGET`` lines on stdin are sent as
    Controls. Exits when stdin closes or on SIGTERM/SIGINT."""
    from swarm import bus as busmod
    from swarm import keys
    from swarm.messages import Control

    p = argparse.ArgumentParser(prog="_swarm.py observe")
    p.add_argument("--swarm", required=True)
    busmod.add_bus_arguments(p)
    ns = p.parse_args(argv)
    out_lock = threading.Lock()

    def emit(rec: dict[str, Any]) -> None:
        line = json.dumps(rec, separators=(",", ":"))
        with out_lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    stop = stop_event_on_signals()
    with busmod.Bus.open(busmod.options_from_args(ns)) as bus:
        bus.subscribe_raw(keys.swarm_glob(ns.swarm), lambda k, pl: emit(
            {"t": time.monotonic_ns(), "k": k, "p": bytes(pl).decode(errors="replace")}))
        bus.subscribe_liveliness(keys.all_alive_glob(ns.swarm), lambda k, a: emit(
            {"t": time.monotonic_ns(), "alive": k, "v": bool(a)}))
        ctl = bus.publisher(keys.ctl_key(ns.swarm), reliable=True)
        emit({"ready": True})
        seq = 0

        def read_stdin() -> None:
            nonlocal seq
            for line in sys.stdin:
                words = line.split()
                if len(words) == 2:
                    ctl.put(Control(issuer="test", t_ns=time.time_ns(), seq=seq,
                                    action=words[0], target=words[1]))
                    seq += 1
            stop.set()

        threading.Thread(target=read_stdin, name="observer-ctl", daemon=True).start()
        while not stop.wait(0.2):
            pass
    return 0


# --------------------------------------------------------------------------- the swarm


@dataclass
class Netns:
    """Where each process runs: namespace name per process group/agent, and addresses.

    ``uav[agent]``: the UAV's namespace (its agent and bridge), ``ground``: router,
    recorders, monitor, observer; ``sim``: the simulated vehicles (the UAVs' "hardware").
    ``uav_connect``: the zenoh endpoint the UAVs' processes connect to instead of the
    router's (a delaying relay on the ground, test_netns); None: the router's.
    """

    ground: str
    sim: str
    uav: dict[str, str]
    router_ip: str
    sim_ip: str
    uav_connect: str | None = None

    def prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def endpoint(self, group: str, router: str) -> str:
        """The endpoint a process of ``group`` connects to (``router``: the router's)."""
        if group in ("agent", "bridge") and self.uav_connect is not None:
            return self.uav_connect
        return router


@dataclass
class Spec:
    name: str
    group: str  # router | recorder | vehicles | agent | bridge | observer
    argv: list[str]
    token: str | None = None
    ready: Callable[[str], bool] | None = None
    restarts: int = 0


def _ready_word(line: str) -> bool:
    return line.split(" ", 1)[0].strip().lower() in ("ready", "ready:")


@dataclass
class Swarm:
    """A scenario's processes, started, watched and stopped by a test.

    ``speed``: simulated / wall time (limits scaled as ``swarm up`` scales them).
    ``router``: everyone connects to a ``swarm router`` (else to the observer, as the
    launcher does). ``mode``: zenoh mode of the children. ``recorders``: name -> MCAP path
    (one ``swarm record`` each). ``failsafe_timeout_s``: the bridges' --failsafe-timeout,
    wall s (None: the launcher's default scaled by speed).
    """

    tmp: Path
    scenario: str = "paper"
    speed: float = 2.0
    router: bool = False
    mode: str = "peer"
    recorders: Mapping[str, Path] = field(default_factory=dict)
    failsafe_timeout_s: float | None = None
    netns: Netns | None = None
    specs: dict[str, Spec] = field(default_factory=dict)
    children: dict[str, Child] = field(default_factory=dict)
    old: list[Child] = field(default_factory=list)
    obs: Observer | None = None
    t_start_ns: int | None = None
    may_exit: set[str] = field(default_factory=set)  # processes the test expects to fail

    def __post_init__(self) -> None:
        from swarm.config import load_scenario

        self.sc = load_scenario(self.scenario)
        self.ids = list(self.sc.ids)
        self.logs = self.tmp / "logs"
        self.trace = self.tmp / "vehicles.trace"
        port = 7447 if self.netns is not None else free_tcp_port()
        host = self.netns.router_ip if self.netns is not None else "127.0.0.1"
        self.endpoint = f"tcp/{host}:{port}"
        x = self.speed
        self.cmd_timeout_s = BRIDGE_CMD_TIMEOUT_S / x
        self.rate_hz = min(BRIDGE_RATE_MAX_HZ, BRIDGE_RATE_HZ * x)
        self.stale_s = self.sc.safety.stale_s / x

    # ---- planning
    def _ns(self, group: str, agent: str | None = None) -> list[str]:
        n = self.netns
        if n is None:
            return []
        if group in ("agent", "bridge"):
            assert agent is not None
            return n.prefix(n.uav[agent])
        if group == "vehicles":
            return n.prefix(n.sim)
        return n.prefix(n.ground)

    def _bus(self, group: str = "") -> list[str]:
        ep = self.netns.endpoint(group, self.endpoint) if self.netns else self.endpoint
        return ["--mode", self.mode, "--connect", ep, "--no-multicast"]

    def _add(self, spec: Spec) -> None:
        self.specs[spec.name] = spec

    def plan(self) -> None:
        from swarm import keys

        sw, sc = self.sc.swarm, self.scenario
        speed = ["--speed", repr(self.speed)] if self.speed != 1.0 else []
        if self.router:
            self._add(Spec("router", "router", self._ns("router") + swarm_argv(
                "router", "--listen", self.endpoint, "--no-multicast",
                "--cfg", "adminspace/enabled:true"), ready=_ready_word))
        for name, path in self.recorders.items():
            self._add(Spec(name, "recorder", self._ns("recorder") + swarm_argv(
                "record", "--out", str(path), "--swarm", sw, "--scenario", sc, *self._bus()),
                ready=_ready_word))
        if self.netns is not None:
            base, host = 5760, self.netns.sim_ip
        else:
            base, host = free_udp_base(len(self.ids)), "127.0.0.1"
        self._add(Spec("vehicles", "vehicles", self._ns("vehicles") + swarm_argv(
            "vehicles", "--scenario", sc, "--base-port", str(base), "--host", host, *speed,
            "--tick-hz", repr(vehicle_tick_hz(self.speed)),
            "--trace", str(self.trace), *self._bus()),
            ready=lambda line: line.startswith('{"vehicles"')))
        agent_speed = (["--stale", repr(self.stale_s), "--own-wait",
                        repr(self.sc.safety.own_wait_s / self.speed)]
                       if self.speed != 1.0 else [])
        agent_speed += ["--own-clock-rate", repr(self.speed)]  # as swarm up: known
        failsafe = (self.failsafe_timeout_s if self.failsafe_timeout_s is not None
                    else 2.0 / self.speed)
        bridge_speed = ["--cmd-timeout", repr(self.cmd_timeout_s), "--failsafe-timeout",
                        repr(failsafe), "--rate", repr(self.rate_hz)]
        for agent in self.ids:
            self._add(Spec(f"agent-{agent}", "agent", self._ns("agent", agent) + swarm_argv(
                "agent", "--id", agent, "--scenario", sc, "--position-source", "uwb",
                "--state-dir", str(self.tmp / "state"), *agent_speed, *self._bus("agent")),
                token=keys.alive_key(sw, agent)))
        for k, agent in enumerate(self.ids):
            url = f"udpout:{host}:{base + 10 * k}"
            self._add(Spec(f"bridge-{agent}", "bridge", self._ns("bridge", agent) + swarm_argv(
                "bridge", "mavlink", "--id", agent, "--mavlink", url, "--arm", "--takeoff",
                repr(self.sc.altitude_m), "--scenario", sc, *bridge_speed, *self._bus("bridge")),
                token=keys.process_alive_key(sw, agent, "bridge")))

    # ---- processes
    def _start(self, name: str) -> Child:
        spec = self.specs[name]
        suffix = f"-{spec.restarts}" if spec.restarts else ""
        child = Child(name, spec.argv, self.logs / f"{name}{suffix}.log").start()
        self.children[name] = child
        return child

    def start_router(self) -> None:
        child = self._start("router")
        child.wait_line(_ready_word, UP_TIMEOUT_S)

    def _open_observer(self) -> Observer:
        sw = self.sc.swarm
        if self.netns is None:
            from swarm.bus import BusOptions

            if self.router:
                opts = BusOptions(mode="peer", connect=(self.endpoint,))
            else:
                opts = BusOptions(mode="peer", listen=(self.endpoint,))
            return LocalObserver(sw, opts)
        argv = [*self._ns("observer"), sys.executable, str(Path(__file__).resolve()),
                "observe", "--swarm", sw, *self._bus()]
        log = self.logs / "observer.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        child = Child("observer", argv, log)
        # stdout is the feed here (not the log file): start it by hand, own process group
        child._log = open(log, "wb")  # noqa: SIM115 - closed by Child.close()
        child.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=child._log, env=child.env, text=True,
                                      start_new_session=True)
        self.children["observer"] = child
        obs = RemoteObserver(sw, child, child.proc.stdout, child.proc.stdin)
        obs.wait_ready(UP_TIMEOUT_S)
        return obs

    def up(self) -> None:
        """Start everything, wait until all are up and every vehicle is airborne."""
        self.plan()
        if self.router:
            self.start_router()
        self.obs = self._open_observer()
        for name, spec in self.specs.items():
            if spec.group != "router":
                self._start(name)
        for name in list(self.specs):
            if self.specs[name].group != "router" and name not in self.may_exit:
                self.wait_up(name)
        self.wait_airborne()

    def wait_up(self, name: str, timeout_s: float = UP_TIMEOUT_S) -> None:
        spec, child = self.specs[name], self.children[name]
        assert self.obs is not None
        deadline = time.monotonic() + timeout_s
        while True:
            ok = (spec.token is None or self.obs.is_alive(spec.token)) and (
                spec.ready is None or child.has_line(spec.ready))
            if ok:
                return
            if not child.running():
                raise child.failure("exited during start-up")
            if time.monotonic() > deadline:
                raise child.failure(f"not up within {timeout_s:.0f} s")
            time.sleep(0.05)

    def heights(self) -> dict[str, tuple[bool, float | None]]:
        assert self.obs is not None
        out = {}
        for a in self.ids:
            st = self.obs.last(a, "state")
            if st is not None:
                out[a] = (st.armed, st.local_pos_m[2] if st.local_pos_m is not None else None)
        return out

    def wait_airborne(self) -> None:
        assert self.obs is not None
        target = AIRBORNE_FRAC * self.sc.altitude_m
        # generous: over a lossy link a command or its ACK is resent after 1 s each time
        timeout = (20.0 + 2.0 * self.sc.altitude_m) / self.speed + 45.0

        def up() -> bool:
            h = self.heights()
            return len(h) == len(self.ids) and all(
                armed and z is not None and z >= target for armed, z in h.values())

        self.obs.wait("every vehicle airborne", up, timeout, lambda: str(self.heights()))
        # ... and done with its take-off, taking the bridge's setpoints (the vehicles' trace).
        n = len(self.ids)

        def streaming() -> bool:
            evs = trace_records(self.trace, "ev")
            done = {r["v"] for r in evs if r["ev"] == "takeoff_done"}
            taken = {r["v"] for r in evs if r["ev"] == "setpoints" and r["v"] in done}
            return len(taken) == n

        self.obs.wait("every vehicle taking setpoints after its take-off", streaming, timeout)

    def start_flying(self) -> None:
        assert self.obs is not None
        self.t_start_ns = time.monotonic_ns()
        self.obs.send("start")
        self.wait_tracking(self.t_start_ns)

    def wait_tracking(self, since_ns: int, timeout_s: float = 10.0,
                      agents: Sequence[str] | None = None) -> None:
        """Until every agent's status since ``since_ns`` says track with every link inside."""
        assert self.obs is not None
        obs = self.obs
        want = list(agents or self.ids)

        def ok(a: str) -> bool:
            hits = obs.since(a, "status", since_ns)
            if not hits:
                return False
            st = hits[-1]
            return st.mode == "track" and all(lk.inside_sector for lk in st.links)

        obs.wait("every agent tracking with its links inside", lambda: all(ok(a) for a in want),
                 timeout_s, lambda: "; ".join(
                     f"{a}: {s.mode} {s.hold_reason!r}" if (s := obs.last(a, "status")) else
                     f"{a}: no status" for a in want))

    def fly_for(self, wall_s: float, check: Callable[[], None] | None = None) -> None:
        """Let the swarm fly ``wall_s`` seconds, checking processes (and ``check``)."""
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            self.check_running()
            if check is not None:
                check()
            time.sleep(0.1)

    def check_running(self, names: Sequence[str] | None = None) -> None:
        for name in names or [n for n in self.children if n not in self.may_exit]:
            child = self.children[name]
            if not child.running():
                raise child.failure("exited unexpectedly")

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """Signal ``name``'s process group; wait until it is gone; return the time of the
        signal (monotonic ns)."""
        child = self.children[name]
        t = time.monotonic_ns()
        child.signal_group(sig)
        assert child.proc is not None
        child.proc.wait(timeout=10)
        child.close()
        self.old.append(child)
        del self.children[name]
        return t

    def restart(self, name: str) -> Child:
        """Start ``name`` again with the same command line; wait until it is up."""
        self.specs[name].restarts += 1
        child = self._start(name)
        self.wait_up(name)
        return child

    def land(self) -> None:
        assert self.obs is not None
        self.obs.send("land")
        timeout = (10.0 + 3.0 * self.sc.altitude_m) / self.speed + 15.0

        def down() -> bool:
            h = self.heights()
            return all(not armed or (z is not None and z <= LANDED_M) for armed, z in h.values())

        self.obs.wait("every vehicle landed", down, timeout, lambda: str(self.heights()))

    def stop(self) -> dict[str, int | None]:
        """Stop everything (agents, bridges, vehicles; then recorders; then the rest)."""
        codes: dict[str, int | None] = {}
        order = (("agent", "bridge", "vehicles"), ("recorder",), ("observer",), ("router",))
        for groups in order:
            names = [n for n in self.children
                     if (self.specs[n].group if n in self.specs else n) in groups]
            if "observer" in groups and "observer" in self.children:
                child = self.children["observer"]
                with contextlib.suppress(OSError, ValueError):
                    assert child.proc is not None and child.proc.stdin is not None
                    child.proc.stdin.close()
            # the recorder gets what swarm up gives it (it drains, then writes its summary)
            codes.update(stop_all([self.children[n] for n in names],
                                  timeout_s=RECORDER_STOP_TIMEOUT_S if "recorder" in groups
                                  else STOP_TIMEOUT_S))
            if "observer" in groups and isinstance(self.obs, LocalObserver):
                self.obs.close()
        for child in self.old:
            child.signal_group(signal.SIGKILL)
            child.close()
        return codes

    def log(self, name: str) -> str:
        child = self.children.get(name)
        return child.log_text() if child is not None else ""


@contextlib.contextmanager
def swarm(tmp: Path, **kw: Any) -> Iterator[Swarm]:
    """A :class:`Swarm` whose every process is stopped on exit, whatever happened."""
    s = Swarm(tmp, **kw)
    try:
        yield s
    finally:
        s.stop()


# --------------------------------------------------------------------------- traces


def trace_records(path: Path, kind: str, v: int | None = None) -> list[dict[str, Any]]:
    """The vehicles' ``--trace`` JSON lines of one kind (``sp``, ``ev``, ``state``)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # the line being written
        if rec.get("k") == kind and (v is None or rec.get("v") == v):
            out.append(rec)
    return out


def speed_mps(vec: Sequence[float] | None) -> float:
    return math.inf if vec is None else math.hypot(vec[0], vec[1])


# --------------------------------------------------------------------------- recordings


@dataclass
class SeqRuns:
    """Per key: the runs of seq (a new run starts where seq goes back: a restart) and the
    number of seq values missing inside the runs."""

    runs: list[tuple[int, int]]
    gaps: int
    duplicates: int
    count: int
    missing: list[int] = field(default_factory=list)  # first missing seqs, for the message
    #: seqs missing within SETTLE_SEQS of a run's first recorded one (not in ``gaps``)
    settling: int = 0


#: A run's first samples in a recording may miss a few while the zenoh peer mesh settles:
#: a joining peer's samples first reach the recorder through another peer (brokering),
#: then over the direct link the two open, and the switch can drop what is in flight
#: (seen once in CI: uwb seq 47-48 right after 46, the recorder's first of that key).
#: That is start-up, not the delivery under test; it is counted apart, 0.5 s at 50 Hz.
SETTLE_SEQS = 25


def read_seqs(path: Path) -> dict[str, list[int]]:
    """key -> sender seq of every typed message, in the order the recorder received them."""
    from mcap.reader import make_reader

    out: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if schema is None or not channel.topic.startswith("swarm/"):
                continue
            out.setdefault(channel.topic, []).append(int(json.loads(message.data)["seq"]))
    return out


def seq_runs(seqs: Sequence[int]) -> SeqRuns:
    runs: list[tuple[int, int]] = []
    gaps = dups = settling = 0
    missing: list[int] = []
    start = prev = None
    for s in seqs:
        if prev is None:
            start = prev = s
            continue
        if s == prev:
            dups += 1
            continue
        if s < prev:  # the sender restarted
            runs.append((start, prev))  # type: ignore[arg-type]
            start = prev = s
            continue
        if s <= start + SETTLE_SEQS:  # type: ignore[operator]
            settling += s - prev - 1
        else:
            gaps += s - prev - 1
            if s - prev > 1 and len(missing) < 20:
                missing.extend(range(prev + 1, min(s, prev + 1 + 20 - len(missing))))
        prev = s
    if prev is not None:
        runs.append((start, prev))  # type: ignore[arg-type]
    return SeqRuns(runs, gaps, dups, len(seqs), missing, settling)


def reliable_losses(path: Path) -> dict[str, SeqRuns]:
    """SeqRuns of every key of a reliable kind (uwb, pose, cmd) and of ctl."""
    from swarm import keys

    out = {}
    for key, seqs in read_seqs(path).items():
        parts = keys.parse_key(key)
        if parts.kind in RELIABLE_KINDS or parts.kind == keys.CTL:
            out[key] = seq_runs(seqs)
    return out


def assert_nothing_lost(path: Path, *, restarted: Mapping[str, int] | None = None,
                        kinds: Sequence[str] = RELIABLE_KINDS, agents: Sequence[str] = ()) -> dict[
                            str, SeqRuns]:
    """Every reliable key present with 0 gaps and 0 duplicates; a key of a restarted agent
    has exactly 1 + restarts runs (seq restarts at 0), every other key exactly one."""
    from swarm import keys

    losses = reliable_losses(path)
    restarted = dict(restarted or {})
    bad = {k: r for k, r in losses.items() if r.gaps or r.duplicates}
    assert not bad, f"{path}: seq gaps/duplicates on reliable keys: {bad}"
    for key, r in losses.items():
        parts = keys.parse_key(key)
        want = 1 + restarted.get(parts.agent or "", 0) if parts.kind in ("cmd", "pose") else 1
        assert len(r.runs) == want, f"{key}: {len(r.runs)} seq runs, expected {want}: {r.runs}"
    for a in agents:
        for kind in kinds:
            key = keys.agent_key(path_swarm(losses), a, kind)
            assert key in losses, f"{path}: nothing recorded on {key}"
    return losses


def no_children_left(out_dir: Path) -> None:
    """Every child of the run (they carry the run's paths or ports in argv) is gone."""
    run = str(out_dir)
    # the children's argv is the first line of each log: match their --connect endpoint
    endpoints = run_endpoints(out_dir)

    def alive() -> list[str]:
        return [p.cmdline for p in live_processes() if "swarm.cli" in p.cmdline
                and (run in p.cmdline or endpoints.intersection(p.argv))]

    wait_none_left(alive, "processes", timeout_s=5.0)


def path_swarm(losses: Mapping[str, Any]) -> str:
    from swarm import keys

    return keys.parse_key(next(iter(losses))).swarm


def run_cli(*words: str, timeout_s: float = 120.0, ns: str | None = None
            ) -> subprocess.CompletedProcess[str]:
    prefix = ["ip", "netns", "exec", ns] if ns else []
    return subprocess.run(prefix + swarm_argv(*words), capture_output=True, text=True,
                          timeout=timeout_s, check=False, start_new_session=True, cwd=ROOT)


def report_json(path: Path, out_dir: Path) -> dict[str, Any]:
    """``swarm report FILE --out DIR --json``: the verdict (the last stdout line)."""
    done = run_cli("report", str(path), "--out", str(out_dir), "--json")
    lines = [ln for ln in done.stdout.splitlines() if ln.strip()]
    assert lines, f"swarm report printed nothing (exit {done.returncode}):\n{done.stderr[-3000:]}"
    verdict = json.loads(lines[-1])
    assert isinstance(verdict, dict), verdict
    return verdict


def recover(path: Path, out: Path) -> str:
    done = run_cli("log", "recover", str(path), "-o", str(out), timeout_s=60.0)
    assert done.returncode == 0, f"swarm log recover failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def start_monitor(s: Swarm, wait_s: float) -> Child:
    """``swarm monitor --once --json --wait W`` on the swarm's bus, running in the background
    (its JSON snapshot is the last line of its log)."""
    argv = s._ns("monitor") + swarm_argv(
        "monitor", "--once", "--json", "--wait", repr(wait_s), "--scenario", s.scenario,
        *s._bus())
    name = f"monitor-{len([n for n in s.children if n.startswith('monitor')] + s.old)}"
    child = Child(name, argv, s.logs / f"{name}.log").start()
    s.specs.setdefault(name, Spec(name, "monitor", argv))
    s.children[name] = child
    return child


def monitor_snapshot(s: Swarm, child: Child, timeout_s: float = 30.0) -> dict[str, Any]:
    assert child.proc is not None
    child.proc.wait(timeout=timeout_s)
    lines = [ln for ln in child.log_text().splitlines() if ln.startswith("{")]
    assert child.returncode == 0 and lines, child.failure("gave no JSON snapshot")
    child.close()
    s.old.append(child)
    del s.children[child.name]
    return dict(json.loads(lines[-1]))


def router_sessions(s: Swarm, timeout_s: float = 2.0) -> list[dict[str, Any]]:
    """The router's sessions from its admin space (``@/<zid>/router``)."""
    assert isinstance(s.obs, LocalObserver)
    session = s.obs.bus._session
    out: list[dict[str, Any]] = []
    for reply in session.get("@/*/router", timeout=timeout_s):
        if reply.ok is not None:
            out.extend(json.loads(reply.ok.payload.to_string()).get("sessions", []))
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "observe":
        raise SystemExit(observe_main(sys.argv[2:]))
    raise SystemExit("usage: _swarm.py observe --swarm S [bus options]")
